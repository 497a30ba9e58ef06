"""Issue 21: what a cold review of the first build of the end states found, each reproduced
(in virtual time through the daemon's service, or through the pty) and fixed."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

from fil_support import ROOT
from rigd.control.loop import LoopSettings
from rigd.link import rigd_mavlink as mav
from rigd.service import protocol as P
from rigd.service.estop_latch import HostEstopLatch
from rigd.service.runner import SimSession
from rigd.service.scheduler import RigService
from rigd.sim_command import make_device, sim_motor_model
from test_end_states import NEVER, mute_now, muted_service
from test_realtime_run import model_file, rig  # noqa: F401  (the pty rig fixture)


def ticks(service, n):
    for _ in range(n):
        service._tick_between_jobs()


def test_after_a_stop_the_rig_never_confirmed_the_next_job_needs_an_explicit_arm():
    """Before: the next hold armed itself (clearing the rig's own FAILSAFE) and ran 8.98 rad/s."""
    service, device, faults = muted_service()
    assert service.handle({"cmd": "set_speed", "rad_s": 8.0})["ok"]
    ticks(service, 200)
    mute_now(device, faults, for_s=0.7)                     # quiet as the stop is sent
    stop = service.handle({"cmd": "stop"})
    assert stop["ok"] is False and "NOT confirmed" in stop["text"]
    ticks(service, 100)                                     # the rig is back (its failsafe latched)
    hold = service.handle({"cmd": "hold", "speed_rad_s": 9.0, "duration_s": 2.0})
    assert hold["ok"] is False and "re-arm with `rigd arm`" in hold["error"], hold
    assert device.plant.omega_rad_s < 1.0
    assert service.handle({"cmd": "arm"})["ok"]
    assert service.handle({"cmd": "hold", "speed_rad_s": 9.0, "duration_s": 1.0})["ok"]


def test_a_shutdown_that_lands_as_a_job_is_taken_still_stops_it():
    """Before: a signal between run()'s check and the job's start was lost: a 60 s hold ran
    all 60 s. The signal is forced into that gap."""
    device, _ = make_device(False)
    service = RigService(SimSession(device, speedup=20.0), LoopSettings(model=sim_motor_model()))
    take = service._next
    fired = []

    def next_with_a_signal():
        with service._lock:
            queued = bool(service._jobs)
        if queued and not fired:
            fired.append(1)
            service.shutdown("SIGTERM")
        return take()
    service._next = next_with_a_signal
    loop = threading.Thread(target=service.run, daemon=True)
    loop.start()
    reply = service.request(P.parse({"cmd": "hold", "speed_rad_s": 6.0, "duration_s": 60.0}))
    loop.join(30)
    assert not loop.is_alive()
    assert reply["ok"] is False and "shutting down" in reply["error"], reply
    assert service.ending.stop_confirmed is True


def test_a_stop_while_a_job_arms_is_answered_not_a_traceback_nor_a_trip(capsys):
    service = RigService(SimSession(make_device(False)[0]), LoopSettings(model=sim_motor_model()), threaded=False)
    push = service.loop.push_limits

    def push_then_a_stop_arrives():
        push()
        service.loop.preempt = "stop"            # what request() does for a stop meanwhile
    service.loop.push_limits = push_then_a_stop_arrives
    reply = service.handle({"cmd": "hold", "speed_rad_s": 5.0, "duration_s": 1.0})
    service.loop.push_limits = push
    assert reply["ok"] is False and "before it started" in reply["error"], reply
    assert "Traceback" not in capsys.readouterr().err
    assert service.status()["tripped"] is None
    assert service.handle({"cmd": "hold", "speed_rad_s": 5.0, "duration_s": 0.3})["ok"]


def test_clear_estop_on_a_holding_daemon_with_nothing_latched_changes_nothing():
    """Before: it set a trip ("e-stop cleared") while the motor held 8 rad/s; arm then zeroed
    the duty."""
    service = RigService(SimSession(make_device(False)[0]), LoopSettings(model=sim_motor_model()), threaded=False)
    assert service.handle({"cmd": "hold", "speed_rad_s": 8.0, "duration_s": 3.0})["ok"]
    clear = service.handle({"cmd": "clear_estop"})
    assert clear["ok"] and "nothing to clear" in clear["text"]
    ticks(service, 300)
    st = service.status()
    assert st["armed"] and st["tripped"] is None and st["holding_rad_s"] == 8.0
    assert abs(service.session.true_speed() - 8.0) < 0.1


def test_an_mcu_reset_while_estopped_is_estopped_again():
    """Before: the latch was re-asserted only when the daemon started; an Arduino reset by a
    reopened port forgot its e-stop while the host still held it."""
    service, device, faults = muted_service()
    assert service.handle({"cmd": "estop"})["ok"]
    device.device.reset()                                   # the rig forgets it
    assert device.state != mav.RIG_STATE_ESTOP
    ticks(service, 20)
    assert device.state == mav.RIG_STATE_ESTOP


def test_two_threads_latching_at_once_both_keep_it(tmp_path):
    """Before: one temporary file for both: 21 of 600 latches failed 'No such file'."""
    latch = HostEstopLatch(tmp_path / "rig.json")
    errors = []

    def latch_many():
        for _ in range(300):
            err = latch.set("e-stop")
            if err:
                errors.append(err)
    threads = [threading.Thread(target=latch_many) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and latch.latched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.json"]


def test_identify_refuses_a_latched_rig_too(rig, tmp_path, monkeypatch):
    """Before: only `rigd run --port` checked the host's latch; identify armed and ran."""
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    r = rig(False)
    assert HostEstopLatch.for_port(str(r.link)).set("a test's e-stop") is None
    p = subprocess.run([sys.executable, "-m", "rigd.cli", "identify", "--port", str(r.link), "-o",
                        tmp_path / "m.toml"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2 and "e-stop latched on the host" in p.stderr and "Traceback" not in p.stderr
    assert max(w for _, _, w, _ in r.samples) < 0.05 and not (tmp_path / "m.toml").exists()


def test_a_run_whose_stderr_went_away_still_finalises_its_run_json(tmp_path):
    """Before: exit 1, run.json "running": the first progress line raised EPIPE/EIO."""
    f = tmp_path / "s.toml"
    f.write_text('name = "x"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 5\nduration_s = 1\n')
    r, w = os.pipe()
    p = subprocess.Popen([sys.executable, "-m", "rigd.cli", "run", f, "--sim", "--speedup", "max",
                          "--twin-preset", "none", "--runs-dir", tmp_path / "runs"], stdout=subprocess.PIPE,
                         stderr=w, text=True, cwd=ROOT)
    os.close(w)
    os.close(r)                                              # the reader of stderr went away
    out, _ = p.communicate(timeout=120)
    run = json.loads(next((tmp_path / "runs").glob("*/run.json")).read_text())
    assert run["status"] == "completed" and run["stop_confirmed"] is True, run
    assert p.returncode == 0 and out.strip().splitlines()[-1].startswith("completed; motor stopped")
