"""What a shape segment did as it ran (rigd.schedule.shape plans it): the results its hold's
statistics carry into run.json, the final table and the report.

Fed the lockstep twin's shape every control tick by the engine, from the shape segment's
first primitive to its hold's end: the time to reach the shape is when the twin's value last
came within `tolerance_frac` of the asked one and stayed there to the hold's end; the twin's
shape is the mean over the hold's settled part (rigd.record.hold_curves' definition); the
branch it ended on is the one whose steady tip radius at that speed is within
BRANCH_TOLERANCE_FRAC of the line's (the cameras' where they measured it, else the twin's);
a line near none of them is on no steady whirl (not settled), and says so.
The measured shape is the cameras' (`measured_*` of the same hold), where they measured it.
"""
from __future__ import annotations

from rigd.record.hold_curves import settled_start
from rigd.schedule.events import SETTLED_FRACTION
from rigd.schedule.shape import asked_words, shape_start
from rigd.twin.quantities import field_of

BRANCH_TOLERANCE_FRAC = 0.05      # a whirl's tip radius this near a branch's steady one is on that branch
NO_WHIRL = "no steady whirl"      # ended_on_branch where it is near none


def ended_branch(by_branch: dict, tip_radius_m: float | None) -> str | None:
    """The branch whose steady whirl (tip radius by branch, at the speed held) the line is
    within BRANCH_TOLERANCE_FRAC of; NO_WHIRL if none; None where nothing measured it."""
    if tip_radius_m is None or not by_branch:
        return None
    if list(by_branch) == ["single"]:      # no jump on this line: one whirl at each speed, whatever the twin's error
        return "single"
    name, whirl = min(by_branch.items(), key=lambda kv: abs(kv[1] - tip_radius_m))
    return name if abs(tip_radius_m - whirl) <= BRANCH_TOLERANCE_FRAC * whirl else NO_WHIRL


class ShapeProgress:
    """One shape segment while it runs: fed (t, tip radius, verticality) of the twin from
    its first primitive to its hold's end."""

    def __init__(self, info: dict):
        self.info = info
        self.t0: float | None = None          # the shape segment's start
        self.hold_window: tuple[float, float] | None = None    # the hold's settled part
        self.entered: float | None = None     # when the twin last came within tolerance
        self._sums = [0.0, 0.0, 0]

    def start(self, t: float) -> None:
        if self.t0 is None:
            self.t0 = t

    def hold(self, t: float, duration_s: float) -> None:
        self.hold_window = (settled_start(t, t + duration_s, SETTLED_FRACTION), t + duration_s)

    def add(self, t: float, tip_radius_m: float, verticality_m: float) -> None:
        if self.t0 is None:
            self.t0 = t
        value = verticality_m if self.info["track_quantity"] == "verticality" else tip_radius_m
        goal = self.info["track_m"]
        inside = abs(value - goal) <= self.info["tolerance_frac"] * goal
        self.entered = (self.entered if self.entered is not None else t) if inside else None
        if self.hold_window is not None and t >= self.hold_window[0]:
            self._sums[0] += tip_radius_m
            self._sums[1] += verticality_m
            self._sums[2] += 1

    def result(self, measured_tip_radius_m: float | None = None) -> dict:
        """What the shape segment did, for its hold's statistics (run.json, table, report);
        the branch ended on judged on the cameras' tip radius where given, else the twin's."""
        info = {k: v for k, v in self.info.items() if k != "role"}
        n = self._sums[2]
        tip = self._sums[0] / n if n else None
        vert = self._sums[1] / n if n else None
        judged = measured_tip_radius_m if measured_tip_radius_m is not None else tip
        ended = ended_branch(info["tip_radius_by_branch_m"], judged)
        got = vert if info["track_quantity"] == "verticality" else tip
        info.update(twin_tip_radius_m=tip, twin_verticality_m=vert, ended_on_branch=ended,
                    ended_judged_on="cameras" if measured_tip_radius_m is not None else "twin", reached_by="twin",
                    twin_error_m=(got - info["track_m"]) if got is not None else None,
                    reached_s=round(self.entered - self.t0, 3) if self.entered is not None and self.t0 is not None
                    else None)
        return info


def closed_result(out: dict, trim, t0: float | None) -> dict:
    """A shape hold's result where its outer loop ran (rigd.schedule.shape_trim): what it did,
    and the time to reach judged on the cameras' measurements (the twin's shape is not the
    line's there: the loop moved the speed off the twin's inversion)."""
    from rigd.schedule.shape import CLOSED, CONTROL
    s = trim.summary()
    out["outer_loop"] = s
    n, k = s["measurements"], len(s["corrections"])
    out["control"] = (f"{CLOSED} ({n} measurements, {k} corrections)" if n else
                      f"{CONTROL}: the cameras measured no shape in this hold")
    out["speed_rad_s_twin"] = out["speed_rad_s"]
    out["speed_rad_s"] = s["final_rad_s"]
    from rigd.schedule.shape_trim import HELD
    if any(c["limited_by"] in HELD for c in s["corrections"]):
        out["limited_by"] = next(c["limited_by"] for c in reversed(s["corrections"]) if c["limited_by"] in HELD)
    if s["stopped"]:
        out["outer_loop_stopped"] = s["stopped"]
    tol, goal = out["tolerance_frac"], out["track_m"]
    inside = [abs(m - goal) <= tol * goal for _, m in trim.history]
    first = next((i for i in range(len(inside)) if all(inside[i:])), None)
    if n:
        out["reached_s"] = round(trim.history[first][0] - t0, 3) if first is not None and t0 is not None else None
        out["reached_by"] = "cameras"
    return out


def result_rows(segments: list[dict]) -> list[dict]:
    """Each shape segment's result from a run's segment statistics (run.json's `segments`):
    asked, the twin's and the measured shape (the cameras' fit of its hold, where they
    measured it), the branch it ended on, the speed it needed and the time to reach it."""
    out = []
    for s in segments:
        r = s.get("shape") if isinstance(s, dict) else None
        if not isinstance(r, dict) or r.get("role") is not None or "track_quantity" not in r:
            continue
        key = field_of(r["track_quantity"])
        twin, measured = r.get(f"twin_{key}"), s.get(f"measured_{key}")
        goal = r["track_m"]
        ended = r.get("ended_on_branch")
        if s.get("measured_tip_radius_m") is not None:      # the cameras judge the branch where they measured
            ended = ended_branch(r.get("tip_radius_by_branch_m") or {}, s["measured_tip_radius_m"])
        out.append({"segment": r["segment"], "asked": asked_words(r), "branch_asked": r.get("branch_asked"),
                    "planned_branch": r.get("branch"), "speed_rad_s": r.get("speed_rad_s"),
                    "track_quantity": r["track_quantity"], "track_m": goal, f"twin_{key}": twin,
                    f"measured_{key}": measured, "twin_error_frac": (twin - goal) / goal if twin is not None else None,
                    "measured_error_frac": (measured - goal) / goal if measured is not None else None,
                    "ended_on_branch": ended, "ended_judged_on": "cameras" if s.get("measured_tip_radius_m")
                    is not None else "twin", "reached_s": r.get("reached_s"),
                    "tolerance_frac": r.get("tolerance_frac"), "control": r.get("control"),
                    "limited_by": r.get("limited_by"), "reached_by": r.get("reached_by", "twin"),
                    "outer_loop_stopped": r.get("outer_loop_stopped"), "cut": bool(s.get("cut"))})
    return out


def result_lines(segments: list[dict]) -> list[str]:
    """After a run: a line per shape segment (asked, the twin's and the measured shape, the
    branch it ended on, the speed it needed, the time to reach it, and how it was controlled)."""
    out = []
    for r in result_rows(segments):
        key = field_of(r["track_quantity"])
        goal, words = r["track_m"], r["track_quantity"].replace("_", " ")
        twin, measured = r[f"twin_{key}"], r[f"measured_{key}"]
        parts = [f"shape segment {r['segment']}: asked {r['asked']} on branch {r['branch_asked']}",
                 f"speed {r['speed_rad_s']:.4f} rad/s (planned: {r['planned_branch']} branch, {words} {goal:.4f} m)"]
        parts.append(f"twin {twin:.4f} m ({r['twin_error_frac']:+.2%})" if twin is not None else "twin: none ran")
        parts.append(f"measured {measured:.4f} m ({r['measured_error_frac']:+.2%})" if measured is not None
                     else "measured: no camera measured it")
        ended = r["ended_on_branch"]
        parts.append("ended on no steady whirl (not settled: near no branch's)" if ended == NO_WHIRL else
                     (f"ended on the {ended} branch" + ("" if ended == r["planned_branch"] else " (NOT the planned one)"))
                     if ended else "branch at the end: unknown (no twin)")
        reached, by = r["reached_s"], "camera" if r["reached_by"] == "cameras" else "twin"
        parts.append(f"{by} reached within {r['tolerance_frac']:.0%} after {reached:.1f} s" if reached is not None
                     else f"{by} NOT within {r['tolerance_frac']:.0%} at the end" if twin is not None else "reach: unknown")
        parts.append(r["control"])
        if r["limited_by"]:
            parts.append(f"the outer loop stopped short at the {r['limited_by']} (the asked shape is beyond it)")
        if r["outer_loop_stopped"]:
            parts.append(f"the outer loop stopped: {r['outer_loop_stopped']}")
        out.append("; ".join(parts))
    return out


def shape_cut(primitives: list, index: int) -> dict | None:
    """For a cut (rigd.service.engine's `cut`, the reply's and run.json's `cut_segment`) of
    the primitive at `index`: its shape segment, what it asked, the part cut and where a resume
    starts it again (its first part); None where it is not part of a shape segment."""
    tag = primitives[index][1].shape_tag
    if tag is None:
        return None
    first = primitives[shape_start(primitives, index)][0]
    return {"segment": tag["segment"], "asked": asked_words(tag), "role": tag["role"], "restart_at": first}


def cut_line(cut: dict | None) -> str | None:
    """Where a run was cut (a trip, Ctrl-C) inside a shape segment: a line saying so, since
    the segment has no result (its hold did not end) and a resume starts it again."""
    shape = cut.get("shape") if isinstance(cut, dict) else None
    if not isinstance(shape, dict):
        return None
    where = "in its hold" if shape["role"] == "hold" else f"on its way ({shape['role']})"
    return (f"shape segment {shape['segment']}: asked {shape['asked']}: CUT {where}, at {cut.get('segment')}: no "
            f"result; a resume starts it again from {shape['restart_at']}")
