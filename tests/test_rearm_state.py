"""State that must not survive a stop, an e-stop or a re-arm: each arming starts the estimate
(and the setpoint) afresh, and the edge the rig saw before the arm is no measurement.

Reported (twice, on the test daemon at 20x, limit 20 rad/s): set-speed 60 rpm, stop,
set-speed 5 --duration 1, set-speed 3, stop, wait for rest, estop, clear-estop, arm, stop;
then a schedule holding 5 rad/s tripped "tach disagrees with the motor model: 2 edges in a
row faster than the model". The first edge after the arm was timed against the last edge
before it (26 s earlier, across the rest): taken as a speed of 0.24 rad/s it dragged the
observer from 5 to 2 rad/s and loaded a false disturbance, and the next good edges were
judged faster than the model. In virtual time here, the gaps between commands standing for
the CLI's wall time at 20x (the same gaps give the same series)."""
import math
import subprocess
import sys
import types

import pytest

from rigd.client import Rig
from rigd.control.estimator import SpeedEstimator
from rigd.control.loop import LoopSettings
from rigd.control.model import MotorModel
from daemon_support import serving
from rigd.service.daemon import RigService
from rigd.service.runner import SimSession
from rigd.service.status_text import status_lines
from rigd.sim_command import make_device
from sim.plant import MotorParams

MAX = 20.0
MODEL = MotorModel.from_plant_params(MotorParams())
HOLD5 = 'name = "five"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 5\nduration_s = {d}\n'


def local_rig():
    rig = Rig.connect(sim=True)
    rig._b.service.loop.s.max_speed_rad_s = MAX
    return rig


def wait(rig, s):
    """`s` seconds of rig time between two commands (the daemon's loop ticks meanwhile)."""
    n = int(round(s / 0.01))
    if n:
        list(rig.telemetry(n))


# the wall time between the CLI commands, at 20x, of one sequence that tripped
GAPS = [4.08, 2.34, 1.16, 5.19, 0.49, 4.19, 4.63, 6.42, 8.00, 0.22]


def test_the_reported_sequence_then_a_schedule_at_5_rad_s_runs_without_a_trip():
    rig = local_rig()
    service = rig._b.service
    g = iter(GAPS)
    rig.set_speed(60 * 2 * math.pi / 60)                # rigd set-speed 60 --rpm
    wait(rig, next(g))
    rig.stop()
    wait(rig, next(g))
    assert rig.hold(5.0, 1.0)["holding_rad_s"] == 5.0   # rigd set-speed 5 --duration 1: hold, then stop
    rig.stop()
    wait(rig, next(g))
    rig.set_speed(3.0)
    wait(rig, next(g))
    rig.stop()
    wait(rig, next(g))
    while abs(service.session.true_speed()) > 0.05:      # wait until the arm is at rest
        wait(rig, 0.1)
    wait(rig, next(g))
    for cmd in ("estop", "clear_estop", "arm", "stop"):
        assert getattr(rig, cmd)()["ok"], cmd
        wait(rig, next(g))
    reply = rig.run(HOLD5.format(d=8))                    # raised "tach disagrees ..." before
    seg = reply["segments"][0]
    assert reply["ok"] and seg["edges"] >= 5
    assert seg["mean_rad_s"] == pytest.approx(5.0, rel=0.02)
    assert service.loop.est.rejected == 0                 # no edge of the run was refused
    assert not rig.status()["tripped"]
    rig.close()


@pytest.mark.parametrize("to_next_edge_rad", [0.3, 2.5, 4.5, 6.1])
def test_a_run_after_a_long_rest_is_judged_only_on_edges_after_the_arm(to_next_edge_rad):
    """Wherever the arm came to rest (the marker just ahead, or a turn away), the run after
    the rest, the e-stop and the re-arm sees every edge agree with the model."""
    rig = local_rig()
    service = rig._b.service
    rig.hold(3.0, 3.0)
    rig.stop()
    while abs(service.session.true_speed()) > 0.05:
        wait(rig, 0.1)
    wait(rig, 20.0)                                       # at rest: the last edge is old
    plant = service.session.device.plant
    pitch = 2 * math.pi
    plant.angle_rad = (math.floor(plant.angle_rad / pitch) + 1) * pitch - to_next_edge_rad   # nudged by hand
    rig.estop()
    rig.clear_estop()
    rig.arm()
    rig.stop()
    reply = rig.run(HOLD5.format(d=8))
    est = service.loop.est
    assert reply["ok"] and est.rejected == 0 and est.fast_in_row == 0
    assert reply["segments"][0]["mean_rad_s"] == pytest.approx(5.0, rel=0.02)
    rig.close()


def test_the_first_edge_after_arming_only_resyncs():
    """The baseline taken at the arm counts the edges the rig saw, not their time: the first
    edge after it (its period spans the time before the arm) is no measurement."""
    est = SpeedEstimator(MODEL)
    stale = int(10.0 * 2e6)                               # the last edge, 30 s before the arm
    est.t = 40.0
    est.update(6, stale, int(1.9 * 2e6))                  # the arm's baseline
    assert est.last_edge_t is None
    duty = MODEL.steady_duty(5.0)
    est.predict(41.0, duty)
    omega, load = est.omega, est.disturbance
    assert not est.update(7, int(41.0 * 2e6), int(31.0 * 2e6))   # 31 s "period": not a speed
    assert (est.omega, est.disturbance, est.measured, est.edges_seen) == (omega, load, 0.0, 0)
    assert est.last_edge_t == 41.0                        # ... but the next one is timed from it
    est.predict(41.0 + pitch_s(5.0), duty)
    assert est.update(8, int((41.0 + pitch_s(5.0)) * 2e6), int(pitch_s(5.0) * 2e6))
    assert est.measured == pytest.approx(5.0, rel=1e-6) and est.edges_seen == 1


def pitch_s(w):
    return 2 * math.pi / w


def test_a_job_after_a_re_arm_starts_from_setpoint_0_not_the_last_jobs():
    """A ramp by rate lasts |to - start| / rate from the setpoint it starts at: after a stop
    and an arm that is 0 (the regulator starts from rest), not the 3 rad/s held before."""
    rig = local_rig()
    rig.set_speed(3.0)
    wait(rig, 1.0)
    rig.stop()
    rig.arm()
    assert rig.status()["setpoint_rad_s"] == 0.0
    rig.stop()
    ramp = 'name = "r"\n[[segment]]\nkind = "ramp"\nto = 4\nrate = 2\n'
    seg = rig.run(ramp)["segments"][0]
    assert seg["duration_s"] == pytest.approx(2.0, abs=0.011)
    rig.close()


# ------------------------------------------------------------------ the twin in status
class _Recorded:
    """What RigService uses of a RecordedRun: the twin, fed from the loop's samples."""

    def __init__(self, twin):
        from types import SimpleNamespace
        self.twin = twin
        self.on_event = None
        self.folder = SimpleNamespace(path="/nowhere/recorded")   # status names the session's folder

    def on_sample(self, sample):
        self.twin.post(sample.t, sample.angle, sample.estimate)

    # the rest of RecordedRun's interface to the service: nothing recorded here
    def enable_rotation(self, link=None, clock=None, budget_mb=None):
        pass

    def new_segment(self, label):
        return False

    def maybe_rotate(self):
        return False

    def camera_hold(self, stats, t_end):
        pass

    def storage_fault(self):
        return None

    def job_ended(self, cmd, reply):
        pass


def test_status_has_no_twin_when_the_daemon_runs_none():
    rig = local_rig()
    st = rig.status()
    assert "twin" in st and st["twin"] is None
    assert "twin:      none (no lockstep twin)" in status_lines(st)
    rig.close()


def test_status_reports_the_twin_and_rigd_status_prints_it(tmp_path):
    from rigd.twin.lockstep import LockstepTwin
    from rigd.twin.presets import load_twin_config
    twin = LockstepTwin(load_twin_config("spiderwire-58in"), threaded=False)
    device, _ = make_device(False)
    service = RigService(SimSession(device, speedup=20.0), LoopSettings(model=MODEL, max_speed_rad_s=MAX),
                         recorded=_Recorded(twin))
    st = service.status()["twin"]
    assert st == {"preset": "spiderwire-58in", "tip_radius_m": None, "verticality_m": None,
                  "lag_s": 0.0, "resets": 0}                 # found from its config; not yet observed
    tmp_path.chmod(0o700)
    path = tmp_path / "rigd.sock"
    with serving(service, path):
        rig = Rig.connect(socket=path)
        assert rig.hold(4.0, 1.0)["ok"]
        st = rig.status()["twin"]
        assert st["preset"] == "spiderwire-58in" and st["resets"] == 0
        assert st["tip_radius_m"] > 0 and isinstance(st["verticality_m"], float) and st["lag_s"] >= 0
        r = subprocess.run([sys.executable, "-m", "rigd.cli", "status", "--socket", str(path)],
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 0, r.stderr
        line = next(x for x in r.stdout.splitlines() if x.startswith("twin:"))
        assert "preset spiderwire-58in" in line and "tip radius" in line and " m" in line
        assert "verticality" in line and "lag" in line and "resets 0" in line
        rig.stop()
        rig.close()
    named = RigService(SimSession(make_device(False)[0]), LoopSettings(model=MODEL),
                       recorded=_Recorded(types.SimpleNamespace(latest=None, lag_s=0.0, resets=2,
                                                                     load_torque=lambda: None)),
                       twin_preset="russell-anderson-1977")
    assert named.status()["twin"]["preset"] == "russell-anderson-1977"
    assert named.status()["twin"]["resets"] == 2
