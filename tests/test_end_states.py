"""Issue 21, item 1: what rigd says of the motor after its last stop is what the rig
confirmed. A rig that stops answering (sim.faults `mute`: it hears nothing and sends
nothing, while its clock, its watchdog and its motor run on) before the final stop is
confirmed makes every path say "stop NOT confirmed ... cut power", exit 4 and
`stop_confirmed: false`, never "motor stopped" or "completed" with exit 0.

Virtual time for the deterministic cases (the mute placed on the device's clock); real
time through the pty for the signals, where a person's Ctrl-C meets a frozen rig."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

from fil_support import ROOT
from rigd.control.loop import LoopSettings
from rigd.link import rigd_mavlink as mav
from rigd.service.runner import SimSession
from rigd.service.scheduler import RigService
from rigd.sim_command import make_device, sim_motor_model
from sim.faults import Window
from test_realtime_run import model_file, rig, run_port, wait_driven  # noqa: F401  (the pty rig fixture)

HOLD = 'name = "short"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 6\nduration_s = 3\n'
LONG = 'name = "long"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 12\nduration_s = 60\n'
NEVER = 1e6                       # a mute window far away: the device comes wrapped to take one


def run_cli(tmp_path, *args, timeout=120):
    return subprocess.run([sys.executable, "-m", "rigd.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def only_run_json(tmp_path):
    return json.loads(next((tmp_path / "runs").glob("*/run.json")).read_text())


# ------------------------------------------------------------------ rigd run, virtual time
def test_a_final_stop_the_rig_does_not_answer_is_not_reported_as_completed(tmp_path):
    """Before: the final DISARM resent 101 times in 0.5 s, then exit 0, "completed". The 3 s
    hold ends at 3.03 s of device time (arming takes the first 30 ms); the rig goes quiet
    5 ms before, inside the last tick, so the hold itself completes."""
    f = tmp_path / "hold.toml"
    f.write_text(HOLD)
    r = run_cli(tmp_path, "run", f, "--sim", "--speedup", "max", "--twin-preset", "none",
                "--runs-dir", tmp_path / "runs", "--fault", "mute=3.025:5")
    assert "Traceback" not in r.stderr
    assert r.returncode == 4, (r.returncode, r.stdout, r.stderr)
    last = r.stdout.strip().splitlines()[-1]
    assert last.startswith("completed; stop NOT confirmed: the rig does not answer; cut power"), last
    assert "motor stopped" not in r.stdout + r.stderr
    run = only_run_json(tmp_path)
    assert run["status"] == "completed" and run["stop_confirmed"] is False and run["exit_code"] == 4
    assert "NOT confirmed" in run["ended"]


def test_a_confirmed_final_stop_says_so_with_the_rigs_figure(tmp_path):
    f = tmp_path / "hold.toml"
    f.write_text(HOLD)
    r = run_cli(tmp_path, "run", f, "--sim", "--speedup", "max", "--twin-preset", "none",
                "--runs-dir", tmp_path / "runs")
    assert r.returncode == 0, r.stderr
    assert "completed; motor stopped (stop confirmed by the rig in 5 ms)" in r.stdout
    run = only_run_json(tmp_path)
    assert run["status"] == "completed" and run["stop_confirmed"] is True and run["exit_code"] == 0


def test_a_trip_whose_stop_is_unanswered_says_cut_power(tmp_path):
    """The rig goes quiet mid-hold: link lost (0.5 s), and its stop cannot be confirmed."""
    f = tmp_path / "hold.toml"
    f.write_text(HOLD)
    r = run_cli(tmp_path, "run", f, "--sim", "--speedup", "max", "--twin-preset", "none",
                "--runs-dir", tmp_path / "runs", "--fault", "mute=2:10")
    assert r.returncode == 4, r.stderr
    assert "link lost" in r.stderr and "stop NOT confirmed" in r.stderr and "motor stopped" not in r.stderr
    run = only_run_json(tmp_path)
    assert run["status"] == "aborted" and run["stop_confirmed"] is False


# ------------------------------------------------------------------ the daemon's replies
def muted_service():
    device, faults = make_device(False, [f"mute={NEVER}:1"])
    service = RigService(SimSession(device), LoopSettings(model=sim_motor_model()), threaded=False)
    return service, device, faults


def mute_now(device, faults, for_s=NEVER):
    faults.mute.append(Window(device.slices * 1e-3, for_s))


def test_a_daemon_job_whose_final_stop_is_unanswered_is_not_ok():
    """Before: `ok: true`, "motor stopped" from a stop the rig never confirmed."""
    service, device, faults = muted_service()
    first = []

    def quiet_at_the_end(sample):          # the rig goes quiet in the job's last tick
        first.append(sample.t)
        if sample.t - first[0] >= 0.985 and not faults.mute[1:]:
            mute_now(device, faults)
    service._user_on_sample = quiet_at_the_end
    reply = service.handle({"cmd": "hold", "speed_rad_s": 5.0, "duration_s": 1.0})
    assert reply["ok"] is False and reply["stop_confirmed"] is False, reply
    assert "NOT confirmed" in reply["error"] and "cut power" in reply["error"]
    assert "motor stopped" not in json.dumps(reply)
    st = service.status()
    assert st["stop_confirmed"] is False and "NOT confirmed" in st["last_stop"]


def test_clear_estop_and_arm_on_a_rig_that_does_not_answer_are_not_ok():
    """Before: clear-estop answered ok: true from a hasattr fallback for test doubles."""
    service, device, faults = muted_service()
    assert service.handle({"cmd": "hold", "speed_rad_s": 4.0, "duration_s": 0.3})["ok"]
    estop = service.handle({"cmd": "estop"})
    assert estop["ok"] and estop["confirmed"] and device.state == mav.RIG_STATE_ESTOP
    mute_now(device, faults)
    clear = service.handle({"cmd": "clear_estop"})
    assert clear["ok"] is False and clear["confirmed"] is False and "NOT confirmed" in clear["text"]
    assert service.status()["estop"] is True                # still latched on the host
    assert device.state == mav.RIG_STATE_ESTOP              # and on the rig: it never heard it
    arm = service.handle({"cmd": "arm"})
    assert arm["ok"] is False and device.state == mav.RIG_STATE_ESTOP


def test_an_unconfirmed_estop_is_resent_as_an_estop_until_the_rig_confirms_it():
    """Before: an e-stop not confirmed within 0.5 s was retried as DISARM."""
    service, device, faults = muted_service()
    assert service.handle({"cmd": "set_speed", "rad_s": 8.0})["ok"]
    for _ in range(100):
        service._tick_between_jobs()
    mute_now(device, faults, for_s=1.0)                     # a flaky cable: back in a second
    heard = []
    write = device.device.write

    def logged(data):
        heard.append(bytes(data))
        write(data)
    device.device.write = logged
    estop = service.handle({"cmd": "estop"})
    assert estop["ok"] is False and "e-stop NOT confirmed" in estop["text"]
    while service.loop._stop_pending:                       # idle ticks retry it
        service._tick_between_jobs()
        assert device.slices * 1e-3 < faults.mute[-1].at_s + 3.0, "never confirmed"
    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    cmds = [m.command for d in heard for m in parser.parse_buffer(d) or [] if m.get_type() == "RIG_COMMAND"]
    assert cmds and set(cmds) == {mav.RIG_CMD_ESTOP}, cmds
    assert device.state == mav.RIG_STATE_ESTOP
    assert "e-stop confirmed" in service.status()["last_stop"]


# ------------------------------------------------------------------ real time, through the pty
def _freeze_and_signal(r, proc, signals):
    mute_now(r.device, r.faults)
    for s in signals:
        proc.send_signal(s)
        time.sleep(0.2)
    return proc.communicate(timeout=30)


def test_sigint_while_the_rig_is_frozen_is_not_motor_stopped(rig, tmp_path):
    """Before: exit 130, "interrupted by SIGINT: motor stopped", printed while the rig was
    still frozen. The rig's own watchdog stops the motor: rigd cannot know that."""
    r = rig(False, [f"mute={NEVER}:1"])
    proc = run_port(tmp_path, r, LONG, wait=False, record=True)
    wait_driven(r, proc)
    out, err = _freeze_and_signal(r, proc, [signal.SIGINT])
    assert "Traceback" not in err
    assert proc.returncode == 4, err
    assert "interrupted by SIGINT" in err and "stop NOT confirmed: the rig does not answer; cut power" in err
    assert "motor stopped" not in out + err
    run = only_run_json(tmp_path)
    assert run["status"] == "interrupted" and run["stop_confirmed"] is False and run["exit_code"] == 4
    assert r.samples[-1][3] == 0.0                          # the firmware's watchdog did stop it


def test_a_double_sigint_while_the_rig_is_frozen_says_the_estop_is_not_confirmed(rig, tmp_path):
    r = rig(False, [f"mute={NEVER}:1"])
    proc = run_port(tmp_path, r, LONG, wait=False, record=True)
    wait_driven(r, proc)
    out, err = _freeze_and_signal(r, proc, [signal.SIGINT, signal.SIGINT])
    assert proc.returncode == 4, err
    assert "e-stop NOT confirmed" in err and "motor stopped" not in out + err
    assert only_run_json(tmp_path)["stop_confirmed"] is False
    from rigd.service.estop_latch import HostEstopLatch
    assert HostEstopLatch.for_port(str(r.link)).latched     # kept on the host for the next run


def test_sigint_on_a_rig_that_answers_is_motor_stopped_with_its_figure(rig, tmp_path):
    r = rig(False)
    proc = run_port(tmp_path, r, LONG, wait=False, record=True)
    wait_driven(r, proc)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "interrupted by SIGINT; motor stopped (stop confirmed by the rig in" in err
    run = only_run_json(tmp_path)
    assert run["status"] == "interrupted" and run["stop_confirmed"] is True and run["exit_code"] == 130


# ------------------------------------------------------------------ issue 21.2: the e-stop outlives a restart
def _serve(tmp_path, port, sock, env):
    proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "serve", "--port", port, "--no-record",
                             "--socket", sock, "--model", model_file(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT, env=env)
    deadline = time.monotonic() + 60
    while not sock.exists() or proc.poll() is not None:
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1]
        time.sleep(0.05)
    return proc


def env_for(tmp_path) -> dict:
    """The environment of a test's own daemon: its e-stop latch in the test's folder, which
    is owner-only (the control socket's folder must be)."""
    import os
    tmp_path.chmod(0o700)
    return {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}


def _client(sock, env, *args):
    return subprocess.run([sys.executable, "-m", "rigd.cli", *map(str, args), "--socket", sock],
                          capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)


def test_an_estop_outlives_a_daemon_restart_and_an_mcu_reset(rig, tmp_path):
    """Before: `rigd estop`, SIGTERM, the MCU resets (as an Arduino does when its port is
    opened), a new `rigd serve`: the next hold armed itself and ran the motor to 8 rad/s."""
    env = env_for(tmp_path)
    sock = tmp_path / "rigd.sock"
    r = rig(False)
    first = _serve(tmp_path, r.link, sock, env)
    try:
        assert _client(sock, env, "estop").returncode == 0
        assert r.device.state == mav.RIG_STATE_ESTOP
    finally:
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=30)
    r.device.reset()                                        # the rig forgets its own latch
    assert r.device.state != mav.RIG_STATE_ESTOP
    second = _serve(tmp_path, r.link, sock, env)
    try:
        deadline = time.monotonic() + 10                    # re-asserted before anything else
        while r.device.state != mav.RIG_STATE_ESTOP:
            assert time.monotonic() < deadline, "the latch was not re-asserted on the rig"
            time.sleep(0.02)
        hold = _client(sock, env, "call", "hold", "speed_rad_s=8", "duration_s=2")
        assert hold.returncode != 0 and "e-stop latched" in hold.stderr, hold.stderr
        assert max(w for _, _, w, _ in r.samples) < 0.05    # the motor never turned
        assert _client(sock, env, "arm").returncode != 0    # clear-estop first
        assert _client(sock, env, "clear-estop").returncode == 0
        assert _client(sock, env, "arm").returncode == 0
        assert _client(sock, env, "call", "hold", "speed_rad_s=6", "duration_s=1").returncode == 0
    finally:
        second.send_signal(signal.SIGTERM)
        out, err = second.communicate(timeout=30)
    assert "re-asserted on the rig: e-stop confirmed by the rig" in err, err
    assert not any((tmp_path / "state").rglob("*.json"))  # cleared: the next daemon starts free


def test_rigd_run_port_refuses_a_latched_rig_until_clear_estop_port(rig, tmp_path, monkeypatch):
    from rigd.service.estop_latch import HostEstopLatch
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))   # run_port's children inherit it
    r = rig(False)
    assert HostEstopLatch.for_port(str(r.link)).set("a test's e-stop") is None
    p = run_port(tmp_path, r, HOLD)
    assert p.returncode == 2 and "e-stop latched on the host" in p.stderr and "Traceback" not in p.stderr
    assert max(w for _, _, w, _ in r.samples) < 0.05
    c = subprocess.run([sys.executable, "-m", "rigd.cli", "clear-estop", "--port", str(r.link)],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert c.returncode == 0 and "latch cleared" in c.stdout, c.stderr
    p = run_port(tmp_path, r, HOLD)
    assert p.returncode == 0, p.stderr


def test_a_daemon_job_on_a_rig_that_goes_quiet_trips_link_lost_for_real(rig, tmp_path):
    """A real link loss (the rig goes quiet for 3 s mid-hold), not a monkeypatched segment:
    the job answers "link lost" with the stop NOT confirmed (nothing answers); once the rig is
    back the pending stop is confirmed, and nothing moves until an explicit arm."""
    env = env_for(tmp_path)
    sock = tmp_path / "rigd.sock"
    r = rig(False, [f"mute={NEVER}:1"])
    daemon = _serve(tmp_path, r.link, sock, env)
    try:
        job = subprocess.Popen([sys.executable, "-m", "rigd.cli", "call", "hold", "speed_rad_s=10",
                                "duration_s=30", "--json", "--socket", sock], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
        wait_driven(r, job, 2.0)
        mute_now(r.device, r.faults, for_s=3.0)           # the trip's stop and one retry: 1.5 s
        out, _ = job.communicate(timeout=60)
        reply = json.loads(out)
        assert reply["ok"] is False and reply["error"].startswith("link lost: no telemetry for"), reply
        assert reply["stop_confirmed"] is False and "cut power" in reply["error"], reply
        deadline = time.monotonic() + 20                    # the rig answers again
        while True:
            st = json.loads(_client(sock, env, "status", "--json").stdout)
            if st["stop_confirmed"]:
                break
            assert time.monotonic() < deadline, st
            time.sleep(0.2)
        assert st["tripped"].startswith("link lost") and not st["armed"]
        assert "confirmed by the rig after it answered again" in st["last_stop"]
        assert r.device.state != mav.RIG_STATE_ARMED and r.samples[-1][3] == 0.0
        assert _client(sock, env, "call", "hold", "speed_rad_s=5", "duration_s=1").returncode != 0
        assert _client(sock, env, "arm").returncode == 0
        assert _client(sock, env, "call", "hold", "speed_rad_s=5", "duration_s=1").returncode == 0
    finally:
        daemon.send_signal(signal.SIGTERM)
        daemon.communicate(timeout=30)


def test_each_estop_the_loop_calls_confirmed_under_a_lossy_link_is_latched_on_the_rig(rig, tmp_path):
    """The loop's verdict checked against the rig itself (the lossy-link timing test counts
    only the verdict): 3 % of the bytes garbled both ways, 20 e-stops while driven."""
    from rigd.config import LinkConfig
    from rigd.control.loop import ControlLoop
    from rigd.service.runner import PortSession
    from test_realtime_run import MODEL, arm_drive_and_estop
    r = rig(False, ["garbage=0.03"])
    session = PortSession(str(r.link), LinkConfig(port=str(r.link)))
    loop = ControlLoop(session, LoopSettings(model=MODEL))
    verdicts = []
    try:
        for _ in range(20):
            conf = arm_drive_and_estop(loop)
            verdicts.append((conf.confirmed, r.device.state))
            loop.clear_estop()
    finally:
        session.close()
    confirmed = [state for ok, state in verdicts if ok]
    assert len(confirmed) >= 18, verdicts
    assert all(state == mav.RIG_STATE_ESTOP for state in confirmed), verdicts
