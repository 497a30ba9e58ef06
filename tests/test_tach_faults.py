"""Issue 21 item 6: tach faults. A short dropout must not run the motor fast, chatter below a
stated rate rides through and above it trips by name, the rig trips on its own when it drives
with no tach edges, and no duty that is NaN or out of range is ever sent. Virtual-time tests
assert on the plant's truth; one runs in real time through the pty."""
from __future__ import annotations

import json
import math

import pytest

from rigd.control.loop import ControlLoop, LoopSettings, RunAborted
from rigd.control.regulator import NonFiniteInput, Regulator
from rigd.link import rigd_mavlink as mav
from rigd.link.link import RigLink
from rigd.config import LinkConfig
from rigd.schedule.model import load_schedule
from rigd.service.engine import run_schedule
from rigd.service.runner import SimSession
from rigd.sim_command import make_device, sim_motor_model
from test_realtime_run import SETTLE_HOLD, rig, run_port  # noqa: F401 (rig: the fixture)

MODEL = sim_motor_model()
HOLD15 = ('name = "hold15"\n[[segment]]\nkind = "ramp"\nto_rad_s = 15\nduration_s = 3\n'
          '[[segment]]\nkind = "hold"\nspeed_rad_s = 15\nduration_s = {hold}\n')
# one marker at 15 rad/s: an edge every 0.419 s; these 0.15 s bursts each swallow one
BURSTS = [f"tach-dropout={t}:0.15" for t in (9.85, 11.1, 12.35, 13.6, 14.85)]


def run_hold(tmp_path, faults, hold=20, fil=False):
    f = tmp_path / "hold.toml"
    f.write_text(HOLD15.format(hold=hold))
    device, _ = make_device(fil, faults)
    session = SimSession(device)
    loop = ControlLoop(session, LoopSettings(model=MODEL))
    try:
        result = run_schedule(load_schedule(f), session, loop.s, loop)
    finally:
        session.close()
    true = [s.true for s in loop.samples if s.t > 6.0]       # the hold, settled
    if result.status != "completed":
        raise RunAborted(result.cause)
    return result.segments[1], true


# ------------------------------------------------------------------ dropouts
@pytest.mark.parametrize("faults,missed", [(["tach-dropout=12:0.2"], 1), (BURSTS, 5)], ids=["one-0.2s", "five-0.15s"])
def test_a_short_dropout_keeps_the_true_speed_within_1_percent_and_is_in_the_figures(tmp_path, faults, missed):
    # before: +12.4 % (16.87 rad/s) for the one, +12.2 % for the five, no word of it
    hold, true = run_hold(tmp_path, faults)
    print(f"dropouts {faults}: true {min(true):.4f}..{max(true):.4f} rad/s, blind {hold['tach_blind_s']} s")
    assert max(abs(w - 15) for w in true) <= 0.01 * 15         # 0.03 % measured
    assert hold["rejected_edges"] == missed                      # the period spanning each gap
    assert hold["tach_blind_spans"] == missed and 0.3 * missed <= hold["tach_blind_s"] <= 0.9 * missed


# ------------------------------------------------------------------ chatter
def test_chatter_below_its_rate_rides_through_and_above_it_trips_by_name(tmp_path):
    hold, true = run_hold(tmp_path, ["tach-chatter=8:12:0.5"])   # 0.5 Hz, 12 s: no trip
    print(f"chatter 0.5 Hz: true {min(true):.4f}..{max(true):.4f} rad/s, {hold['spurious_edges']} spurious")
    assert hold["spurious_edges"] >= 5
    assert max(abs(w - 15) for w in true) <= 0.03 * 15         # -2.4 %/+0.7 % over 55 s measured
    with pytest.raises(RunAborted, match="tach chatter: 3 spurious tach edges"):
        run_hold(tmp_path, ["tach-chatter=8:12:1"])


def test_chatter_is_a_fault_kind_with_its_rate():
    from sim.faults import Faults
    f = Faults.parse(["tach-chatter=1:1:4"])
    assert f.chatter_edges(0, 5) == [1.0, 1.25, 1.5, 1.75]
    with pytest.raises(ValueError, match="RATE_HZ"):
        Faults.parse(["tach-chatter=1:1:0"])


# ------------------------------------------------------------------ the rig's own trip
def test_the_virtual_rig_trips_on_duty_without_tach_edges():
    device, _ = make_device(False, ["tach-dropout=0:100"])
    link = RigLink(LinkConfig(port="sim"), writer=device.write)

    def until(pred, seconds):
        for _ in range(int(seconds / 0.01)):
            device.step(0.01)
            link.feed(device.read())
            link.send_command(mav.RIG_CMD_KEEPALIVE)
            if link.telemetry is not None and pred(link.telemetry):
                return link.telemetry
        raise AssertionError("not within the time")
    until(lambda t: True, 0.1)
    link.send_command(mav.RIG_CMD_ARM)
    until(lambda t: t.state == mav.RIG_STATE_ARMED, 0.1)
    link.send_command(mav.RIG_CMD_SET_DUTY, 30000)
    t0 = until(lambda t: t.duty == 30000, 0.1).time_us
    tel = until(lambda t: t.state == mav.RIG_STATE_FAILSAFE, 3.0)
    assert tel.faults & mav.RIG_FAULT_TACH_LOSS and tel.duty == 0
    assert 2.0 <= (tel.time_us - t0) / 1e6 <= 2.02


# ------------------------------------------------------------------ finite duties
def test_the_regulator_never_turns_nan_into_duty():
    reg = Regulator(MODEL)
    for bad in (dict(omega=math.nan), dict(omega=math.inf), dict(disturbance=math.nan)):
        kw = dict(setpoint=10.0, omega=10.0, disturbance=0.0, dt=0.01) | bad
        with pytest.raises(NonFiniteInput, match="not finite"):   # before: 0.98, full duty
            reg.step(**kw)
    with pytest.raises(NonFiniteInput):
        reg.hold(10.0, math.nan, 0.01)
    assert reg.duty == 0.0


def test_the_link_refuses_a_duty_that_is_not_a_whole_number_in_range():
    sent = []
    link = RigLink(LinkConfig(port="sim"), writer=sent.append)
    for bad in (math.nan, -1, 65536, 0.5):
        with pytest.raises(ValueError, match="SET_DUTY refused"):
            link.send_command(mav.RIG_CMD_SET_DUTY, bad)
    assert sent == []
    link.send_command(mav.RIG_CMD_SET_DUTY, 65535)
    assert len(sent) == 1


def test_a_nan_twin_feedforward_never_reaches_the_duty():
    duties = {}
    for torque in (0.0, math.nan):
        device, _ = make_device(False)
        loop = ControlLoop(SimSession(device), LoopSettings(model=MODEL, twin_feedforward=True))
        loop.load_torque = lambda torque=torque: torque
        loop.start()
        loop.tick(10.0)
        duties[torque == 0.0] = loop.reg.duty
        if torque != 0.0:
            assert any("twin feedforward ignored" in text for _, text in loop.events)
    assert duties[False] == duties[True] and math.isfinite(duties[False])


# ------------------------------------------------------------------ real time, through the pty
def test_dropouts_in_real_time_through_the_pty_keep_the_true_speed(rig, tmp_path):
    # three 0.2 s dropouts whose phase steps 0.2 s against the 0.419 s edges: one at least
    # swallows an edge, however the run's start falls; at 14 s of device time, so that they
    # fall in the hold even when rigd took 9 s to start and arm (a loaded machine: at 8 s they
    # fell in the settle once rigd needed 3.4 s)
    r = rig(False, [f"tach-dropout={14 + k * 1.038:.3f}:0.2" for k in range(3)])
    # the rig is served from this test's process, which a loaded machine may starve for over
    # 0.5 s (seen with two busy loops): the link-loss bound is not what is tested here
    p = run_port(tmp_path, r, SETTLE_HOLD.format(w=15, hold=14), "--json", "--set", "control.link_loss_s=2")
    assert p.returncode == 0, p.stderr
    hold = json.loads(p.stdout)["segments"][1]
    assert hold["rejected_edges"] >= 1 and hold["tach_blind_spans"] >= 1
    t_hold = 13.5                                        # device time: settled by then
    true = [w for _, t, w, _ in r.samples if t_hold <= t <= 17.5]
    print(f"real time, dropouts: true {min(true):.3f}..{max(true):.3f} rad/s")
    assert true and max(abs(w - 15) for w in true) <= 0.01 * 15
