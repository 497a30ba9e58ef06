"""Setpoints of schedule segments over time (pure: no rig involved)."""
from __future__ import annotations

from rigd.schedule.model import RPM, AdamsStep, Hold, Mark, Pause, Ramp, Schedule, Settle, Step, next_setpoint
from rigd.twin.motion import adams_step


def setpoint(seg, t: float, start: float) -> float:
    """Setpoint `t` s into `seg`, which began at setpoint `start`."""
    if isinstance(seg, (Hold, Settle)):
        return seg.speed_rad_s
    if isinstance(seg, Ramp):
        f = min(max(t / seg.duration_s, 0.0), 1.0)
        return start + (seg.to_rad_s - start) * f
    if isinstance(seg, Step):
        return seg.to_rad_s
    if isinstance(seg, AdamsStep):
        return float(adams_step(t, seg.x0, seg.h0, seg.x1, seg.h1)[0])
    return start                                  # mark, pause


def nominal_duration(seg) -> tuple[float, float]:
    """(shortest, longest) time the segment can take (a pause: 0, it waits for the operator)."""
    if isinstance(seg, (Hold, Ramp, Step)):
        return seg.duration_s, seg.duration_s
    if isinstance(seg, Settle):
        return seg.min_s, seg.timeout_s
    if isinstance(seg, AdamsStep):
        return seg.x1, seg.x1
    return 0.0, 0.0


def end_setpoint(seg, start: float) -> float:
    lo, hi = nominal_duration(seg)
    return setpoint(seg, hi, start) if not isinstance(seg, (Mark, Pause)) else start


def remaining(primitives) -> list[tuple[float, float]]:
    """For each primitive index i, the (shortest, longest) time of the segments after it."""
    out, lo, hi = [], 0.0, 0.0
    for _, seg in reversed(primitives):
        out.append((lo, hi))
        a, b = nominal_duration(seg)
        lo, hi = lo + a, hi + b
    return out[::-1]


def span(lo: float, hi: float) -> float | list[float]:
    return round(lo, 6) if abs(lo - hi) < 1e-9 else [round(lo, 6), round(hi, 6)]


def dry_run(schedule: Schedule) -> dict:
    """The setpoint profile and total time, computed without touching anything."""
    rows, t_lo, t_hi, sp = [], 0.0, 0.0, 0.0
    pauses = 0
    for index, (path, seg) in enumerate(schedule.primitives()):
        lo, hi = nominal_duration(seg)
        end = next_setpoint(seg, sp)
        row = {"index": index, "segment": path, "kind": seg.kind, "start_s": round(t_lo, 6),
               "start_s_latest": round(t_hi, 6), "from_rad_s": sp, "to_rad_s": end,
               "from_rpm": round(sp / RPM, 6), "to_rpm": round(end / RPM, 6),
               "duration_s": lo if lo == hi else [lo, hi]}
        if isinstance(seg, Mark):
            row["text"] = seg.text
        if isinstance(seg, Pause):
            pauses += 1
            row["duration_s"] = "until resumed"
            row["text"] = seg.text
            row["stop"] = seg.stop
        if isinstance(seg, Ramp) and seg.rate_rad_s2 is not None:
            row["rate_rad_s2"] = seg.rate_rad_s2
        if seg.abort is not None:
            row["abort"] = seg.abort.model_dump(exclude_none=True)
        rows.append(row)
        t_lo, t_hi, sp = t_lo + lo, t_hi + hi, end
    return {"name": schedule.name, "end": schedule.end,
            "abort": schedule.abort.model_dump(exclude_none=True) if schedule.abort else None,
            "segments": rows, "total_s": t_lo if t_lo == t_hi else [t_lo, t_hi], "pauses": pauses}
