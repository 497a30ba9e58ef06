"""Speed schedules: a TOML file with a top-level `name` and an array `[[segment]]`, each
with a `kind` (contract). Validated before anything moves; errors name the file, the
segment and the field, one line each (a misspelled field: "did you mean ...").

kinds: hold (speed, duration_s)               ramp (to, duration_s | rate)
       step (to, duration_s)                  settle (speed, tolerance_frac, min_s, timeout_s)
       adams-step (x0, h0, x1, h1: speed = STEP(t, x0, h0, x1, h1) over t in [0, x1])
       mark (text)                            repeat (count, [[segment.segment]] body)
       staircase (from, to, step | speeds, [[segment.segment]] body, run once per speed)
       pause (text, stop=false: wait for the operator; `rigd resume` or Enter)
       shape (verticality | tip_radius, duration_s, branch = auto|wide|narrow, rate: hold a
              shape, not a speed; resolved at load against the twin, rigd.schedule.shape)

Units. SI inside, converted once here. A speed is given either in a field named for its
unit (`speed_rad_s`, `to_rad_s`, `max_speed_rad_s`, `rate_rad_s2`: always rad/s, as
before) or in the neutral field (`speed`, `to`, `max_speed`, `rate`; a staircase's `from`,
`to`, `step`, `speeds`; adams-step's `h0`, `h1`) as a number in the file's `units`
("rad/s", the default, or "rpm"; a rate then in rad/s^2 or rpm/s) or as a string with its
unit: "120 rpm", "12.5 rad/s", "30 rpm/s", "3 rad/s^2". Not both forms of one field.

Staircase: `from`, `to`, `step` (to is included when it falls on a step; a step is always
positive, the stairs go from `from` towards `to`) or a list `speeds`. Its body runs once per
speed; in the body a hold or settle without a speed, or a ramp or step without a `to`, uses
the stair's speed, and a mark's text may say {speed} (in the staircase's unit, as written),
{unit}, {speed_rad_s} or {speed_rpm}. Outside a staircase every speed must be given.

Ramp by rate: `rate` (or `rate_rad_s2`) instead of `duration_s`; the duration is
|to - start| / rate from the setpoint the ramp starts at (known when it starts).

Pause: holds the motor at the current setpoint (`stop = true`: stops it, disarmed, and
re-arms on resume; the next segment then starts from 0) until the operator resumes: the
daemon's `resume` request (`rigd resume`), or Enter on a standalone `rigd run` in a terminal.
A standalone run whose stdin is not a terminal refuses a schedule with a pause, before
anything moves (it could never be resumed).

Abort conditions: a top-level `[abort]` table (checked through the whole run) and/or an
`abort = {...}` on any segment (checked while it runs), with any of
  speed_error (rad/s, or "N rpm")  |speed - setpoint| of the observer above this ...
  speed_error_frac                 ... or above this fraction of the setpoint ...
  tip_radius_m = [lo, hi]          the lockstep twin's tip radius outside the range ...
  verticality_m = [lo, hi]         the twin's verticality (tow point height - tip height) ...
  for_s (default 1)                ... continuously for this long (rig time)
  max_time_s (top level only)      the run's elapsed time passes this
end the run with status "aborted" and the cause in words (exit 3). Twin conditions need the
lockstep twin: a run without one is refused at start.

End policy: top-level `end = "stop"` (default: the motor is stopped, confirmed) or
`end = "hold"` (the motor keeps the last setpoint: the daemon holds it until the next job or
`stop`; a standalone `rigd run` has no one left to hold it and says so, stopping at exit).
"""
from __future__ import annotations

import difflib
import math
import re
import tomllib
from pathlib import Path
from typing import Annotated, Iterator, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator

MAX_SPEED = 60.0     # rad/s; a schedule may lower it, never raise it
MAX_SEGMENT_S = 7 * 86400.0     # one segment: a week at most
MAX_TOTAL_S = 7 * 86400.0       # a whole schedule, repeats expanded, at its longest
MAX_PRIMITIVES = 100_000        # segments once repeats are expanded (counted, not expanded)
# the TOML text of a schedule: MAX_PRIMITIVES explicit segments of the usual form are ~6 MB;
# the daemon's request line (rigd.service.protocol.MAX_LINE) is sized from this
MAX_TEXT_BYTES = 8 * 1024 * 1024
MIN_SEGMENT_S = 0.01            # one control tick: every timed segment commands the motor
RPM = 2 * math.pi / 60          # rad/s per rpm


class _Strict(BaseModel):
    # strict: `true` is not 1 rad/s, nor "12" a number (unit strings are converted before)
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


Range = Annotated[list[float], Field(min_length=2, max_length=2)]


class SegmentAbort(_Strict):
    speed_error_rad_s: float | None = Field(None, gt=0)
    speed_error_frac: float | None = Field(None, gt=0, le=1)
    tip_radius_m: Range | None = None
    verticality_m: Range | None = None
    for_s: float = Field(1.0, ge=0, le=MAX_SEGMENT_S)

    @model_validator(mode="after")
    def _ranges(self):
        for f in ("tip_radius_m", "verticality_m"):
            r = getattr(self, f)
            if r is not None and not r[0] < r[1]:
                raise ValueError(f"{f}: [low, high] with low < high")
        if not self.conditions():
            raise ValueError("no condition (speed_error, speed_error_frac, tip_radius_m, verticality_m"
                             + (", max_time_s" if isinstance(self, ScheduleAbort) else "") + ")")
        return self

    def conditions(self) -> list[str]:
        return [f for f in ("speed_error_rad_s", "speed_error_frac", "tip_radius_m", "verticality_m",
                            "max_time_s") if getattr(self, f, None) is not None]

    @property
    def needs_twin(self) -> bool:
        return self.tip_radius_m is not None or self.verticality_m is not None


class ScheduleAbort(SegmentAbort):
    max_time_s: float | None = Field(None, ge=MIN_SEGMENT_S, le=MAX_TOTAL_S)


class _Seg(_Strict):
    note: str | None = None
    abort: SegmentAbort | None = None
    # a primitive a shape segment expanded into: {"segment": its path, "role": ..., and on its
    # final hold what was asked and planned} (rigd.schedule.shape); never read from a file
    _shape: dict | None = PrivateAttr(default=None)

    @property
    def shape_tag(self) -> dict | None:
        return self._shape


class Hold(_Seg):
    kind: Literal["hold"]
    speed_rad_s: float | None = Field(None, ge=0)       # None: the staircase's speed
    duration_s: float = Field(ge=MIN_SEGMENT_S, le=MAX_SEGMENT_S)


class Ramp(_Seg):
    kind: Literal["ramp"]
    to_rad_s: float | None = Field(None, ge=0)
    duration_s: float | None = Field(None, ge=MIN_SEGMENT_S, le=MAX_SEGMENT_S)
    rate_rad_s2: float | None = Field(None, gt=0, le=1000)

    @model_validator(mode="after")
    def _duration_or_rate(self):
        if (self.duration_s is None) == (self.rate_rad_s2 is None):
            raise ValueError("give duration_s or rate (rate_rad_s2), one of them")
        return self

    def resolved(self, start: float) -> "Ramp":
        """With its duration, from the setpoint it starts at (a ramp given by rate)."""
        if self.rate_rad_s2 is None:
            return self
        d = abs((self.to_rad_s or 0.0) - start) / self.rate_rad_s2
        return self.model_copy(update={"duration_s": round(max(d, MIN_SEGMENT_S), 9)})


class Step(_Seg):
    kind: Literal["step"]
    to_rad_s: float | None = Field(None, ge=0)
    duration_s: float = Field(ge=MIN_SEGMENT_S, le=MAX_SEGMENT_S)


class Settle(_Seg):
    kind: Literal["settle"]
    speed_rad_s: float | None = Field(None, gt=0)
    tolerance_frac: float = Field(gt=0, le=0.5)
    min_s: float = Field(ge=MIN_SEGMENT_S, le=MAX_SEGMENT_S)
    timeout_s: float = Field(ge=MIN_SEGMENT_S, le=MAX_SEGMENT_S)

    @model_validator(mode="after")
    def _timeout_covers_min(self):
        if self.timeout_s < self.min_s:
            raise ValueError("timeout_s must be at least min_s")
        return self


class AdamsStep(_Seg):
    kind: Literal["adams-step"]
    x0: float = Field(ge=0)
    h0: float = Field(ge=0)
    x1: float = Field(ge=MIN_SEGMENT_S, le=MAX_SEGMENT_S)
    h1: float = Field(ge=0)

    @model_validator(mode="after")
    def _order(self):
        if self.x1 <= self.x0:
            raise ValueError("x1 must exceed x0")
        return self


class Mark(_Seg):
    kind: Literal["mark"]
    text: str = Field(min_length=1, max_length=1000)


class Pause(_Seg):
    kind: Literal["pause"]
    text: str | None = Field(None, max_length=1000)   # shown to the operator
    stop: bool = False                                # True: motor stopped while paused


SHAPE_RATE = 2.0           # rad/s^2: a shape segment's ramps unless it gives `rate`


class Shape(_Seg):
    """Hold a shape: the speed comes from the twin's steady branch (rigd.schedule.shape
    resolves it at load into ramps and holds, the `plan`)."""
    kind: Literal["shape"]
    verticality_m: float | None = Field(None, gt=0, le=100)
    tip_radius_m: float | None = Field(None, gt=0, le=100)
    speed_rad_s: float | None = Field(None, gt=0)     # a speed on a branch ("narrow at 7 rad/s")
    duration_s: float = Field(ge=MIN_SEGMENT_S, le=MAX_SEGMENT_S)      # at the target speed
    branch: Literal["auto", "wide", "narrow"] = "auto"
    rate_rad_s2: float = Field(SHAPE_RATE, gt=0, le=1000)              # of its ramps
    tolerance_frac: float = Field(0.02, gt=0, le=0.5)                  # "reached": the twin within this
    _plan: list | None = PrivateAttr(default=None)

    @model_validator(mode="after")
    def _one_shape(self):
        if sum(v is not None for v in (self.verticality_m, self.tip_radius_m, self.speed_rad_s)) != 1:
            raise ValueError("give verticality, tip_radius or speed, one of them (e.g. verticality = \"60 cm\", "
                             "or speed = 7 with branch = \"narrow\")")
        return self

    @property
    def quantity(self) -> str:
        return "verticality" if self.verticality_m is not None else (
            "tip_radius" if self.tip_radius_m is not None else "speed")

    @property
    def target(self) -> float:
        """What it asks: m (a shape) or rad/s (a speed on a branch)."""
        return {"verticality": self.verticality_m, "tip_radius": self.tip_radius_m,
                "speed": self.speed_rad_s}[self.quantity]

    @property
    def plan(self) -> list | None:
        """The primitives it runs as (set by rigd.schedule.shape.resolve; None before)."""
        return self._plan


class Repeat(_Seg):
    kind: Literal["repeat"]
    count: int = Field(ge=1, le=10000)
    segment: list["Segment"] = Field(min_length=1)


class Staircase(_Seg):
    kind: Literal["staircase"]
    from_rad_s: float | None = Field(None, ge=0)
    to_rad_s: float | None = Field(None, ge=0)
    step_rad_s: float | None = Field(None, gt=0)
    speeds_rad_s: list[Annotated[float, Field(ge=0)]] | None = Field(None, min_length=1, max_length=10000)
    unit: Literal["rad/s", "rpm"] = "rad/s"           # for {speed} in a mark's text
    segment: list["Segment"] = Field(min_length=1)
    _stairs_rad_s: list[float] = PrivateAttr(default_factory=list)

    @model_validator(mode="after")
    def _stairs(self):
        ranged = [f for f in ("from_rad_s", "to_rad_s", "step_rad_s") if getattr(self, f) is not None]
        if self.speeds_rad_s is not None:
            if ranged:
                raise ValueError("give from/to/step or speeds, not both")
            return self
        if len(ranged) != 3:
            raise ValueError("give from, to and step (or a list speeds)")
        span = abs(self.to_rad_s - self.from_rad_s)
        n = int(math.floor(span / self.step_rad_s + 1e-9))
        if n + 1 > 10000:
            raise ValueError(f"{n + 1} stairs; the limit is 10000")
        sign = 1.0 if self.to_rad_s >= self.from_rad_s else -1.0
        self._stairs_rad_s = [round(self.from_rad_s + sign * k * self.step_rad_s, 12) for k in range(n + 1)]
        return self

    @property
    def stairs(self) -> list[float]:
        """The speeds, rad/s, in order."""
        return self.speeds_rad_s if self.speeds_rad_s is not None else self._stairs_rad_s

    @model_validator(mode="after")
    def _texts(self):
        sample = self.label(self.stairs[0])

        def check(segs, where):
            for j, s in enumerate(segs, 1):
                if isinstance(s, Mark):
                    try:
                        s.text.format(**sample)
                    except (KeyError, IndexError, ValueError) as exc:
                        raise ValueError(f"body segment {where}{j} (mark): text: {s.text!r}: {exc} (placeholders: "
                                         "{speed}, {unit}, {speed_rad_s}, {speed_rpm}; {{ }} for braces)") from None
                elif isinstance(s, Repeat):
                    check(s.segment, f"{where}{j}.")
        check(self.segment, "")
        return self

    def label(self, v: float) -> dict:
        shown = v / RPM if self.unit == "rpm" else v
        return {"speed": f"{shown:.10g}", "unit": self.unit, "speed_rad_s": f"{v:.10g}",
                "speed_rpm": f"{v / RPM:.10g}"}


Segment = Annotated[Union[Hold, Ramp, Step, Settle, AdamsStep, Mark, Pause, Shape, Repeat, Staircase],
                    Field(discriminator="kind")]
Repeat.model_rebuild()
Staircase.model_rebuild()
KINDS = {c.model_fields["kind"].annotation.__args__[0]: c
         for c in (Hold, Ramp, Step, Settle, AdamsStep, Mark, Pause, Shape, Repeat, Staircase)}
SPEED_FIELDS = ("speed_rad_s", "to_rad_s", "h0", "h1")


class Schedule(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    name: str = Field(min_length=1)
    units: Literal["rad/s", "rpm"] = "rad/s"          # of neutral fields, as written (converted)
    max_speed_rad_s: float = Field(MAX_SPEED, gt=0, le=MAX_SPEED)
    end: Literal["stop", "hold"] = "stop"
    abort: ScheduleAbort | None = None
    segment: list[Segment] = Field(min_length=1)

    @model_validator(mode="after")
    def _speeds_within_limit(self):
        count, longest = size(self.segment)
        if count > MAX_PRIMITIVES:
            raise ValueError(f"{count} segments once repeats are expanded; the limit is {MAX_PRIMITIVES}")
        if longest > MAX_TOTAL_S:
            raise ValueError(f"the schedule can take {longest / 86400:.1f} days; the limit is "
                             f"{MAX_TOTAL_S / 86400:g} days")
        over = self.first_speed_above(self.max_speed_rad_s)
        if over:
            raise ValueError(f"{over} exceeds max_speed_rad_s {self.max_speed_rad_s}")
        for i, seg in enumerate(self.segment, 1):
            if isinstance(seg, (Repeat, Staircase)) and any(isinstance(s, Shape) for _, s in _unique(seg.segment)):
                raise ValueError(f"segment {i} ({seg.kind}): a shape segment goes at the top level of the schedule "
                                 "(its path depends on the speed it starts from)")
        for place, seg, stairs in _places(self.segment):
            if isinstance(seg, Settle) and seg.speed_rad_s == 0:
                raise ValueError(f"{place}: {_field_words('speed_rad_s', stairs)}: a settle needs a speed above 0 "
                                 "(a staircase's speed 0 cannot be settled)")
        return self

    def fingerprint(self) -> str:
        """What identifies this schedule for a resume: sha256 of its validated form (as
        run.json keeps it), so a run folder's schedule and a file can be compared."""
        return schedule_fingerprint(self.model_dump())

    def first_speed_above(self, limit: float) -> str | None:
        """Where the schedule first asks for more than `limit` rad/s, in words (None: nowhere):
        in a staircase, the staircase, the stair and its speed as the file wrote them, the body
        segment, and the path the dry run lists it at ("segment 1 (staircase), stair 20 of 29
        (31 rad/s), body segment 1 (settle; 1.1#20 in the dry run): speed 31.0")."""
        for place, seg, stairs in _places(self.segment):
            for field in SPEED_FIELDS:
                v = getattr(seg, field, None)
                if v is not None and v > limit:
                    return f"{place}: {_field_words(field, stairs)}: {v if len(repr(v)) <= 10 else f'{v:.6g}'}"
        return None

    def speed_refusal(self, source: str, limit: float) -> str | None:
        """The one line a run (`rigd run`, the daemon, the web page's dry run) is refused with
        where the schedule asks for more than control.max_speed_rad_s `limit`; None if nowhere."""
        over = self.first_speed_above(limit)
        return f"{source}: {over} exceeds control.max_speed_rad_s {limit:g}" if over else None

    def primitives(self) -> list[tuple[str, object]]:
        """Repeats and staircases expanded, staircase speeds filled in, ramps by rate given
        their duration from the setpoint chain (from 0 at the start and after a stopping
        pause). Bounded by MAX_PRIMITIVES."""
        out, sp = [], 0.0
        for path, seg in flatten(self.segment):
            if isinstance(seg, Ramp):
                seg = seg.resolved(sp)
            out.append((path, seg))
            sp = next_setpoint(seg, sp)
        return out

    def shapes(self) -> list[tuple[str, "Shape"]]:
        """The shape segments (top level only), with their paths."""
        return [(str(i), s) for i, s in enumerate(self.segment, 1) if isinstance(s, Shape)]

    def has_pause(self) -> bool:
        return any(isinstance(s, Pause) for _, s in _unique(self.segment))

    def needs_twin(self) -> str | None:
        """Where an abort condition needs the lockstep twin, in words (None: nowhere)."""
        if self.abort is not None and self.abort.needs_twin:
            return "abort (top level)"
        for path, seg in _unique(self.segment, containers=True):
            if seg.abort is not None and seg.abort.needs_twin:
                return f"segment {path} ({seg.kind}): abort"
        return None


def schedule_fingerprint(dumped: dict) -> str:
    """sha256 of a schedule's model_dump(), or of the same dict read back from run.json."""
    import hashlib
    import json
    canonical = json.dumps(json.loads(json.dumps(dumped)), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def next_setpoint(seg, sp: float) -> float:
    """The setpoint after `seg`, which began at `sp` (a stopping pause: 0)."""
    if isinstance(seg, Pause):
        return 0.0 if seg.stop else sp
    from rigd.schedule.profile import end_setpoint
    return end_setpoint(seg, sp)


def _fill(seg, stair: float | None, label: dict | None, inherited: SegmentAbort | None = None):
    """A body segment with the stair's speed where it gave none, and its text formatted."""
    update = {}
    if stair is not None:
        for f in ("speed_rad_s", "to_rad_s"):
            if f in type(seg).model_fields and getattr(seg, f) is None:
                update[f] = stair
        if isinstance(seg, Mark) and label is not None:
            update["text"] = seg.text.format(**label)
    if inherited is not None and seg.abort is None:
        update["abort"] = inherited
    return seg.model_copy(update=update) if update else seg


def flatten(segments, prefix: str = "", stair: float | None = None, label: dict | None = None,
            abort: SegmentAbort | None = None) -> Iterator[tuple[str, object]]:
    """Repeats and staircases unrolled, lazily; each primitive with its path ("3", "4.2#1" =
    repeat or staircase 4, body 2, pass 1). A container's `abort` applies to its body."""
    for i, seg in enumerate(segments, 1):
        path = f"{prefix}{i}"
        inner = seg.abort if seg.abort is not None else abort
        if isinstance(seg, Repeat):
            for k in range(1, seg.count + 1):
                for p, s in flatten(seg.segment, f"{path}.", stair, label, inner):
                    yield (f"{p}#{k}" if "#" not in p else p), s
        elif isinstance(seg, Staircase):
            for k, v in enumerate(seg.stairs, 1):
                for p, s in flatten(seg.segment, f"{path}.", v, seg.label(v), inner):
                    yield (f"{p}#{k}" if "#" not in p else p), s
        elif isinstance(seg, Shape):
            if seg.plan is None:
                raise ScheduleError(f"segment {path} (shape): not resolved against a twin yet "
                                    "(rigd.schedule.shape.resolve)")
            for k, s in enumerate(seg.plan, 1):
                yield f"{path}.{k}", _fill(s, None, None, inner)
        else:
            yield path, _fill(seg, stair, label, abort)


def _unique(segments, prefix: str = "", stair: float | None = None, label: dict | None = None,
            containers: bool = False) -> Iterator[tuple[str, object]]:
    """Each primitive once (a repeat's body once; a staircase's body once per speed, with
    it), with its path; with `containers`, the repeats and staircases too."""
    for i, seg in enumerate(segments, 1):
        path = f"{prefix}{i}"
        if isinstance(seg, Repeat):
            if containers:
                yield path, seg
            yield from _unique(seg.segment, f"{path}.", stair, label, containers)
        elif isinstance(seg, Staircase):
            if containers:
                yield path, seg
            for v in seg.stairs:
                yield from _unique(seg.segment, f"{path}.", v, seg.label(v), containers)
        else:
            yield path, _fill(seg, stair, label)


def _places(segments, words: str = "", prefix: str = "", suffix: str = "", stair: float | None = None,
            label: dict | None = None) -> Iterator[tuple[str, object, frozenset]]:
    """Each primitive once, as _unique, with where it is in words and the fields it takes
    from its stair: (place, segment filled in, those fields). A repeat's body is named in its
    first pass, a staircase's once per stair: "segment 2 (repeat), pass 1 of 3, body segment 1
    (hold; 2.1#1 in the dry run)", "segment 1 (staircase), stair 3 of 14 (14 rad/s), body
    segment 1 (settle; 1.1#3 in the dry run)"."""
    for i, seg in enumerate(segments, 1):
        path = f"{prefix}{i}"
        here = f"{words}, body segment {i} ({seg.kind}" if words else f"segment {i} ({seg.kind}"
        if isinstance(seg, Repeat):
            yield from _places(seg.segment, f"{here}), pass 1 of {seg.count}", f"{path}.", "#1",
                               stair, label)
        elif isinstance(seg, Staircase):
            n = len(seg.stairs)
            for k, v in enumerate(seg.stairs, 1):
                lab = seg.label(v)
                yield from _places(seg.segment, f"{here}), stair {k} of {n} ({lab['speed']} {lab['unit']})",
                                   f"{path}.", f"#{k}", v, lab)
        else:
            stairs = frozenset(f for f in ("speed_rad_s", "to_rad_s")
                               if stair is not None and f in type(seg).model_fields and getattr(seg, f) is None)
            where = f"{here}; {path}{suffix} in the dry run)" if suffix else f"{here})"
            yield where, _fill(seg, stair, label), stairs


def _field_words(field: str, stairs: frozenset) -> str:
    """A speed field as the file has it: the SI name it gave, or the stair's own speed."""
    return {"speed_rad_s": "speed", "to_rad_s": "to"}[field] + " (the stair's)" if field in stairs else field


def size(segments) -> tuple[int, float]:
    """(primitives, longest total time) with repeats counted, not expanded."""
    from rigd.schedule.profile import nominal_duration
    count, longest = 0, 0.0
    for seg in segments:
        if isinstance(seg, (Repeat, Staircase)):
            n, t = size(seg.segment)
            k = seg.count if isinstance(seg, Repeat) else len(seg.stairs)
            count, longest = count + k * n, longest + k * t
        elif isinstance(seg, Ramp) and seg.duration_s is None:
            count, longest = count + 1, longest + MAX_SPEED / seg.rate_rad_s2
        elif isinstance(seg, Shape):            # at most: down or up past a fold, its dwell, back, the hold
            count, longest = count + 4, longest + seg.duration_s + 60.0 + 3 * MAX_SPEED / seg.rate_rad_s2
        else:
            count, longest = count + 1, longest + nominal_duration(seg)[1]
    return count, longest


class ScheduleError(ValueError):
    pass


# ---------------------------------------------------------------- units, once, at loading
_NEUTRAL = {   # kind -> {neutral field: (SI field, quantity)}
    "hold": {"speed": ("speed_rad_s", "speed")},
    "settle": {"speed": ("speed_rad_s", "speed")},
    "ramp": {"to": ("to_rad_s", "speed"), "rate": ("rate_rad_s2", "rate")},
    "step": {"to": ("to_rad_s", "speed")},
    "adams-step": {"h0": ("h0", "speed"), "h1": ("h1", "speed")},
    "staircase": {"from": ("from_rad_s", "speed"), "to": ("to_rad_s", "speed"),
                  "step": ("step_rad_s", "speed"), "speeds": ("speeds_rad_s", "speeds")},
    "shape": {"verticality": ("verticality_m", "length"), "tip_radius": ("tip_radius_m", "length"),
              "speed": ("speed_rad_s", "speed"), "rate": ("rate_rad_s2", "rate")},
}
_ABORT_NEUTRAL = {"speed_error": ("speed_error_rad_s", "speed")}
_TOP_NEUTRAL = {"max_speed": ("max_speed_rad_s", "speed")}
_UNITS = {"speed": {"rad/s": 1.0, "rpm": RPM},
          "rate": {"rad/s^2": 1.0, "rad/s2": 1.0, "rad/s/s": 1.0, "rad/s²": 1.0, "rpm/s": RPM}}
_FILE_RATE = {"rad/s": "rad/s^2", "rpm": "rpm/s"}
_VALUE = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([a-zA-Z/^²0-9]+)\s*$")


class UnitError(ValueError):
    """A value whose unit is missing or unknown (its message names the value and the units)."""


def parse_length(value) -> float:
    """A length as a string with its unit ("60 cm", "24 in", "0.6 m") -> m. A bare number is
    refused: the file's `units` are of speeds, and a length has no default unit."""
    from rigd.units import LENGTH
    known = ", ".join(LENGTH)
    given = value
    if isinstance(value, str):
        try:
            value = float(value)           # "60": a number with no unit (the regex would read "6" "0")
        except ValueError:
            pass
    if isinstance(value, str):
        m = _VALUE.match(value)
        if not m:
            raise UnitError(f"{value!r}: expected a length with its unit ({known}), e.g. \"60 cm\"")
        unit = m.group(2).lower()
        if unit not in LENGTH:
            raise UnitError(f"{value!r}: unknown unit {unit!r} ({known})")
        return float(m.group(1)) * LENGTH[unit]
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        shown = given.strip() if isinstance(given, str) else repr(given)      # as written: "60", not 60.0
        raise UnitError(f"{shown}: give the unit, e.g. \"{value:g} cm\" or \"{value:g} m\" (or the field "
                         "in metres, with _m after its name)")
    raise UnitError(f"expected a string with a length unit, got {type(value).__name__}")


def _si(value, quantity: str, units: str):
    """A number in the file's units, or a string "120 rpm" -> rad/s (or rad/s^2); a length
    string "60 cm" -> m."""
    if quantity == "length":
        return parse_length(value)
    kind = "rate" if quantity == "rate" else "speed"
    if isinstance(value, bool):
        raise UnitError(f"expected a number or a string with a unit, got {value!r}")
    if isinstance(value, (int, float)):
        unit = _FILE_RATE[units] if kind == "rate" else units
        return value * _UNITS[kind][unit] if _UNITS[kind][unit] != 1.0 else value
    if isinstance(value, str):
        m = _VALUE.match(value)
        known = ", ".join(_UNITS[kind])
        if not m:
            raise UnitError(f"{value!r}: expected a number with a unit ({known}), e.g. "
                             + ('"30 rpm/s"' if kind == "rate" else '"120 rpm"'))
        unit = m.group(2).lower()               # "120 RPM" is what people write too
        if unit not in _UNITS[kind]:
            raise UnitError(f"{value!r}: unknown unit {unit!r} ({known})")
        return float(m.group(1)) * _UNITS[kind][unit]
    raise UnitError(f"expected a number or a string with a unit, got {type(value).__name__}")


def _unit_of(value, units: str) -> str:
    if isinstance(value, str):
        m = _VALUE.match(value)
        if m and m.group(2).lower() == "rpm":
            return "rpm"
        return "rad/s"
    return units


def _convert_fields(node: dict, table: dict, units: str, where: str, origin: dict) -> dict:
    out = dict(node)
    renamed = {}
    for neutral, (si, quantity) in table.items():
        if neutral not in node:
            continue
        if si != neutral and si in node:
            raise ScheduleError(f"{where}{neutral}: give {neutral} or {si}, not both")
        value = node[neutral]
        try:
            if quantity == "speeds":
                if not isinstance(value, list):
                    raise UnitError("expected a list of speeds")
                conv = [_si(v, "speed", units) for v in value]
            else:
                conv = _si(value, quantity, units)
        except UnitError as exc:
            raise ScheduleError(f"{where}{neutral}: {exc}") from None
        del out[neutral]
        out[si] = conv
        if si != neutral:
            renamed[si] = f"{neutral} = {value!r}" if isinstance(value, str) else neutral
    if renamed:
        origin[id(out)] = renamed
    return out


def _convert(data: dict, source: str, origin: dict) -> dict:
    """The neutral and unit-string fields -> SI fields (rad/s, rad/s^2), once."""
    units = data.get("units", "rad/s")
    if units not in ("rad/s", "rpm"):
        raise ScheduleError(f"{source}: units: {units!r}: expected \"rad/s\" or \"rpm\"")
    out = _convert_fields(data, _TOP_NEUTRAL, units, f"{source}: ", origin)
    if isinstance(out.get("abort"), dict):
        out["abort"] = _convert_fields(out["abort"], _ABORT_NEUTRAL, units, f"{source}: abort: ", origin)

    def walk(segs, prefix):
        if not isinstance(segs, list):
            return segs
        res = []
        for i, seg in enumerate(segs):
            if not isinstance(seg, dict):
                res.append(seg)
                continue
            kind = seg.get("kind")
            where = f"{source}: {prefix}segment {i + 1} ({kind if isinstance(kind, str) else '?'}): "
            new = _convert_fields(seg, _NEUTRAL.get(kind, {}), units, where, origin)
            if kind == "staircase" and "unit" not in seg:
                first = seg.get("from", (seg.get("speeds") or [None])[0] if isinstance(seg.get("speeds"), list) else None)
                new["unit"] = "rad/s" if "from_rad_s" in seg or "speeds_rad_s" in seg else _unit_of(first, units)
            if isinstance(new.get("abort"), dict):
                new["abort"] = _convert_fields(new["abort"], _ABORT_NEUTRAL, units, where + "abort: ", origin)
            if "segment" in new:
                new["segment"] = walk(new["segment"], "")
            res.append(new)
        return res

    if "segment" in out:
        out["segment"] = walk(out["segment"], "")
    return out


# ---------------------------------------------------------------- errors
def _describe(loc: tuple, data: dict, origin: dict) -> tuple[str, dict | None, str | None]:
    """('segment', 2, 'ramp', 'to_rad_s') -> 'segment 3 (ramp): to_rad_s' (the field as the
    file wrote it), with the node and field it names."""
    parts, node, i = [], data, 0
    loc = list(loc)
    field = None
    while i < len(loc):
        key = loc[i]
        if key == "segment" and i + 1 < len(loc) and isinstance(loc[i + 1], int):
            idx = loc[i + 1]
            segs = node.get("segment", []) if isinstance(node, dict) else []
            seg = segs[idx] if isinstance(segs, list) and idx < len(segs) else {}
            kind = seg.get("kind", "?") if isinstance(seg, dict) else "?"
            parts.append(f"segment {idx + 1} ({kind})")
            node = seg
            i += 2
            if i < len(loc) and loc[i] == kind:     # the discriminator's own level
                i += 1
            continue
        if key == "abort" and isinstance(node, dict) and isinstance(node.get("abort"), dict):
            parts.append("abort")
            node = node["abort"]
            i += 1
            continue
        if isinstance(node, dict) and isinstance(key, str) and i == len(loc) - 1:
            field = key
            key = origin.get(id(node), {}).get(key, key)
        parts.append(str(key))
        i += 1
    return (": ".join(parts) if parts else "(top level)"), node, field


def _fields_of(node) -> list[str]:
    """The field names a node may have, SI and neutral."""
    if not isinstance(node, dict):
        return []
    if "kind" in node and node.get("kind") in KINDS:
        cls = KINDS[node["kind"]]
        return [f for f in cls.model_fields if f != "unit"] + list(_NEUTRAL.get(node["kind"], {}))
    if "name" in node and "segment" in node:
        return list(Schedule.model_fields) + list(_TOP_NEUTRAL)
    return list(ScheduleAbort.model_fields) + list(_ABORT_NEUTRAL)


def validate(data: dict, source: str) -> Schedule:
    """A decoded schedule (a dict) -> the Schedule; ScheduleError with one line per error,
    each naming `source`, the segment and the field."""
    if not isinstance(data, dict):
        raise ScheduleError(f"{source}: a schedule is a table with name and [[segment]]")
    origin: dict = {}
    conv = _convert(data, source, origin)
    try:
        return Schedule.model_validate(conv)
    except ValidationError as exc:
        errors = exc.errors()
        described = [(e, *_describe(tuple(e["loc"]), conv, origin)) for e in errors]
        # a misspelled field gives "unknown field" and "Field required": one line, "did you mean"
        missing = {}
        for e, where, node, field in described:
            if e["type"] == "missing":
                missing.setdefault(id(node), []).append(field)
        lines, merged = [], set()
        for e, where, node, field in described:
            if e["type"] == "missing" and (id(node), field) in merged:
                continue
            if e["type"] == "extra_forbidden":
                msg = "unknown field"
                want = missing.get(id(node), [])
                close = difflib.get_close_matches(field or "", want, 1, 0.6) or \
                    difflib.get_close_matches(field or "", _fields_of(node), 1, 0.75)
                if close:
                    msg += f" (did you mean {close[0]}?)"
                    if close[0] in want:
                        merged.add((id(node), close[0]))
            elif e["type"] == "union_tag_invalid":
                msg = "unknown kind (" + ", ".join(KINDS) + ")"
                close = difflib.get_close_matches(str(node.get("kind")) if isinstance(node, dict) else "",
                                                  list(KINDS), 1, 0.6)
                if close:
                    msg += f" (did you mean {close[0]}?)"
            elif e["type"] == "union_tag_not_found":
                msg = "missing kind"
            else:
                msg = e["msg"].removeprefix("Value error, ")
            lines.append((where, msg))
        # pre-checked messages carry their own place ("segment 2 (hold): ..."): keep it once
        out = []
        for where, msg in lines:
            text = f"{source}: {msg}" if where == "(top level)" and msg.startswith("segment ") else \
                f"{source}: {where}: {msg}"
            out.append(text)
        raise ScheduleError("\n".join(dict.fromkeys(out))) from None


def _check_speeds_given(schedule: Schedule, source: str) -> None:
    for i, seg in enumerate(schedule.segment, 1):
        _speeds_given(seg, f"segment {i}", source)


def _speeds_given(seg, path: str, source: str) -> None:
    if isinstance(seg, (Staircase, Shape)):
        return                                       # its body takes the stair's speed; a shape may give none
    if isinstance(seg, Repeat):
        for j, s in enumerate(seg.segment, 1):
            _speeds_given(s, f"{path}.{j}", source)
        return
    for f, neutral in (("speed_rad_s", "speed"), ("to_rad_s", "to")):
        if f in type(seg).model_fields and getattr(seg, f) is None:
            raise ScheduleError(f"{source}: {path} ({seg.kind}): {neutral}: missing (e.g. {neutral} = 12, "
                                f"{neutral} = \"120 rpm\" or {f}; only a staircase's body may leave it out)")


def parse(data: dict, source: str) -> Schedule:
    schedule = validate(data, source)
    _check_speeds_given(schedule, source)
    return schedule


def check_text_size(size: int, source) -> None:
    """ScheduleError when `size` bytes of TOML are more than a schedule may be."""
    if size > MAX_TEXT_BYTES:
        raise ScheduleError(f"{source}: more than {MAX_TEXT_BYTES // 2**20} MB of TOML; a schedule is at most "
                            f"{MAX_TEXT_BYTES // 2**20} MB (use repeat for long patterns)")


def load_text(text: str, source: str = "schedule") -> Schedule:
    check_text_size(len(text.encode("utf-8", "surrogatepass")), source)
    try:
        data = tomllib.loads(text)
        return parse(data, source)
    except tomllib.TOMLDecodeError as exc:
        raise ScheduleError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:             # arrays or tables nested thousands deep: tomllib recurses
        raise ScheduleError(f"{source}: not valid TOML: nested too deeply") from None


def read_schedule_text(path: str | Path) -> str:
    """A schedule file's text, read to at most MAX_TEXT_BYTES (ScheduleError in one line)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_TEXT_BYTES + 1)
        check_text_size(len(raw), path)
        return raw.decode("utf-8")
    except FileNotFoundError:
        raise ScheduleError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ScheduleError(f"{path}: a directory, not a schedule file") from None
    except UnicodeDecodeError as exc:
        raise ScheduleError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise ScheduleError(f"{path}: cannot read it ({exc.strerror or exc})") from None


def load_schedule(path: str | Path) -> Schedule:
    return load_text(read_schedule_text(path), str(path))
