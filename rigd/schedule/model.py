"""Speed schedules: a TOML file with a top-level `name` and an array `[[segment]]`, each
with a `kind` (contract). Validated before anything moves; errors name the file, the
segment and the field.

kinds: hold (speed_rad_s, duration_s)         ramp (to_rad_s, duration_s)
       step (to_rad_s, duration_s)            settle (speed_rad_s, tolerance_frac, min_s, timeout_s)
       adams-step (x0, h0, x1, h1: speed = STEP(t, x0, h0, x1, h1) over t in [0, x1])
       mark (text)                            repeat (count, [[segment.segment]] body)
"""
from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Iterator, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

MAX_SPEED = 60.0     # rad/s; a schedule may lower it, never raise it
MAX_SEGMENT_S = 7 * 86400.0     # one segment: a week at most
MAX_TOTAL_S = 7 * 86400.0       # a whole schedule, repeats expanded, at its longest
MAX_PRIMITIVES = 100_000        # segments once repeats are expanded (counted, not expanded)
MIN_SEGMENT_S = 0.01            # one control tick: every timed segment commands the motor


class _Seg(BaseModel):
    # strict: `true` is not 1 rad/s, nor "12" a number
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)
    note: str | None = None


class Hold(_Seg):
    kind: Literal["hold"]
    speed_rad_s: float = Field(ge=0)
    duration_s: float = Field(ge=MIN_SEGMENT_S, le=MAX_SEGMENT_S)


class Ramp(_Seg):
    kind: Literal["ramp"]
    to_rad_s: float = Field(ge=0)
    duration_s: float = Field(ge=MIN_SEGMENT_S, le=MAX_SEGMENT_S)


class Step(_Seg):
    kind: Literal["step"]
    to_rad_s: float = Field(ge=0)
    duration_s: float = Field(ge=MIN_SEGMENT_S, le=MAX_SEGMENT_S)


class Settle(_Seg):
    kind: Literal["settle"]
    speed_rad_s: float = Field(gt=0)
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


class Repeat(_Seg):
    kind: Literal["repeat"]
    count: int = Field(ge=1, le=10000)
    segment: list["Segment"] = Field(min_length=1)


Segment = Annotated[Union[Hold, Ramp, Step, Settle, AdamsStep, Mark, Repeat], Field(discriminator="kind")]
Repeat.model_rebuild()


class Schedule(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    name: str = Field(min_length=1)
    max_speed_rad_s: float = Field(MAX_SPEED, gt=0, le=MAX_SPEED)
    segment: list[Segment] = Field(min_length=1)

    @model_validator(mode="after")
    def _speeds_within_limit(self):
        count, longest = size(self.segment)
        if count > MAX_PRIMITIVES:
            raise ValueError(f"{count} segments once repeats are expanded; the limit is {MAX_PRIMITIVES}")
        if longest > MAX_TOTAL_S:
            raise ValueError(f"the schedule can take {longest / 86400:.1f} days; the limit is "
                             f"{MAX_TOTAL_S / 86400:g} days")
        for path, seg in _unique(self.segment):
            for field in ("speed_rad_s", "to_rad_s", "h0", "h1"):
                v = getattr(seg, field, None)
                if v is not None and v > self.max_speed_rad_s:
                    raise ValueError(f"segment {path} ({seg.kind}): {field}: {v} exceeds "
                                     f"max_speed_rad_s {self.max_speed_rad_s}")
        return self

    def first_speed_above(self, limit: float) -> str | None:
        """Where the schedule asks for more than `limit` rad/s, in words (None: nowhere)."""
        for path, seg in _unique(self.segment):
            for field in ("speed_rad_s", "to_rad_s", "h0", "h1"):
                v = getattr(seg, field, None)
                if v is not None and v > limit:
                    return f"segment {path} ({seg.kind}): {field}: {v}"
        return None

    def primitives(self) -> list[tuple[str, object]]:
        return list(flatten(self.segment))      # bounded by MAX_PRIMITIVES


def flatten(segments, prefix: str = "") -> Iterator[tuple[str, object]]:
    """Repeats unrolled, lazily; each primitive with its path ("3", "4.2#1" = repeat 4,
    body 2, pass 1)."""
    for i, seg in enumerate(segments, 1):
        path = f"{prefix}{i}"
        if isinstance(seg, Repeat):
            for k in range(1, seg.count + 1):
                for p, s in flatten(seg.segment, f"{path}."):
                    yield (f"{p}#{k}" if "#" not in p else p), s
        else:
            yield path, seg


def _unique(segments, prefix: str = "") -> Iterator[tuple[str, object]]:
    """Each primitive once (a repeat's body once), with its path."""
    for i, seg in enumerate(segments, 1):
        path = f"{prefix}{i}"
        if isinstance(seg, Repeat):
            yield from _unique(seg.segment, f"{path}.")
        else:
            yield path, seg


def size(segments) -> tuple[int, float]:
    """(primitives, longest total time) with repeats counted, not expanded."""
    from rigd.schedule.profile import nominal_duration
    count, longest = 0, 0.0
    for seg in segments:
        if isinstance(seg, Repeat):
            n, t = size(seg.segment)
            count, longest = count + seg.count * n, longest + seg.count * t
        else:
            count, longest = count + 1, longest + nominal_duration(seg)[1]
    return count, longest


class ScheduleError(ValueError):
    pass


def _describe(loc: tuple, data: dict) -> str:
    """('segment', 2, 'ramp', 'to_rad_s') -> 'segment 3 (ramp): to_rad_s'."""
    parts, node, i = [], data, 0
    loc = list(loc)
    while i < len(loc):
        key = loc[i]
        if key == "segment" and i + 1 < len(loc) and isinstance(loc[i + 1], int):
            idx = loc[i + 1]
            seg = node.get("segment", [])[idx] if isinstance(node, dict) else {}
            kind = seg.get("kind", "?") if isinstance(seg, dict) else "?"
            parts.append(f"segment {idx + 1} ({kind})")
            node = seg
            i += 2
            if i < len(loc) and loc[i] == kind:     # the discriminator's own level
                i += 1
            continue
        parts.append(str(key))
        i += 1
    return ": ".join(parts) if parts else "(top level)"


def load_schedule(path: str | Path) -> Schedule:
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ScheduleError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScheduleError(f"{path}: not valid TOML: {exc}") from None
    try:
        return Schedule.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            msg = "unknown field" if err["type"] == "extra_forbidden" else err["msg"].removeprefix("Value error, ")
            if err["type"] == "union_tag_invalid":
                msg = "unknown kind (hold, ramp, step, settle, adams-step, mark, repeat)"
            elif err["type"] == "union_tag_not_found":
                msg = "missing kind"
            lines.append(f"{path}: {_describe(tuple(err['loc']), data)}: {msg}")
        raise ScheduleError("\n".join(lines)) from None
