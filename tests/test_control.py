"""Closed-loop speed control on the simulated rig in virtual time: schedules, the
estimator, the regulator, identification, safety trips, and the run contract."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from rigd.control.estimator import EstimatorSettings, SpeedEstimator
from rigd.control.loop import ControlLoop, LoopSettings, RunAborted
from rigd.control.model import MotorModel
from rigd.link import rigd_mavlink as mav
from rigd.schedule.model import ScheduleError, load_schedule
from rigd.schedule.profile import dry_run
from rigd.service.identify import identify
from rigd.control.loop import ControlLoop
from rigd.service.engine import run_schedule
from rigd.service.runner import SimSession
from rigd.sim_command import make_device
from sim.plant import MotorParams

MODEL = MotorModel.from_plant_params(MotorParams())

STEP = """name = "step"
[[segment]]
kind = "settle"
speed_rad_s = 12
tolerance_frac = 0.005
min_s = 3
timeout_s = 30
[[segment]]
kind = "hold"
speed_rad_s = 12
duration_s = 10
[[segment]]
kind = "step"
to_rad_s = 25
duration_s = 10
"""


def schedule_file(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def run(tmp_path, text=STEP, faults=(), session_cls=SimSession):
    device, _ = make_device(False, faults)
    session = session_cls(device)
    loop = ControlLoop(session, LoopSettings(model=MODEL))
    try:
        ending = run_schedule(load_schedule(schedule_file(tmp_path, text)), session, loop.s, loop)
        return {"segments": ending.segments, "loop": loop, "link": session.link.summary(), "ending": ending}, device
    finally:
        session.close()


# ------------------------------------------------------------------ schedules
def test_schedule_errors_name_file_segment_and_field(tmp_path):
    bad = schedule_file(tmp_path, 'name = "x"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 5\n'
                                  '[[segment]]\nkind = "ramp"\nto_rad_s = 3\nduration_s = 2\nspeed = 1\n'
                                  '[[segment]]\nkind = "jump"\n', "bad.toml")
    with pytest.raises(ScheduleError) as info:
        load_schedule(bad)
    msg = str(info.value)
    assert "bad.toml: segment 1 (hold): duration_s: Field required" in msg
    assert "bad.toml: segment 2 (ramp): speed: unknown field" in msg
    assert "bad.toml: segment 3 (jump): unknown kind" in msg


def test_schedule_speed_limit_and_settle_consistency(tmp_path):
    with pytest.raises(ScheduleError, match=r"segment 1 \(hold\): speed_rad_s: 70.0 exceeds max_speed_rad_s 30"):
        load_schedule(schedule_file(tmp_path, 'name = "x"\nmax_speed_rad_s = 30\n[[segment]]\nkind = "hold"\n'
                                              'speed_rad_s = 70\nduration_s = 1\n'))
    with pytest.raises(ScheduleError, match=r"segment 1 \(settle\).*timeout_s must be at least min_s"):
        load_schedule(schedule_file(tmp_path, 'name = "x"\n[[segment]]\nkind = "settle"\nspeed_rad_s = 5\n'
                                              'tolerance_frac = 0.01\nmin_s = 10\ntimeout_s = 5\n'))


def test_repeat_and_dry_run_profile(tmp_path):
    s = load_schedule(schedule_file(tmp_path, '''name = "r"
[[segment]]
kind = "ramp"
to_rad_s = 10
duration_s = 5
[[segment]]
kind = "repeat"
count = 3
[[segment.segment]]
kind = "step"
to_rad_s = 15
duration_s = 2
[[segment.segment]]
kind = "step"
to_rad_s = 10
duration_s = 2
[[segment.segment]]
kind = "mark"
text = "pass done"
[[segment]]
kind = "adams-step"
x0 = 0
h0 = 10
x1 = 20
h1 = 20
'''))
    plan = dry_run(s)
    assert plan["total_s"] == 5 + 3 * 4 + 20
    kinds = [r["kind"] for r in plan["segments"]]
    assert kinds == ["ramp"] + ["step", "step", "mark"] * 3 + ["adams-step"]
    assert plan["segments"][-1]["to_rad_s"] == 20.0
    assert plan["segments"][2]["segment"] == "2.2#1" and plan["segments"][8]["segment"] == "2.2#3"


def test_dry_run_and_bad_schedule_through_the_cli(tmp_path):
    good = schedule_file(tmp_path, STEP)
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "run", str(good), "--dry-run", "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0 and json.loads(r.stdout)["total_s"] == [23.0, 50.0]
    bad = schedule_file(tmp_path, 'name = "x"\n[[segment]]\nkind = "hold"\nspeed_rad_s = -1\nduration_s = 1\n',
                        "neg.toml")
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "run", str(bad), "--sim", "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "neg.toml: segment 1 (hold): speed_rad_s" in r.stderr and r.stdout == ""


# ------------------------------------------------------------------ the loop
def test_step_and_holds_meet_the_goals_in_virtual_time(tmp_path):
    result, _ = run(tmp_path)
    settle, hold, step = result["segments"]
    assert settle["settled"] is True
    # on the plant's true speed (the tach's revolution averages agree)
    assert hold["true_rms_error_rad_s"] <= 0.001 * 12
    assert step["true_settle_s"] <= 1.5 and step["true_overshoot_frac"] <= 0.02
    assert step["settle_s"] <= 1.5 and step["mean_rad_s"] == pytest.approx(25, rel=1e-3)
    assert result["link"]["seq_gaps"] == 0


def test_same_schedule_twice_gives_identical_speed_series(tmp_path):
    a, _ = run(tmp_path)
    b, _ = run(tmp_path)
    sa = [(s.t, s.estimate, s.duty, s.true) for s in a["loop"].samples]
    sb = [(s.t, s.estimate, s.duty, s.true) for s in b["loop"].samples]
    assert len(sa) > 2000 and sa == sb


def test_run_json_contract(tmp_path):
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "run", str(schedule_file(tmp_path, STEP)), "--sim",
                        "--speedup", "max", "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["status"] == "completed" and out["exit_code"] == 0 and out["run_folder"]
    segs = out["segments"]
    assert [s["kind"] for s in segs] == ["settle", "hold", "step"]
    for s in segs:
        assert {"index", "kind", "setpoint_rad_s", "mean_rad_s", "rms_error_rad_s", "settle_s",
                "overshoot_frac"} <= set(s)


@pytest.mark.parametrize("fault,cause", [("tach-dropout=6:5", "tach lost: no tach edge for"),
                                         ("stall=6:5", "tach lost: no tach edge for")])
def test_tach_loss_while_driven_stops_the_motor(tmp_path, fault, cause):
    result, device = run(tmp_path, faults=[fault])
    ending = result["ending"]
    assert ending.status == "aborted" and cause in ending.cause and ending.stop_confirmed and device.duty == 0


def test_lost_link_stops_the_run_and_the_firmware_watchdog_stops_the_motor(tmp_path):
    class Cut(SimSession):
        """The cable is cut at 8 s: nothing crosses in either direction."""
        def advance(self, dt):
            self.device.step(dt)
            data = self.device.read()
            if self.device.time_s < 8.0:
                self.link.feed(data)

    device, _ = make_device(False)
    session = Cut(device)
    session.link._writer = lambda b: device.write(b) if device.time_s < 8.0 else None
    ending = run_schedule(load_schedule(schedule_file(tmp_path, STEP)), session, LoopSettings(model=MODEL))
    assert ending.status == "aborted" and "link lost" in ending.cause
    device.step(0.5)                               # the PC is silent: the rig's own watchdog
    assert device.state == mav.RIG_STATE_FAILSAFE and device.duty == 0
    assert device.faults_bits & mav.RIG_FAULT_FAILSAFE


def test_estop_on_the_rig_aborts(tmp_path):
    device, _ = make_device(False)
    session = SimSession(device)
    loop = ControlLoop(session, LoopSettings(model=MODEL))
    loop.start()
    for _ in range(200):
        loop.tick(10.0)
    session.link.send_command(mav.RIG_CMD_ESTOP)     # e.g. a button wired to the MCU
    with pytest.raises(RunAborted, match="e-stop latched"):
        for _ in range(10):
            loop.tick(10.0)
    assert device.duty == 0


# ------------------------------------------------------------------ parts
def test_estimator_learns_marker_placement_error():
    """Four markers placed 0.03 rad off: raw per-period speeds scatter by ~2 %, the
    learnt pitches bring the estimate within 0.2 % of the true speed."""
    rng = np.random.default_rng(4)
    offsets = rng.normal(0, 0.03, 4)
    marks = np.array([k * math.pi / 2 + offsets[k] for k in range(4)])
    w_true = 15.0
    est = SpeedEstimator(MODEL, EstimatorSettings(markers=4))
    duty = MODEL.steady_duty(w_true)
    est.omega = w_true
    est.update(0, 0, 0)
    count, last, raw = 0, None, []
    for rev in range(60):
        for k in range(4):
            t_edge = (rev * 2 * math.pi + marks[k]) / w_true
            est.predict(t_edge, duty)
            if last is not None:
                period = t_edge - last
                raw.append((math.pi / 2) / period)
                est.update(count + 1, int(round(t_edge * 2e6)), int(round(period * 2e6)))
            count += 1
            last = t_edge
    assert np.ptp(raw) / w_true > 0.02
    assert est.measured == pytest.approx(w_true, rel=2e-3)
    assert est.omega == pytest.approx(w_true, rel=2e-3)


def test_estimator_rejects_outliers_and_bounds_speed_when_edges_stop():
    est = SpeedEstimator(MODEL)
    w = 12.0
    est.omega = w
    est.update(0, 0, 0)
    p = 2 * math.pi / w
    t = 0.0
    for k in range(1, 10):
        t = k * p
        est.predict(t, MODEL.steady_duty(w))
        est.update(k, int(t * 2e6), int(p * 2e6))
    est.predict(t + 0.01, MODEL.steady_duty(w))
    assert not est.update(10, int((t + 0.01) * 2e6), int(0.01 * 2e6))   # a reflection 10 ms later
    t += p
    est.predict(t, MODEL.steady_duty(w))                                 # the next real edge, a pitch on
    assert est.update(11, int(t * 2e6), int((p - 0.01) * 2e6))
    assert (est.spurious, est.rejected) == (1, 0) and est.measured == pytest.approx(w, rel=1e-3)
    t += 1.6 * p
    est.predict(t, MODEL.steady_duty(w))
    assert not est.update(12, int(t * 2e6), int(1.6 * p * 2e6))           # late: refused
    assert est.rejected == 1
    est.predict(t + 5.0, MODEL.steady_duty(w))                           # edges stop: a jam
    assert est.omega <= 2 * math.pi / 4.99 * 1.05


def test_identify_recovers_the_motor(tmp_path):
    device, _ = make_device(False)
    model, report = identify(SimSession(device), LoopSettings(model=MODEL, max_speed_rad_s=60))
    assert model.a_duty_per_rad_s == pytest.approx(MODEL.a_duty_per_rad_s, rel=0.03)
    assert model.b_duty == pytest.approx(MODEL.b_duty, rel=0.10)     # includes the tether's load
    assert model.tau_s == pytest.approx(MODEL.tau_s, rel=0.10)
    assert len(report["stairs"]) == 7 and report["stairs"][-1]["duty"] == 0.85


def test_python_client_in_virtual_time():
    from rigd.client import Rig
    with Rig.connect(sim=True) as rig:
        s = rig.settle(14.0, tolerance_frac=0.005, min_s=2, timeout_s=30)["segments"][0]
        assert s["settled"]
        h = rig.hold(14.0, 5)["segments"][0]
        assert h["true_rms_error_rad_s"] < 0.014
        rig.mark("done")
        assert rig.status()["armed"] is True
    # leaving the block stopped the motor
    assert rig._b.loop.armed is False


def test_control_settings_are_validated_before_anything_moves(tmp_path):
    f = schedule_file(tmp_path, STEP)
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "run", str(f), "--sim", "--set", "control.kp=-1"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "control.kp" in r.stderr
    cfg = schedule_file(tmp_path, "[control]\nslew_rad_s2 = 10\ngain = 3\n", "rig.toml")
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "run", str(f), "--sim", "--config", str(cfg)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "rig.toml: control.gain: unknown key" in r.stderr


def test_overspeed_trips_on_the_raw_edge_period_and_stops_the_motor():
    device, _ = make_device(False)
    loop = ControlLoop(SimSession(device), LoopSettings(model=MODEL, max_speed_rad_s=10.0))
    loop.start()
    with pytest.raises(RunAborted, match="overspeed") as trip:
        for _ in range(1000):
            loop.drive(MODEL.steady_duty(13.0))  # open loop, towards 1.3 x the limit
    # accelerating, one revolution's average passes 1.05 x (host) and 1.10 x (the MCU's own
    # trip, pushed at arm) between two edges; the MCU acts first, in its capture ISR
    assert "raw edge period" in str(trip.value) or "rig's own overspeed" in str(trip.value)
    assert device.duty == 0 and device.state in (mav.RIG_STATE_DISARMED, mav.RIG_STATE_FAILSAFE)
    assert device.plant.omega_rad_s < 12.0       # 11.52 measured: one marker averages a revolution
    assert any("overspeed" in text for _, text in loop.events)


def test_setpoint_outside_the_limit_trips_before_it_is_commanded():
    device, _ = make_device(False)
    loop = ControlLoop(SimSession(device), LoopSettings(model=MODEL, max_speed_rad_s=10.0))
    loop.start()
    for bad in (12.0, float("nan")):
        with pytest.raises(RunAborted, match="outside 0..10"):
            loop.tick(bad)
        assert device.duty == 0
        loop.start()


def test_twin_feedforward_adds_the_predicted_load():
    duties = {}
    for ff in (False, True):
        device, _ = make_device(False)
        loop = ControlLoop(SimSession(device), LoopSettings(model=MODEL, twin_feedforward=ff))
        loop.load_torque = lambda: 0.01                    # N m, as the lockstep twin predicts
        loop.start()
        loop.tick(10.0)
        duties[ff] = loop.reg.duty
    assert duties[True] - duties[False] == pytest.approx(0.01 * MODEL.duty_per_nm, rel=1e-6)
    with pytest.raises(ValueError, match="duty_per_nm"):
        ControlLoop(SimSession(make_device(False)[0]),
                    LoopSettings(model=MODEL.model_copy(update={"duty_per_nm": None}), twin_feedforward=True))


# ------------------------------------------------------------------ segment figures (issue 11)
def test_segment_figures_come_from_the_samples_own_timestamps(tmp_path):
    """A hold from rest reports its mean; duration is the segment's span on the MCU clock,
    not one sample interval times the count; an unsettled segment's RMS covers all of it."""
    text = ('name = "x"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 12\nduration_s = 6\n'
            '[[segment]]\nkind = "settle"\nspeed_rad_s = 20\ntolerance_frac = 0.0001\nmin_s = 5\ntimeout_s = 3\n')
    # (min_s > timeout_s is refused by the schedule model, so build the unsettled case below)
    with pytest.raises(ScheduleError):
        load_schedule(schedule_file(tmp_path, text))
    text = text.replace("min_s = 5", "min_s = 3")
    r, _ = run(tmp_path, text)
    hold, settle = r["segments"]
    assert hold["mean_rad_s"] == pytest.approx(12, rel=0.01)        # from rest, still a mean
    assert hold["duration_s"] == pytest.approx(6.0, abs=0.011)
    assert hold["samples"] == pytest.approx(600, abs=1)
    assert settle["settled"] is False and settle["duration_s"] == pytest.approx(3.0, abs=0.011)
    # over every edge of the segment, not the last one
    assert settle["edges"] > 5 and settle["rms_error_rad_s"] > 0
