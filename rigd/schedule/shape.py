"""Shape segments: resolved at load against the twin into the ramps and holds the engine
runs, and their results as the run ends.

At load (`resolve`) each `kind = "shape"` segment is inverted on the twin's steady branch
(rigd.twin.invert): the speed that gives the asked verticality or tip radius on the asked
branch, its stability, and the path that lands the line on that branch from the speed the
segment starts at. It becomes primitives (a ramp to each waypoint, a dwell where the line
must jump, a ramp to the target, the hold of `duration_s`), each tagged with its shape
segment (`shape_tag`), the final hold with what was asked and planned. What cannot be held
(unreachable, unstable, a path past the speed limit) is a ScheduleError in one line.

What it did as it ran: rigd.record.shape_results.

Without cameras the speed is the twin's inversion alone (feedforward only); with cameras
that measure the line, the hold's setpoint is corrected from their measured shape by a slow
outer loop (rigd.schedule.shape_trim) within the planned branch's stable stretch; every
result says which.
"""
from __future__ import annotations

from rigd.schedule.model import Hold, Ramp, Schedule, ScheduleError, Shape, flatten, next_setpoint
from rigd.twin.quantities import QUANTITIES, asked_text

CONTROL = "feedforward only"
CLOSED = "closed on the cameras' shape"
ASKED_SPEED = "the asked speed (a speed on a branch: no shape to correct)"
CONTROL_WORDS = {CONTROL: "feedforward only: the speed is the twin's inversion; no measurement corrects it "
                          "(no camera)",
                 CLOSED: "closed on the cameras' shape: the speed starts at the twin's inversion and a slow "
                         "outer loop corrects it from the measured shape (bounded rate, within the branch and "
                         "the speed limit)",
                 ASKED_SPEED: ASKED_SPEED}
FOLD_GUARD = 0.005            # the outer loop keeps this fraction of the speed inside a fold
MIN_SENSITIVITY = 0.05        # d(ln shape)/d(ln speed) below this: closed loop refused (feedforward)


def control_of(tag: dict, cameras: bool) -> str:
    """How a shape hold is controlled (its tag: the plan's shape_tag): the asked speed, closed
    on the cameras, or feedforward (no camera, or the outer loop refused there: why)."""
    if tag["quantity"] == "speed":
        return ASKED_SPEED
    if cameras and tag.get("open_reason"):
        return f"{CONTROL} (closed loop refused: {tag['open_reason']})"
    return CLOSED if cameras else CONTROL


def control_words(tag: dict, cameras: bool) -> str:
    """The control in a sentence, for the event as a shape segment begins."""
    how = control_of(tag, cameras)
    return CONTROL_WORDS.get(how, how)


def trim_bounds(bmap, sol, limit: float, quantity: str) -> dict:
    """What the outer loop may do at this solution: the speeds around it over which the asked
    shape moves one way with speed on the planned branch, stable, within `limit`
    (BranchMap.stretch), what ends it each side, and the twin's slope of the asked shape
    against speed there. Where the slope is ~0 (at a turning point a correction's sign is not
    known; elsewhere the shape is merely flat) or the range has no width, `open_reason` says
    why the hold stays feedforward."""
    key = QUANTITIES[quantity]
    w = sol.omega_rad_s
    lo, lo_is, hi, hi_is = bmap.stretch(sol, quantity, limit)
    if lo_is == "fold":
        lo = min(lo * (1 + FOLD_GUARD), w)
    if hi_is == "fold":
        hi = max(hi * (1 - FOLD_GUARD), w)
    h = 0.005 * w
    vals = []
    for x in (max(w - h, lo), min(w + h, hi)):
        same = [s for s in bmap.invert("speed", x) if s.branch == sol.branch]
        vals.append(min(same, key=lambda s: abs(s.tip_radius_m - sol.tip_radius_m)).value(quantity) if same else None)
    dx = min(w + h, hi) - max(w - h, lo)
    slope = (vals[1] - vals[0]) / dx if None not in vals and dx > 0 else 0.0
    out = {"slope_m_per_rad_s": slope, "trim_low_rad_s": lo, "trim_high_rad_s": hi,
           "trim_low_is": lo_is, "trim_high_is": hi_is, "key": key}
    # a 1 % speed change moving the shape by under 0.05 %: at a turning point the sign of a
    # correction is not known; on a merely flat stretch it is, but a small shape error would
    # need a large speed move
    sensitivity = abs(slope) * w / sol.value(quantity)
    if sensitivity < MIN_SENSITIVITY:
        what = f"the twin's {quantity.replace('_', ' ')} hardly changes with speed there ({slope * 100:+.3f} cm per rad/s"
        if _at_turning_point(w, lo, lo_is, hi, hi_is):
            out["open_reason"] = f"{what}, a turning point): no correction's sign is known"
        else:
            out["open_reason"] = (f"{what}: a 1 % speed change moves it {sensitivity:.3f} %): a small shape "
                                  "error would need a large speed move")
    elif hi - lo < 1e-3 * w:
        out["open_reason"] = (f"no room to correct: the stretch is {lo:.5f}-{hi:.5f} rad/s "
                              f"({lo_is} to {hi_is})")
    return out


def _at_turning_point(w: float, lo: float, lo_is: str, hi: float, hi_is: str, near: float = 0.02) -> bool:
    """Whether the stretch around `w` ends at a turning point within `near` of its speed."""
    return (lo_is == "turning point" and w - lo < near * w) or (hi_is == "turning point" and hi - w < near * w)


def _tagged(seg, tag: dict):
    seg._shape = tag
    return seg


def expand(path: str, seg: Shape, sol, preset: str | None, start_rad_s: float, trim: dict | None = None,
           cameras: bool = False) -> list:
    """The primitives of a resolved shape segment (sol: its rigd.twin.invert.Solution with its path)."""
    # what "reached" is judged on: the asked shape, or for a speed on a branch that branch's tip radius there
    track = ("tip_radius", sol.tip_radius_m) if seg.quantity == "speed" else (seg.quantity, seg.target)
    base = {"segment": path, "quantity": seg.quantity, "asked": seg.target,
            "asked_unit": "rad/s" if seg.quantity == "speed" else "m", "track_quantity": track[0],
            "track_m": track[1], "tolerance_frac": seg.tolerance_frac}
    out = []
    for w in sol.path[:-1]:
        out.append(_tagged(Ramp(kind="ramp", to_rad_s=w.speed_rad_s, rate_rad_s2=seg.rate_rad_s2), base | {"role": w.why}))
        if w.dwell_s > 0:
            out.append(_tagged(Hold(kind="hold", speed_rad_s=w.speed_rad_s, duration_s=w.dwell_s),
                               base | {"role": f"dwell: {w.why}"}))
    last = sol.path[-1]
    out.append(_tagged(Ramp(kind="ramp", to_rad_s=last.speed_rad_s, rate_rad_s2=seg.rate_rad_s2), base | {"role": last.why}))
    info = base | {
        "role": "hold", "branch_asked": seg.branch,
        "branch": sol.branch, "speed_rad_s": sol.omega_rad_s, "stable": sol.stable,
        "growth_rate_1_s": sol.growth_rate_1_s, "in_band": sol.in_band,
        "expected_tip_radius_m": sol.tip_radius_m, "expected_verticality_m": sol.verticality_m,
        "tip_radius_by_branch_m": dict(sol.tip_radius_by_branch_m), "tolerance_frac": seg.tolerance_frac,
        "start_rad_s": start_rad_s,
        "path_rad_s": [round(w.speed_rad_s, 6) for w in sol.path], "twin_preset": preset,
        "control": None}
    if trim is not None:
        from rigd.schedule.shape_trim import settle_time
        info |= {k: v for k, v in trim.items() if k != "key"} | {"settle_s": settle_time(sol.growth_rate_1_s)}
    info["control"] = control_of(info, cameras)
    out.append(_tagged(Hold(kind="hold", speed_rad_s=sol.omega_rad_s, duration_s=seg.duration_s), info))
    return out


def resolve(schedule: Schedule, twin_cfg, limit: float, preset: str | None = None, source: str = "schedule",
            branch_map=None, cameras: bool = False) -> Schedule:
    """Each shape segment of `schedule` given its plan (in place; returned for chaining),
    within `limit` rad/s. ScheduleError in one line naming the segment and the reachable range.
    `cameras`: the run has cameras (its plan then says the outer loop closes on them)."""
    shapes = schedule.shapes()
    if not shapes:
        return schedule
    if twin_cfg is None:
        path, _ = shapes[0]
        raise ScheduleError(f"{source}: segment {path} (shape): the speed comes from the twin's steady branch, and "
                            "this run has none (--twin-preset none): give --twin-preset PRESET")
    from rigd.twin.errors import SolverFailed
    from rigd.twin.invert import BranchMap, ShapeError, ceiling_for, check_path, choose, plan_path
    try:
        bmap = branch_map or BranchMap(twin_cfg, ceiling_for(limit))
    except SolverFailed as exc:
        raise ScheduleError(f"{source}: segment {shapes[0][0]} (shape): the twin's steady branch: {exc}") from None
    sp = 0.0
    for i, seg in enumerate(schedule.segment, 1):
        if not isinstance(seg, Shape):
            for _, prim in flatten([seg]):
                sp = next_setpoint(prim.resolved(sp) if isinstance(prim, Ramp) else prim, sp)
            continue
        try:
            sol = choose(bmap.invert(seg.quantity, seg.target), seg.branch, bmap, seg.quantity, seg.target,
                         limit, preset)
            sol.path = plan_path(sol, bmap, sp, limit=limit)
            check_path(sol, limit, seg.quantity, seg.target, bmap, preset)
        except ShapeError as exc:
            raise ScheduleError(f"{source}: segment {i} (shape): {exc}") from None
        # the outer loop's bounds: the costly part (stability along the branch), only where it will run
        trim = trim_bounds(bmap, sol, limit, seg.quantity) if cameras and seg.quantity != "speed" else None
        seg._plan = expand(str(i), seg, sol, preset, sp, trim, cameras)
        sp = sol.omega_rad_s
    return schedule


def shape_start(primitives, index: int) -> int:
    """`index`, or where it is a part of a shape segment that segment's first part (a resume
    starts there: its path lands the line on its branch)."""
    tag = primitives[index][1].shape_tag
    if tag is None:
        return index
    return next(i for i, (_, seg) in enumerate(primitives) if (seg.shape_tag or {}).get("segment") == tag["segment"])


def speed_limit(schedule: Schedule, control_max_rad_s: float) -> float:
    """The limit a shape's path must keep: the schedule's own and the rig's, the lower."""
    return min(schedule.max_speed_rad_s, control_max_rad_s)


def plan_rows(schedule: Schedule) -> list[dict]:
    """For the dry run: each shape segment's plan (what it asks, the speed, the expected
    shape and the speeds it goes through)."""
    rows = []
    for path, seg in schedule.shapes():
        info = seg.plan[-1].shape_tag
        rows.append({k: info[k] for k in ("segment", "quantity", "asked", "asked_unit", "branch_asked", "branch",
                                          "speed_rad_s",
                                          "stable", "growth_rate_1_s", "in_band", "expected_tip_radius_m",
                                          "expected_verticality_m", "tip_radius_by_branch_m", "start_rad_s", "path_rad_s",
                                          "control", "twin_preset")}
                    | {k: info[k] for k in ("trim_low_rad_s", "trim_high_rad_s", "trim_low_is", "trim_high_is",
                                            "slope_m_per_rad_s", "open_reason") if k in info}
                    | {"primitives": [f"{path}.{k}" for k in range(1, len(seg.plan) + 1)],
                       "roles": [p.shape_tag["role"] for p in seg.plan], "duration_s": seg.duration_s})
    return rows


def asked_words(info: dict) -> str:
    """What a shape segment asks, in words: "verticality 0.6 m", "speed 7 rad/s"."""
    return asked_text(info["quantity"], info["asked"])


def plan_lines(rows: list[dict]) -> list[str]:
    out = []
    for r in rows:
        asked = asked_words(r)
        branch = r["branch"] if r["branch_asked"] == "auto" else f"{r['branch']} (asked)"
        band = ", inside the hysteresis band" if r["in_band"] else ""
        out.append(f"shape segment {r['segment']}: {asked} -> {r['speed_rad_s']:.4f} rad/s on the {branch} branch"
                   f"{band}, stable (growth rate {r['growth_rate_1_s']:+.3g} 1/s); expected tip radius "
                   f"{r['expected_tip_radius_m']:.4f} m, verticality {r['expected_verticality_m']:.4f} m; "
                   f"{r['control']}")
        steps = " -> ".join(f"{w:.3f}" for w in [r["start_rad_s"]] + r["path_rad_s"])
        roles = "; ".join(f"{p} {role}" for p, role in zip(r["primitives"], r["roles"]))
        out.append(f"  speed path (rad/s) {steps}, held {r['duration_s']:g} s: {roles}")
        out.append(f"  planned on the twin {r['twin_preset'] or 'custom'} (its steady branch)")
        if r["control"] == CLOSED:
            out.append(f"  outer loop: the speed corrected from the cameras' {r['quantity'].replace('_', ' ')} "
                       f"within {r['trim_low_rad_s']:.4f}-{r['trim_high_rad_s']:.4f} rad/s (where it moves one way "
                       f"with speed on the branch, stable: from {r['trim_low_is']} to {r['trim_high_is']}), "
                       f"twin's slope {r['slope_m_per_rad_s'] * 100:+.2f} cm per rad/s")
    return out
