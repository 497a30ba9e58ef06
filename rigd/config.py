"""Every setting of rigd, as validated pydantic models (SI units throughout).

Configuration comes in layers: a preset or TOML file (which may declare its own units in a
`[units]` table and is converted to SI once, here), then `--set key.path=value` overrides
(always SI). Unknown keys and bad values are rejected with the source, the dotted key and
the reason.
"""
from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from rigd import units as _units


class ConfigError(ValueError):
    """A configuration that cannot be used; the message names source, key and reason."""


def _dim(name: str) -> dict:
    return {"json_schema_extra": {"dim": name}}


class Strict(BaseModel):
    # nan and inf are never a setting: a nan setpoint once drove the motor to full duty
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _a_bool_is_not_a_number(cls, value, info):
        """`control.kp=true` was kp 1.0 (25 x the default): a number field takes numbers."""
        if isinstance(value, bool):
            kind = str(cls.model_fields[info.field_name].annotation)
            if ("float" in kind or "int" in kind) and "bool" not in kind:
                raise ValueError("a number, not true/false")
        return value


class InertiaConfig(Strict):
    """Link mass properties about the link's centre of mass."""
    mode: Literal["rod", "explicit"] = "rod"
    transverse: float | None = Field(None, gt=0, description="kg m^2, explicit mode", **_dim("inertia"))
    axial: float | None = Field(None, gt=0, description="kg m^2, explicit mode", **_dim("inertia"))

    @model_validator(mode="after")
    def _explicit_needs_values(self):
        if self.mode == "explicit" and (self.transverse is None or self.axial is None):
            raise ValueError("mode 'explicit' needs both 'transverse' and 'axial'")
        if self.mode == "explicit" and self.axial > 2 * self.transverse:
            raise ValueError("axial inertia exceeds twice the transverse one (not a physical body)")
        return self


class TetherConfig(Strict):
    length: float = Field(gt=0, description="m", **_dim("length"))
    diameter: float = Field(gt=0, description="m", **_dim("length"))
    linear_mass: float = Field(gt=0, description="kg/m", **_dim("linear_mass"))
    links: int = Field(ge=1, le=400, description="number of rigid links")
    inertia: InertiaConfig = InertiaConfig()
    # The line as a material, independent of how finely it is cut into links: a bending
    # moment EI*kappa + c*dkappa/dt over a link of length l is a joint spring EI/l and damper
    # c/l between links; at the tow point it depends on how the line is held (tow_end)
    bending_stiffness: float = Field(0.0, ge=0, description="EI, N m^2", **_dim("bending_stiffness"))
    bending_damping: float = Field(
        0.0, ge=0, description="N m^2 s: internal (Kelvin-Voigt) damping of bending; no force "
        "in steady whirl, where the joints do not move relative to each other", **_dim("bending_damping"))
    tow_end: Literal["pinned", "clamped"] = Field(
        "pinned", description="how the line leaves the arm: pinned (a knot that swivels: the "
        "line's bending acts between links only) or clamped (held vertical in the arm: the "
        "first joint bends over half a link, 2 EI/l and 2 c/l)")


PerJoint = float | list[float]


class JointConfig(Strict):
    """Joints between arm and first link and between links ("bushings")."""
    kind: Literal["ball", "hinge2"] = Field(
        "ball", description="ball: spherical joint; hinge2: two hinges (no spin about the link)")
    stiffness: PerJoint = Field(0.0, description="N m/rad, one value or one per joint", **_dim("rot_stiffness"))
    damping: PerJoint = Field(0.0, description="N m s/rad, one value or one per joint", **_dim("rot_damping"))

    @field_validator("stiffness", "damping")
    @classmethod
    def _non_negative(cls, v):
        vals = v if isinstance(v, list) else [v]
        if any(x < 0 or not math.isfinite(x) for x in vals):
            raise ValueError("must be finite and >= 0")
        return v


def _check_law_factor(law: str, factor: float) -> None:
    if law == "constant" and factor != 1.0:
        raise ValueError("law_factor scales a Reynolds law: with law 'constant' set cd instead")


class DrogueConfig(Strict):
    """End mass: a sphere at the lower end of the last link."""
    mass: float = Field(gt=0, description="kg", **_dim("mass"))
    diameter: float = Field(gt=0, description="m", **_dim("length"))
    cd: float = Field(0.47, ge=0, description="drag coefficient on pi/4 d^2 (the constant law's)")
    law: Literal["constant", "schiller-naumann"] = Field(
        "constant", description="constant: cd at every speed; schiller-naumann: a sphere's "
        "C(Re) = 24/Re (1 + 0.15 Re^0.687) up to Re 1000, 0.44 above, with Re = |v| d / nu, "
        "times law_factor (cd is then not used)")
    law_factor: float = Field(1.0, gt=0, description="factor on a Reynolds law's coefficient (1: as published)")
    inertia: float | None = Field(None, gt=0, description="kg m^2 (default: solid sphere)", **_dim("inertia"))

    @model_validator(mode="after")
    def _factor_needs_a_law(self):
        _check_law_factor(self.law, self.law_factor)
        return self


class DragConfig(Strict):
    model: Literal["adams", "crossflow", "none"] = Field(
        "crossflow",
        description="adams: isotropic on the COM velocity, applied at the link's lower end "
        "(as the thesis's ADAMS dataset); crossflow: Hoerner cross-flow at the COM")
    applied_at: Literal["lower-end", "com"] | None = Field(
        None, description="where each link's drag acts: lower-end (the ADAMS dataset's: the load "
        "shifted half a link down the line, a first-order discretisation error) or com (second "
        "order); unset: the model's own (adams: lower-end, crossflow: com)")
    cd: float = Field(1.2, ge=0, description="isotropic (adams) or normal (crossflow) coefficient on D*l "
                      "(the constant law's)")
    law: Literal["constant", "white"] = Field(
        "constant", description="normal coefficient against Reynolds number: constant (cd at every "
        "speed) or white (a cylinder's C(Re) = 1 + 10 Re^(-2/3), Re = |v_n| D / nu, White's fit "
        "for 1 < Re < 2e5, times law_factor; cd is then not used; crossflow only)")
    law_factor: float = Field(1.0, gt=0, description="factor on a Reynolds law's coefficient (1: as published)")
    ct: float = Field(0.0, ge=0, description="tangential coefficient on the wetted area pi*D*l (crossflow)")
    fade_in: float = Field(0.0, ge=0, description="s; drag faded in smoothly from t=0", **_dim("time"))

    @model_validator(mode="after")
    def _law_needs_crossflow(self):
        if self.law != "constant" and self.model != "crossflow":
            raise ValueError(f"law {self.law!r} is a cylinder's normal coefficient: it needs model 'crossflow'")
        _check_law_factor(self.law, self.law_factor)
        if self.applied_at == "lower-end" and self.model != "adams":
            raise ValueError(f"applied_at 'lower-end' is the adams form's; {self.model!r} drag acts at the COM")
        return self


class EnvironmentConfig(Strict):
    air_density: float = Field(1.2014, ge=0, description="kg/m^3", **_dim("density"))
    gravity: float = Field(9.80665, ge=0, description="m/s^2, acting along -z", **_dim("acceleration"))
    wind: list[float] = Field([0.0, 0.0, 0.0], min_length=3, max_length=3,
                              description="m/s, constant cross-wind (world frame)", **_dim("velocity"))
    kinematic_viscosity: float = Field(
        1.516e-5, gt=0, description="m^2/s, the air's (20 C, 1 atm); used by the Reynolds-number "
        "drag laws only", **_dim("kinematic_viscosity"))


class PhysicsConfig(Strict):
    timestep: float = Field(1e-3, gt=0, le=0.05, description="s", **_dim("time"))
    integrator: Literal["Euler", "implicitfast", "implicit", "RK4"] = "implicit"
    arm_inertia: float = Field(
        1.0, gt=0, description="kg m^2; the arm is driven kinematically, so it only has to "
        "dwarf the tether's inertia about the axis", **_dim("inertia"))


class TwinConfig(Strict):
    """The tether twin: geometry, mass, joints, drag, environment, integration."""
    tow_radius: float = Field(ge=0, description="m, axis to the tow point", **_dim("length"))
    tether: TetherConfig
    joint: JointConfig = JointConfig()
    drogue: DrogueConfig | None = None
    drag: DragConfig = DragConfig()
    environment: EnvironmentConfig = EnvironmentConfig()
    physics: PhysicsConfig = PhysicsConfig()

    @model_validator(mode="after")
    def _per_joint_lengths(self):
        for name in ("stiffness", "damping"):
            v = getattr(self.joint, name)
            if isinstance(v, list) and len(v) != self.tether.links:
                raise ValueError(
                    f"joint.{name} has {len(v)} values but there are {self.tether.links} joints")
        return self

    def joint_values(self, name: str) -> list[float]:
        """Per joint, as configured under [joint] (the thesis's "bushings")."""
        v = getattr(self.joint, name)
        return list(v) if isinstance(v, list) else [float(v)] * self.tether.links

    def joint_totals(self, name: str) -> list[float]:
        """Per joint, what the model carries: the bushings plus the line's own bending
        stiffness or damping over one link length (N m/rad, N m s/rad); the first joint
        (arm to first link) by `tether.tow_end`."""
        material = {"stiffness": self.tether.bending_stiffness,
                    "damping": self.tether.bending_damping}[name] / self.link_length
        tow = 2 * material if self.tether.tow_end == "clamped" else 0.0
        return [v + (tow if i == 0 else material) for i, v in enumerate(self.joint_values(name))]

    @property
    def link_length(self) -> float:
        return self.tether.length / self.tether.links

    @property
    def link_mass(self) -> float:
        return self.tether.linear_mass * self.link_length


class LinkConfig(Strict):
    """The serial link to the rig's MCU (or a simulated one)."""
    port: str = Field("/dev/ttyACM0", description="device path or pyserial URL (socket://, loop://)")
    baud: int = Field(250000, gt=0)
    heartbeat_timeout_s: float = Field(3.0, gt=0, description="wait this long for the first HEARTBEAT")
    ack_timeout_s: float = Field(0.1, gt=0, description="per try")
    retries: int = Field(3, ge=1, description="tries per command before reporting failure")
    reconnect_min_s: float = Field(0.05, gt=0)
    reconnect_max_s: float = Field(0.4, gt=0, description="backoff cap: a returning device is found this fast")
    firmware_major: int = Field(0, ge=0, description="accepted firmware major version")
    firmware_min_minor: int = Field(2, ge=2, description="oldest accepted minor version (0.2: the "
                                    "failsafe that latches)")
    dialect_version: int = Field(2, ge=1, description="HEARTBEAT custom_mode bits 24-31")
    realtime_priority: bool = Field(True, description="run the control loop and the link reader at "
                                    "real-time priority where the system allows it (rigd.realtime)")
    watchdog_ms: int = Field(250, ge=50, le=1000, description="the MCU's command watchdog, pushed at "
                             "every arm: silence this long and the firmware ramps the motor down")
    confirm_timeout_s: float = Field(0.5, gt=0, le=5, description="stop, e-stop, arm and clear-estop "
                                     "are resent until the rig confirms them, for at most this long")
    tlog: str | None = Field(None, description="write all traffic to this .tlog")


class ControlConfig(Strict):
    """The speed control loop: rate, regulator gains and limits, estimator, safety trips."""
    tick_s: float = Field(0.01, ge=0.002, le=0.1, description="control period (100 Hz)")
    kp: float = Field(0.04, ge=0, description="duty per rad/s")
    ki: float = Field(0.2, ge=0, description="duty per rad")
    slew_rad_s2: float = Field(20.0, gt=0, description="setpoint acceleration limit")
    max_duty: float = Field(0.98, gt=0, le=1)
    integral_limit: float = Field(0.2, ge=0, le=1, description="|integral term|, duty")
    markers: int = Field(1, ge=1, le=64, description="tach markers per revolution")
    observer_gain: float = Field(0.6, gt=0, le=1)
    disturbance_gain: float = Field(0.25, ge=0, le=1)
    outlier_frac: float = Field(0.3, gt=0)
    pitch_learning: float = Field(0.05, ge=0, le=1)
    settle_band: float = Field(0.02, gt=0, lt=1, description="settle_s band, fraction of setpoint")
    max_speed_rad_s: float = Field(30.0, ge=3.0, le=200, description="trip above 1.05x this on a raw "
                                   "edge period; the MCU's own trip is pushed at 1.10x (the rig "
                                   "spins the line at up to 25 rad/s; its motor tops out near 48)")
    tach_loss_pitches: float = Field(2.5, ge=1.2, le=20, description="trip when the motor model says "
                                     "the arm turned this many marker pitches with no edge (the first "
                                     "edge after arming is due within 1.5)")
    verify_slew_rad_s2: float = Field(5.0, gt=0, le=20, description="setpoint acceleration limit until "
                                      "the tach has confirmed the motor model (verify_edges accepted)")
    verify_edges: int = Field(3, ge=0, le=100, description="accepted edges after arming before the "
                              "full slew_rad_s2 is allowed")
    max_rejected_edges: int = Field(5, ge=1, le=100, description="trip 'tach disagrees with the motor "
                                    "model' after this many edges in a row fail the outlier gate")
    link_loss_s: float = Field(0.5, gt=0, le=5, description="trip after this long without telemetry")
    late_warn_s: float = Field(0.05, gt=0, le=1, description="warn (once in 10 s) of a control tick this "
                               "late: the host is too busy, well before the rig's watchdog would stop it")
    @model_validator(mode="after")
    def _edges_fit_the_telemetry(self):
        # the estimator needs each edge in its own 100 Hz telemetry frame (with margin)
        rate = self.markers * self.max_speed_rad_s * 1.1 / (2 * math.pi)
        if rate > 80:
            raise ValueError(f"markers {self.markers} at max_speed_rad_s {self.max_speed_rad_s:g} give "
                             f"{rate:.0f} edges/s; the 100 Hz telemetry reports one edge a frame, so "
                             f"at most {int(80 * 2 * math.pi / (1.1 * self.max_speed_rad_s))} markers")
        return self

    twin_feedforward: bool = Field(False, description="add the lockstep twin's predicted load "
                                   "torque to the feedforward (needs the model's duty_per_nm)")


def control_default(name: str):
    """A ControlConfig field's default (the dataclasses of rigd.control take theirs here)."""
    return ControlConfig.model_fields[name].default


class RigdConfig(Strict):
    """Settings of the live rig: the link and the control loop (the twin has TwinConfig)."""
    link: LinkConfig = LinkConfig()
    control: ControlConfig = ControlConfig()

    @model_validator(mode="after")
    def _warning_before_the_watchdog(self):
        # a lateness warning that comes only after the rig's watchdog has stopped the motor
        if self.control.late_warn_s >= self.link.watchdog_ms / 1e3:
            raise ValueError(f"control.late_warn_s {self.control.late_warn_s:g} s must be below the rig's "
                             f"watchdog, link.watchdog_ms {self.link.watchdog_ms} ms: it warns before the "
                             "watchdog stops the motor")
        return self


def load_rigd_config(config_file: str | Path | None = None, overrides: list[str] = ()) -> RigdConfig:
    data: dict = {}
    source = "defaults"
    if config_file is not None:
        data = read_toml(Path(config_file))
        source = str(config_file)
        validate(data, source, RigdConfig)
    for assignment in overrides:
        data = apply_override(data, assignment, RigdConfig)
        validate(data, f"--set {assignment}", RigdConfig)
    return validate(data, source, RigdConfig)


# ---------------------------------------------------------------- loading and overrides

def _convert_units(raw: dict, model: type[BaseModel], factors: dict[str, str], where: str) -> dict:
    """Scale every dimensioned value in `raw` (nested like `model`) to SI."""
    out = {}
    for key, value in raw.items():
        field = model.model_fields.get(key)
        if field is None:
            out[key] = value  # left for validation to reject with its full path
            continue
        sub = _nested_model(field.annotation)
        if sub is not None and isinstance(value, dict):
            out[key] = _convert_units(value, sub, factors, f"{where}{key}.")
            continue
        dim = (field.json_schema_extra or {}).get("dim")
        if dim is None:
            out[key] = value
            continue
        f = _units.si_factor(dim, factors)
        if isinstance(value, list):
            out[key] = [x * f if isinstance(x, (int, float)) else x for x in value]
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            out[key] = value * f
        else:
            out[key] = value
    return out


def _optional(annotation) -> bool:
    return type(None) in getattr(annotation, "__args__", ())


def _nested_model(annotation) -> type[BaseModel] | None:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in getattr(annotation, "__args__", ()):  # Optional[Model]
        if isinstance(arg, type) and issubclass(arg, BaseModel):
            return arg
    return None


def read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:                      # nested thousands deep: tomllib recurses
        raise ConfigError(f"{path}: not valid TOML: nested too deeply") from None
    except OSError as exc:                      # a directory, no permission
        raise ConfigError(f"{path}: cannot read it: {exc.strerror or exc}") from None


def layer_from_toml(data: dict, source: str, model: type[BaseModel] = TwinConfig) -> dict:
    """A TOML table as an SI dict: its optional [units] table applied and removed."""
    data = copy.deepcopy(data)
    factors = data.pop("units", {})
    if not isinstance(factors, dict):
        raise ConfigError(f"{source}: units: must be a table like {{length = \"in\"}}")
    try:
        _units.check_units(factors)
    except ValueError as exc:
        raise ConfigError(f"{source}: units: {exc}") from None
    return _convert_units(data, model, factors, "")


def deep_merge(base: dict, top: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in top.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word such as crossflow or none


def apply_override(data: dict, assignment: str, model: type[BaseModel] = TwinConfig,
                   option: str = "--set") -> dict:
    """Apply one `a.b.c=value` (SI) to `data`, checking the key path exists in the schema;
    errors name `option` (the command-line option it came from)."""
    source = f"{option} {assignment}"
    if "=" not in assignment:
        raise ConfigError(f"{source}: expected KEY=VALUE, e.g. drag.cd=0.3")
    key, text = (s.strip() for s in assignment.split("=", 1))
    parts = key.split(".")
    out = copy.deepcopy(data)
    node, cls = out, model
    for i, part in enumerate(parts):
        field = cls.model_fields.get(part) if cls is not None else None
        if field is None:
            known = ", ".join(cls.model_fields) if cls is not None else "(none: not a table)"
            guess = did_you_mean(part, cls.model_fields if cls is not None else ())
            raise ConfigError(f"{source}: unknown key '{'.'.join(parts[:i + 1])}'"
                              + (f": did you mean '{'.'.join(parts[:i] + [guess])}'?" if guess else "")
                              + f" (known here: {known})")
        if i == len(parts) - 1:
            value = _parse_value(text)
            if isinstance(value, str) and value.lower() == "none" and _nested_model(field.annotation):
                if not _optional(field.annotation):
                    raise ConfigError(f"{source}: '{key}' is a table that must be there (set its keys instead)")
                node[part] = None
            else:
                node[part] = value
        else:
            here = node.get(part)
            if here is not None and not isinstance(here, dict):
                raise ConfigError(f"{source}: '{'.'.join(parts[:i + 1])}' was set to {here!r}, not a table")
            if here is None:
                node[part] = {}           # an absent optional table (a drogue) begins here
            node = node[part]
            cls = _nested_model(field.annotation)
    return out


def did_you_mean(word: str, known) -> str | None:
    """The closest known name to a misspelt one, or None."""
    import difflib
    known = [str(k) for k in known]
    close = difflib.get_close_matches(str(word), known, n=1, cutoff=0.6)
    if not close:       # a case or separator slip: speed-rad-s, SPEED_RAD_S
        norm = {k.lower().replace("-", "_"): k for k in known}
        close = [norm[w]] if (w := str(word).lower().replace("-", "_")) in norm else []
    return close[0] if close else None


def apply_overrides(data: dict, assignments: list[str], model: type[BaseModel] = TwinConfig,
                    option: str = "--set"):
    """Every `KEY=VALUE` applied, then one validation, so their order does not matter (a law
    and the model it needs, a drogue's mass and diameter, links and a per-joint list); a
    problem names the assignments whose key is on its path (all of them if none is)."""
    for a in assignments:
        data = apply_override(data, a, model, option)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        locs = [".".join(str(p) for p in e["loc"]) for e in exc.errors()]
        keys = {a: a.split("=", 1)[0].strip() for a in assignments}
        culprits = [a for a, k in keys.items() if any(k.startswith(loc) or loc.startswith(k) for loc in locs)]
        raise ConfigError(format_validation_error(exc, " ".join(f"{option} {a}" for a in culprits or assignments),
                                                  model)) from None


def _fields_at(model: type[BaseModel] | None, loc: tuple) -> dict | None:
    """The fields of the (nested) model that `loc` (without its last part) points into."""
    cls = model
    for part in loc:
        if cls is None or isinstance(part, int):
            continue                         # a list index: the same model below
        field = cls.model_fields.get(part) if isinstance(part, str) else None
        if field is None:
            return None
        cls = _nested_model(field.annotation)
    return dict(cls.model_fields) if cls is not None else None


def format_validation_error(exc: ValidationError, source: str, model: type[BaseModel] | None = None) -> str:
    """One line: each problem, naming the source and the dotted key, "; " between. A misspelt key gets its
    "did you mean" and only that line: the required field it stands for is then reported
    missing by pydantic too, which is the same mistake twice."""
    errors = exc.errors()
    lines, guessed = [], set()
    for err in errors:
        if err["type"] != "extra_forbidden":
            continue
        loc = tuple(err["loc"])
        fields = _fields_at(model, loc[:-1]) if model is not None else None
        guess = did_you_mean(loc[-1], fields) if fields else None
        if guess:
            guessed.add(loc[:-1] + (guess,))
    for err in errors:
        loc_t = tuple(err["loc"])
        loc = ".".join(str(p) for p in loc_t)
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "missing" and loc_t in guessed:
            continue                         # its misspelling is reported, with the fix
        if err["type"] == "extra_forbidden":
            fields = _fields_at(model, loc_t[:-1]) if model is not None else None
            guess = did_you_mean(loc_t[-1], fields) if fields else None
            msg = f"unknown key: did you mean '{guess}'?" if guess else "unknown key"
            if fields and not guess:
                msg += f" (known here: {', '.join(fields)})"
        lines.append(f"{source}: {loc or '(top level)'}: {msg}")
    return "; ".join(lines)


def validate(data: dict, source: str, model: type[BaseModel] = TwinConfig):
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source, model)) from None
