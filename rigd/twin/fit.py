"""Fitting twin parameters (drag coefficient, bushing stiffness, ...) to measured steady
verticality and/or tip radius against speed, by least squares on the steady solver.

Each evaluation traces the steady branch from rest and takes, at each measured speed, the
first equilibrium met sweeping up (as the experiment held each speed in turn going up).
Each parameter is fitted in units of its start value, so tether.bending_stiffness (EI,
~1e-7 N m^2) is stepped like drag.cd. Verticality is discontinuous in cd where the jump
crosses a measured speed; the optimizer can stop on either side of such a step.
Confidence intervals: from the Jacobian at the optimum, s^2 (J^T J)^-1, Student t at 95 %.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
from scipy import optimize, stats

from rigd.config import ConfigError, TwinConfig, apply_override, validate
from rigd.twin.branch import SteadySolver, refine_at, trace_branch

COLUMNS = ("verticality_m", "tip_radius_m")
# the fit stops when a step moves the parameters by less than this share of their size: 1e-4
# is a fifth of the finite-difference step and far inside any confidence interval here, and
# scipy's default (1e-8) took twice the evaluations (each one a branch trace, 1-4 s) to get there
XTOL = 1e-4


# A numerical floor on a hold's sigma only (no hold counts as exact); the cameras' own are
# 0.1-0.3 mm. The weights are relative: the confidence interval is scaled by the scatter
# (s^2 of the weighted residuals), so a calibration's common error shows there, not here.
MIN_SIGMA_M = 0.02e-3


def read_camera_holds(run_dir: Path) -> dict[str, np.ndarray] | None:
    """The cameras' measurement of each hold (run.json's segments, or a daemon's camera_holds;
    a hold the camera run flagged `measured: false` is left out): the
    hold's mean speed, tip radius and verticality, and their 1-sigma uncertainties as
    `*_sigma` (at least MIN_SIGMA_M). None when the run has none."""
    import json
    try:
        run = json.loads((run_dir / "run.json").read_text())
    except (OSError, ValueError):
        return None
    def number(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    holds = list(run.get("segments") or []) + list(run.get("camera_holds") or [])   # rigd run's, the daemon's
    rows = [(s.get("mean_rad_s") or s.get("setpoint_rad_s"), s["camera"]) for s in holds
            if isinstance(s, dict) and isinstance(s.get("camera"), dict) and s["camera"].get("measured") is not False
            and all(number(s["camera"].get(c)) for c in COLUMNS)
            and number(s.get("mean_rad_s") or s.get("setpoint_rad_s"))]
    if not rows:
        return None
    out = {"omega_rad_s": np.array([float(w) for w, _ in rows])}
    for c in COLUMNS:
        out[c] = np.array([float(m[c]) for _, m in rows])
        unc = c.replace("_m", "_unc_m")
        out[c + "_sigma"] = np.array([max(float(m[unc]) if number(m.get(unc)) else 0.0, MIN_SIGMA_M)
                                      for _, m in rows])
    return out


def read_run_folder(run_dir: Path, window_s: float = 2.0) -> dict[str, np.ndarray]:
    """The cameras' per-hold measurements when the run has them (read_camera_holds); else the
    measurements marked during a live run: each `mark` whose text holds
    `verticality_m=...` and/or `tip_radius_m=...` (e.g. rig.mark("verticality_m=0.52") once
    the value is read off the scale) gives one point, at the rig's mean measured speed over
    the `window_s` before the mark."""
    from rigd.record.export import read_events, read_scalars
    rrd = run_dir / "run.rrd"
    if not rrd.exists():
        raise ConfigError(f"{run_dir}: no run.rrd (is it a run folder?)")
    cameras = read_camera_holds(run_dir)
    if cameras is not None:
        return cameras
    scalars = read_scalars(rrd)
    if "/rig/speed_rad_s" not in scalars:
        raise ConfigError(f"{run_dir}: its recording has no speeds (a run that never started?)")
    t_speed, speed = scalars["/rig/speed_rad_s"]
    rows: list[dict] = []
    for t, text in read_events(rrd):
        if not text.startswith("mark: "):
            continue
        fields = {}
        for part in text[6:].replace(",", " ").split():
            k, _, v = part.partition("=")
            if k in COLUMNS:
                try:
                    fields[k] = float(v)
                except ValueError:
                    raise ConfigError(f"{run_dir}: mark {text!r}: {k} is not a number") from None
        if fields:
            sel = (t_speed >= t - window_s) & (t_speed <= t)
            rows.append({"omega_rad_s": float(np.mean(speed[sel])), **fields})
    if not rows:
        raise ConfigError(f"{run_dir}: no camera measurements of holds and no marks with verticality_m=... "
                          "or tip_radius_m=...")
    out = {"omega_rad_s": np.array([r["omega_rad_s"] for r in rows])}
    for c in COLUMNS:
        if any(c in r for r in rows):
            out[c] = np.array([r.get(c, np.nan) for r in rows])
    return out


def read_data(path: Path) -> dict[str, np.ndarray]:
    """CSV with omega_rad_s and verticality_m and/or tip_radius_m, or a run folder."""
    if Path(path).is_dir():
        return read_run_folder(Path(path))
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    if not rows or "omega_rad_s" not in rows[0]:
        raise ConfigError(f"{path}: needs a column omega_rad_s and verticality_m and/or tip_radius_m")
    have = [c for c in COLUMNS if c in rows[0]]
    if not have:
        raise ConfigError(f"{path}: no verticality_m or tip_radius_m column")
    out = {"omega_rad_s": np.array([float(r["omega_rad_s"]) for r in rows])}
    for c in have:
        out[c] = np.array([float(r[c]) if r[c] not in ("", None) else np.nan for r in rows])
    return out


def model_curves(cfg: TwinConfig, omegas: np.ndarray, ds: float = 0.3) -> dict[str, np.ndarray]:
    """Steady verticality and tip radius at each speed, the first met sweeping up from rest.
    The branch is traced with steps of up to `ds` (0.3 gives the same equilibria as the
    branch command's 0.12 to 1e-12 m on both presets, in about half the time)."""
    solver = SteadySolver(cfg)
    ys: list = []
    trace_branch(cfg, 0.0, float(np.max(omegas)) + 0.05, ds=ds, solver=solver, raw=ys, stability=False)
    vert, tip = [], []
    for w in omegas:
        y = refine_at(solver, ys, float(w))
        if not y:
            raise RuntimeError(f"no equilibrium at {w} rad/s on the branch from rest")
        obs = solver.observe(y[0][:-1], float(w))
        vert.append(obs.verticality_m)
        tip.append(obs.tip_radius_m)
    return {"verticality_m": np.array(vert), "tip_radius_m": np.array(tip)}


def _with(base: dict, keys: list[str], values) -> TwinConfig:
    data = base
    for k, v in zip(keys, values):
        data = apply_override(data, f"{k}={float(v)!r}")
    return validate(data, "fit", TwinConfig)


def fit(cfg: TwinConfig, data: dict[str, np.ndarray], keys: list[str]) -> dict:
    base = cfg.model_dump()
    x0 = []
    for k in keys:
        node = base
        for part in k.split("."):
            if not isinstance(node, dict) or part not in node:
                raise ConfigError(f"--param {k}: unknown key")
            node = node[part]
        if not isinstance(node, (int, float)) or isinstance(node, bool):
            raise ConfigError(f"--param {k}: not a number ({node!r})")
        x0.append(float(node))
    x0 = np.array(x0)
    # each parameter in units of its start value, so one whose scale is 1e-7 (EI, N m^2) is
    # stepped like drag.cd; one that starts at 0 starts there, in units of 1
    scale = np.where(np.abs(x0) > 0, np.abs(x0), 1.0)
    columns = [c for c in COLUMNS if c in data]
    w = data["omega_rad_s"]

    from rigd.progress import bar
    evaluations = bar(desc="fit", unit="eval")

    started = False

    def residuals(z):
        # the first evaluation is the start, outside the safety net: a configuration the model
        # cannot solve at all (a horizontal wind, a solver failure) is the user's error, named
        # as such, not a flat residual that makes every parameter look idle
        nonlocal started
        evaluations.update(1)
        try:
            curves = model_curves(_with(base, keys, z * scale), w)
        except (RuntimeError, ValueError, ConfigError) as exc:
            if isinstance(exc, ConfigError) and not started:
                raise
            if not started:
                raise ConfigError(f"the fit's start ({', '.join(keys)} as configured) cannot be solved: {exc}") from None
            return np.full(sum(np.isfinite(data[c]).sum() for c in columns), 1e3)
        started = True
        # residuals in units of each point's sigma where the data states one (cameras)
        return np.concatenate([((curves[c] - data[c]) / data.get(c + "_sigma", 1.0))[np.isfinite(data[c])]
                               for c in columns])

    lower = np.where(x0 >= 0, 0.0, -np.inf)
    with evaluations:
        sol = optimize.least_squares(residuals, x0 / scale, x_scale=1.0, bounds=(lower, np.inf),
                                     diff_step=1e-3, xtol=XTOL)
    est = sol.x * scale
    # a parameter the curves do not depend on (a cd under a Reynolds law, a viscosity under
    # constant ones) is not fitted: say so instead of an interval of -inf..inf
    idle = [k for k, col in zip(keys, sol.jac.T) if not np.any(col)]
    if idle:
        raise ConfigError(f"--param {idle[0]}: the model's curves do not depend on it in this configuration "
                          "(e.g. drag.cd under drag.law=white: fit drag.law_factor), so it cannot be fitted")
    weighted = any(c + "_sigma" in data for c in columns)
    res = sol.fun
    dof = max(len(res) - len(keys), 1)
    s2 = float(res @ res) / dof
    jac = sol.jac / scale[None, :]
    try:
        cov = s2 * np.linalg.inv(jac.T @ jac)
        half = stats.t.ppf(0.975, dof) * np.sqrt(np.diag(cov))
    except np.linalg.LinAlgError:
        half = np.full(len(keys), np.inf)
    res_m = res
    if weighted:                           # back to metres for the report
        parts = np.split(res, np.cumsum([np.isfinite(data[c]).sum() for c in columns])[:-1])
        res_m = np.concatenate([part * np.broadcast_to(data.get(c + "_sigma", 1.0), data[c].shape)[np.isfinite(data[c])]
                                for c, part in zip(columns, parts)])
    return {"params": {k: {"estimate": float(e), "ci95": [float(e - h), float(e + h)], "start": float(s)}
                       for k, e, h, s in zip(keys, est, half, x0)},
            "rms_residual_m": float(np.sqrt(np.mean(res_m ** 2))), "points": int(len(res)),
            "residuals_m": [float(r) for r in res_m], "weighted": weighted,
            **({"weights": "relative: 1/sigma^2 of each point's stated sigma; the confidence interval is "
                           "scaled by the weighted residuals' scatter"} if weighted else {}),
            "evaluations": int(sol.nfev), "success": bool(sol.success)}
