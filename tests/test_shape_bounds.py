"""Issue 25 review: the shape hold's outer loop where the shape is not monotonic in speed (the
rig's line's tip radius rises to 0.80 m at ~3.3 rad/s and falls), at the speed limit, and
where the twin's slope is ~0: its range, its stop when a move does the wrong thing, and the
refusal to close the loop where no correction's sign is known. No motor moves here."""
from __future__ import annotations

import pytest

from rigd.schedule.shape_trim import ShapeTrim

RIG = "spiderwire-58in"


@pytest.fixture(scope="module")
def rig_map():
    from rigd.twin.invert import BranchMap, ceiling_for
    from rigd.twin.presets import load_twin_config
    return BranchMap(load_twin_config(RIG), ceiling_for(25.0))


def test_the_outer_loops_range_ends_at_the_shapes_turning_point(rig_map):
    """78 cm of tip radius at 2.95 rad/s on the rising side: the range stops at the peak
    (3.26 rad/s, 0.804 m), not the speed limit (it went to 4.15 rad/s, 68 cm, before); at
    3.63 on the falling side it starts there, with the slope's sign the other way."""
    from rigd.schedule.shape import trim_bounds
    rising, falling = rig_map.invert("tip_radius", 0.78)
    up = trim_bounds(rig_map, rising, 25.0, "tip_radius")
    assert rising.omega_rad_s == pytest.approx(2.950, abs=2e-3)
    assert up["trim_high_is"] == "turning point" and 3.15 <= up["trim_high_rad_s"] <= 3.37
    assert up["slope_m_per_rad_s"] > 0.1 and "open_reason" not in up
    down = trim_bounds(rig_map, falling, 25.0, "tip_radius")
    assert down["trim_low_is"] == "turning point" and 3.15 <= down["trim_low_rad_s"] <= 3.37
    assert down["slope_m_per_rad_s"] < -0.1 and down["trim_high_rad_s"] < 7.0


def test_at_the_speed_limit_the_range_ends_at_the_limit_not_at_the_solution(rig_map):
    """55 cm of verticality needs 14.1242 rad/s: with a limit of 14.12425 the range was
    14.124-14.124 (the last traced point lay below the solution); now it is the stretch up to
    the limit itself."""
    from rigd.schedule.shape import trim_bounds
    from rigd.twin.invert import BranchMap, ceiling_for
    limit = 14.12425
    bmap = BranchMap(rig_map.cfg, ceiling_for(limit))
    sol, = [s for s in bmap.invert("verticality", 0.55) if s.omega_rad_s <= limit]
    got = trim_bounds(bmap, sol, limit, "verticality")
    assert got["trim_high_rad_s"] == limit and got["trim_high_is"] == "speed limit"
    assert got["trim_low_rad_s"] < sol.omega_rad_s - 5.0 and "open_reason" not in got


def test_where_the_twins_slope_is_about_zero_the_loop_is_not_closed(rig_map, tmp_path):
    """At the tip radius's peak a correction's sign is unknown: the plan stays feedforward and
    says why (the dry run's control)."""
    from rigd.schedule.model import load_text
    from rigd.schedule.shape import CONTROL, plan_rows, resolve
    peak = max(p.tip_radius_m for p in rig_map.points[:40])
    sched = load_text(f'name = "peak"\nmax_speed_rad_s = 25\n[[segment]]\nkind = "shape"\n'
                               f'tip_radius = "{(peak - 2e-5) * 100:.4f} cm"\nduration_s = 10\n', "peak.toml")
    resolve(sched, rig_map.cfg, 25.0, RIG, "peak.toml", branch_map=rig_map, cameras=True)
    row, = plan_rows(sched)
    assert row["control"].startswith(f"{CONTROL} (closed loop refused: the twin's tip radius hardly changes"), row
    assert "open_reason" in row


def test_where_the_shape_is_merely_flat_the_refusal_names_no_turning_point(rig_map):
    """Review 25b: verticality 147 cm (1.456 rad/s, 1.148 cm per rad/s, the stretch's turning
    point 2.4 rad/s away) read "a turning point: no correction's sign is known", which is
    false there; at the tip radius's peak it still says so."""
    from rigd.schedule.shape import trim_bounds
    sol, = [s for s in rig_map.invert("verticality", 1.47) if s.stable]
    got = trim_bounds(rig_map, sol, 25.0, "verticality")
    why = got["open_reason"]
    assert "hardly changes with speed there (-1.148 cm per rad/s: a 1 % speed change moves it 0.011 %)" in why, why
    assert "turning point" not in why and "sign" not in why
    peak = max(rig_map.points[:40], key=lambda p: p.tip_radius_m)
    top, = [s for s in rig_map.invert("tip_radius", peak.tip_radius_m - 2e-5) if s.omega_rad_s < peak.omega_rad_s]
    assert "a turning point): no correction's sign is known" in trim_bounds(rig_map, top, 25.0, "tip_radius")[
        "open_reason"]


def _peaked(events, high=25.0, high_is="speed limit"):
    """A line whose tip radius peaks at 0.76 m at 3.3 rad/s (below the asked 0.78: more drag
    than the twin's), the twin's slope +0.15 m per rad/s at 2.95: every step up at first
    helps, then past the peak hurts."""
    state = {"sp": 2.95}

    def measure(t0, t1):
        return {"measured": True, "tip_radius_m": 0.76 - 0.8 * (state["sp"] - 3.3) ** 2, "tip_radius_unc_m": 1e-4}
    trim = ShapeTrim("tip_radius", 0.78, 2.95, 0.15, 0.0, high, high_is, "rest", 3.0, measure, events.append,
                     "shape segment 1")
    return trim, state


def _run(trim, state, seconds, dt=0.01):
    t, sps = 0.0, []
    while t < seconds:
        state["sp"] = trim.tick(t)
        sps.append(state["sp"])
        t += dt
    return sps


def test_a_move_that_makes_the_error_grow_stops_the_loop_and_says_so():
    """Before, every correction went +5 % on the twin's slope (2.95 -> 4.15 rad/s, the line
    ever further off). Now, once a move leaves the measured shape further from the asked
    one, the loop stops, back at the speed it measured closest, with an event."""
    events = []
    trim, state = _peaked(events)
    sps = _run(trim, state, 200.0)
    assert max(sps) < 3.7                           # it went past the peak once, then no further
    assert sps[-1] == pytest.approx(3.3, abs=0.16)  # back near the line's peak (its closest)
    said = [e for e in events if "the outer loop stops, back at" in e]
    assert len(said) == 1 and "back at 3.2524 rad/s (measured closest, 0.7582 m)" in said[0], events
    assert trim.summary()["stopped"].startswith("the measured tip radius moved the other way")


def test_a_range_ending_at_the_turning_point_says_it_stopped_short_there():
    events = []
    trim, state = _peaked(events, high=3.26, high_is="turning point")
    sps = _run(trim, state, 200.0)
    assert max(sps) == pytest.approx(3.26)
    assert any("turning point of the tip radius" in e and "held at 3.2600 rad/s" in e for e in events), events


def _progress(tip_by_branch, tip, quantity="speed", track=0.189):
    from rigd.record.shape_results import ShapeProgress
    p = ShapeProgress({"segment": "1", "quantity": quantity, "asked": 7.16, "asked_unit": "rad/s",
                       "track_quantity": "tip_radius", "track_m": track, "tolerance_frac": 0.02,
                       "tip_radius_by_branch_m": tip_by_branch, "branch": "narrow", "branch_asked": "narrow",
                       "speed_rad_s": 7.16, "control": "the asked speed"})
    p.start(0.0)
    p.hold(1.0, 10.0)
    for k in range(1100):
        p.add(k * 0.01, tip, 0.5)
    return p


def test_the_branch_ended_on_is_named_only_near_its_whirl():
    """Outside the band the map holds one whirl: at 7.16 rad/s only the narrow one (0.189 m),
    and a line still wide (0.4126 m, +118.8 %) was said to have 'ended on the narrow branch'.
    Now a branch is named only within 5 % of its whirl, else 'no steady whirl'; the cameras'
    tip radius judges it where they measured."""
    from rigd.record.shape_results import NO_WHIRL, result_lines, result_rows
    assert _progress({"narrow": 0.189}, 0.4126).result()["ended_on_branch"] == NO_WHIRL
    assert _progress({"narrow": 0.189}, 0.19).result()["ended_on_branch"] == "narrow"
    judged = _progress({"narrow": 0.189}, 0.19).result(measured_tip_radius_m=0.41)
    assert judged["ended_on_branch"] == NO_WHIRL and judged["ended_judged_on"] == "cameras"
    line, = result_lines([{"segment": "1.2", "shape": _progress({"narrow": 0.189}, 0.4126).result()}])
    assert "ended on no steady whirl (not settled" in line and "ended on the narrow" not in line, line
    # the cameras' tip radius (added to the hold's figures after it) judges it in the lines and the report
    row, = result_rows([{"segment": "1.2", "shape": _progress({"narrow": 0.189}, 0.19).result(),
                         "measured_tip_radius_m": 0.41}])
    assert row["ended_on_branch"] == NO_WHIRL and row["ended_judged_on"] == "cameras"
    # a line without a jump has one whirl: the twin's error is no other branch
    assert _progress({"single": 0.78}, 0.70).result()["ended_on_branch"] == "single"


def test_feedforward_says_the_twin_reached_it():
    """Without cameras 'reached within 2 %' is the twin's, and says so."""
    from rigd.record.shape_results import result_lines
    line, = result_lines([{"segment": "1.2", "shape": _progress({"narrow": 0.189}, 0.19).result()}])
    assert "twin reached within 2% after" in line, line
