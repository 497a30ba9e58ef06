"""Setpoints of schedule segments over time (pure: no rig involved)."""
from __future__ import annotations

from rigd.schedule.model import AdamsStep, Hold, Mark, Ramp, Schedule, Settle, Step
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
    return start                                  # mark


def nominal_duration(seg) -> tuple[float, float]:
    """(shortest, longest) time the segment can take."""
    if isinstance(seg, (Hold, Ramp, Step)):
        return seg.duration_s, seg.duration_s
    if isinstance(seg, Settle):
        return seg.min_s, seg.timeout_s
    if isinstance(seg, AdamsStep):
        return seg.x1, seg.x1
    return 0.0, 0.0


def end_setpoint(seg, start: float) -> float:
    lo, hi = nominal_duration(seg)
    return setpoint(seg, hi, start) if not isinstance(seg, Mark) else start


def dry_run(schedule: Schedule) -> dict:
    """The setpoint profile and total time, computed without touching anything."""
    rows, t_lo, t_hi, sp = [], 0.0, 0.0, 0.0
    for index, (path, seg) in enumerate(schedule.primitives()):
        lo, hi = nominal_duration(seg)
        end = end_setpoint(seg, sp)
        rows.append({"index": index, "segment": path, "kind": seg.kind, "start_s": round(t_lo, 6),
                     "start_s_latest": round(t_hi, 6), "from_rad_s": sp, "to_rad_s": end,
                     "duration_s": lo if lo == hi else [lo, hi],
                     **({"text": seg.text} if isinstance(seg, Mark) else {})})
        t_lo, t_hi, sp = t_lo + lo, t_hi + hi, end
    return {"name": schedule.name, "segments": rows, "total_s": t_lo if t_lo == t_hi else [t_lo, t_hi]}
