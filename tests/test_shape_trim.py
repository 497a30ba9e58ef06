"""The shape hold's outer loop (rigd.schedule.shape_trim) on its own, against a line whose
shape is a known function of speed: where it converges, its bounded rate, and that it never
commands past the speed limit or a fold (it stops short and says so)."""
from __future__ import annotations

import pytest

from rigd.schedule.shape_trim import MAX_RATE_RAD_S2, ShapeTrim


def _line(offset_m: float, slope: float = -0.06, at: float = 13.3):
    """A line hanging `offset_m` lower than the twin's at every speed, measured at once."""
    state = {"sp": at}

    def measure(t0, t1):
        return {"measured": True, "verticality_m": 0.60 + offset_m + slope * (state["sp"] - at),
                "verticality_unc_m": 1e-4}
    return state, measure


def _run(trim, state, seconds, dt=0.01):
    sps, t = [], 0.0
    while t < seconds:
        state["sp"] = trim.tick(t)
        sps.append(state["sp"])
        t += dt
    return sps


def _trim(measure, events, high=25.0, high_is="speed limit"):
    return ShapeTrim("verticality", 0.60, 13.3, -0.06, 8.0, high, high_is, "stability", 3.0, measure,
                     events.append, "shape segment 1")


def test_it_corrects_a_wrong_twin_at_a_bounded_rate():
    state, measure = _line(+0.0084)                 # the true line 1.4 % lower, as cd 0.30 against 0.25
    events = []
    trim = _trim(measure, events)
    sps = _run(trim, state, 60.0)
    want = 13.3 + 0.0084 / 0.06                     # where the line is at 60 cm: 13.44 rad/s
    assert sps[-1] == pytest.approx(want, abs=0.002 * want)
    assert max(abs(b - a) for a, b in zip(sps, sps[1:])) <= MAX_RATE_RAD_S2 * 0.01 + 1e-12
    assert sps[int(5.9 / 0.01)] == 13.3            # nothing moves before the line settled and was measured
    assert trim.measurements >= 2 and events and "setpoint 13.3000 ->" in events[0]


def test_a_correction_past_the_speed_limit_stops_at_it_and_says_so():
    state, measure = _line(+0.06)                   # would need 14.3 rad/s
    events = []
    trim = _trim(measure, events, high=13.5)
    sps = _run(trim, state, 80.0)
    assert max(sps) == pytest.approx(13.5) and sps[-1] == pytest.approx(13.5)
    said = [e for e in events if "beyond the speed limit" in e]
    assert len(said) == 1 and "held at 13.5000 rad/s, short of it" in said[0], events
    assert trim.summary()["corrections"][-1]["limited_by"] == "speed limit"


def test_it_never_crosses_a_fold():
    state, measure = _line(+0.06)
    events = []
    trim = _trim(measure, events, high=13.6, high_is="fold")
    sps = _run(trim, state, 80.0)
    assert max(sps) == pytest.approx(13.6)
    assert any("beyond the fold, past which the line would jump to the other whirl" in e for e in events), events


def test_no_measurement_no_correction():
    events = []
    trim = _trim(lambda t0, t1: {"measured": False, "reason": "no calibrated camera"}, events)
    state = {"sp": 13.3}
    assert set(_run(trim, state, 30.0)) == {13.3} and trim.measurements == 0 and not events


def test_a_measurement_that_raises_ends_the_loop_not_the_run():
    events = []

    def broken(t0, t1):
        raise RuntimeError("fit exploded")
    trim = _trim(broken, events)
    assert set(_run(trim, {"sp": 13.3}, 30.0)) == {13.3}
    assert len(events) == 1 and "the outer loop stops, the speed stays at 13.3000 rad/s" in events[0]
