"""Segment windows on a recording's clock (rigd.plots.run_data, rigd.record.hold_curves):
from "segment PATH (KIND)" to "segment PATH done at W rad/s", the contract of
rigd.schedule.events, also where run.json has no per-segment figures (a daemon's folder) and
where a stop or a pause comes between segments."""
from pathlib import Path

import numpy as np
import pytest

from rigd.plots.run_data import RunData, RunDataError
from rigd.record.hold_curves import HoldCurves
from rigd.schedule.events import done_text


def run_with(events, meta=None, setpoint=None):
    run = RunData(Path("/nowhere"), meta or {}, [])
    t = np.arange(0, 100, 0.01)
    scalars = {"/rig/setpoint_rad_s": (t, setpoint(t) if setpoint else np.zeros_like(t))}
    run.__dict__["_channels"] = (scalars, events, {})
    return run


def test_a_daemon_job_ends_its_hold_at_the_done_event_not_at_the_next_job():
    # two jobs 60 s apart; the daemon's run.json lists recording files, not segment figures
    events = [(2.0, "segment 1 (hold)"), (8.0, done_text("1", 5.0)), (8.0, "stopped"),
              (66.0, "segment 1 (hold)"), (72.0, done_text("1", 7.0))]
    run = run_with(events, {"segments": [{"index": None, "rrd": "run.rrd"}]})
    a, b = run.holds()
    assert (a.t0, a.t1, a.setpoint_rad_s) == (2.0, 8.0, 5.0) and (b.t0, b.t1, b.setpoint_rad_s) == (66.0, 72.0, 7.0)
    with pytest.raises(RunDataError, match="no hold segment at 6 rad/s"):
        run.hold_at(6.0)


def test_without_done_events_the_setpoint_comes_from_the_recording():
    # an older recording, or a run killed in its hold: no done event, no run.json figures
    run = run_with([(2.0, "segment 1 (ramp)"), (4.0, "segment 2 (hold)")],
                   setpoint=lambda t: np.minimum(t, 4.0) * 1.5)
    ramp, hold = run.windows
    assert ramp.t1 == 4.0 and hold.t1 == pytest.approx(99.99) and hold.setpoint_rad_s == pytest.approx(6.0)
    assert run.hold_at(6.0) is hold


def test_two_holds_at_one_speed_must_be_named():
    events = [(0.0, "segment 1 (hold)"), (5.0, done_text("1", 8.7)), (5.0, "segment 2 (ramp)"),
              (6.0, done_text("2", 12.0)), (6.0, "segment 3 (hold)"), (9.0, done_text("3", 12.0)),
              (9.0, "segment 4 (hold)"), (14.0, done_text("4", 8.7))]
    run = run_with(events)
    with pytest.raises(RunDataError, match=r"2 hold segments at 8.7 rad/s \(segments 1, 4\): name one with --segment"):
        run.hold_at(8.7)
    assert run.hold_at(8.7, segment="4").t0 == 9.0


def test_the_live_curves_close_a_hold_at_its_done_event():
    curves = HoldCurves()
    curves.on_event(0.0, "segment 1 (hold)")
    for k in range(1000):                               # 10 s at 100 Hz, then a pause (no samples)
        curves.add(k * 0.01, 5.0, 0.5, 0.3)
    point = curves.on_event(10.0, done_text("1", 5.0))
    assert point == pytest.approx({"segment": "1", "speed_rad_s": 5.0, "tip_radius_m": 0.5, "verticality_m": 0.3})
    curves.on_event(10.0, "paused at segment 2: motor stopped")
    curves.add(30.0, 0.0, 0.23, 0.65)                  # the line at rest in the pause: not a hold's
    assert curves.on_event(40.0, "segment 3 (hold)") is None and len(curves.points) == 1
