"""Issue 21: what a probe as a careless user and a flaky cable found, each reproduced and
fixed: the daemon's clients under signals and a daemon that dies or freezes, inputs with no
size, booleans taken as numbers, an e-stopped rig, signals while connecting."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import types

from fil_support import ROOT
from test_realtime_run import model_file, rig, wait_driven  # noqa: F401  (the pty rig fixture)
from test_end_states import _client, _serve, env_for

LONG = 'name = "long"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 10\nduration_s = 60\n'
RIGD = [sys.executable, "-m", "rigd.cli"]


def test_two_quick_signals_to_a_run_handed_to_the_daemon_still_stop_it(rig, tmp_path):
    """Before: the second signal killed the client before its stop reached the daemon (3 of 26
    tries): exit 130 while the schedule went on driving the motor."""
    env, sock = env_for(tmp_path), tmp_path / "rigd.sock"
    r = rig(False)
    daemon = _serve(tmp_path, r.link, sock, env)
    try:
        f = tmp_path / "long.toml"
        f.write_text(LONG)
        job = subprocess.Popen([*RIGD, "run", f, "--socket", sock], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
        wait_driven(r, job, 1.0)
        job.send_signal(signal.SIGINT)
        time.sleep(0.05)                                    # as the stop goes out (two signals at
        job.send_signal(signal.SIGINT)                      # once are delivered as one)
        out, err = job.communicate(timeout=60)
        assert job.returncode in (130, 4), err               # never killed by the second signal
        st = json.loads(_client(sock, env, "status", "--json").stdout)
        assert st["job"] is None and not st["armed"], st     # the motor stopped, the job ended
        if "e-stop by a second signal" in err:               # it came while the stop was out
            assert st["estop"] is True
    finally:
        daemon.send_signal(signal.SIGTERM)
        daemon.communicate(timeout=30)


def _silent_daemon(path):
    """A socket that takes connections and never answers: a frozen daemon."""
    server = socket.socket(socket.AF_UNIX)
    server.bind(str(path))
    server.listen(8)
    held = []
    threading.Thread(target=lambda: [held.append(server.accept()) for _ in range(8)], daemon=True).start()
    return server


def test_a_stop_to_a_frozen_daemon_is_not_confirmed_in_bounded_time(tmp_path):
    """Before: `rigd estop` to a SIGSTOPped daemon hung for good, printing nothing."""
    from rigd.service import serve_cli
    tmp_path.chmod(0o700)
    server = _silent_daemon(tmp_path / "rigd.sock")
    args = types.SimpleNamespace(socket=str(tmp_path / "rigd.sock"), tcp=None, token_file=None)
    t0 = time.monotonic()
    reply = serve_cli._call(args, "estop", timeout=0.5)
    assert time.monotonic() - t0 < 5
    assert reply["ok"] is False and reply["stop_confirmed"] is False
    assert reply["error"] == "e-stop NOT confirmed: the daemon did not answer in time (is it frozen?); cut power"
    assert serve_cli._exit_code("estop", reply) == 4
    assert serve_cli.URGENT_WAIT_S <= 30 and serve_cli.STATUS_WAIT_S <= 10
    server.close()


def test_a_daemon_killed_mid_job_leaves_its_client_saying_cut_power(rig, tmp_path):
    """Before: "the rigd daemon closed the connection", exit 1: nothing about the motor."""
    env, sock = env_for(tmp_path), tmp_path / "rigd.sock"
    r = rig(False)
    daemon = _serve(tmp_path, r.link, sock, env)
    f = tmp_path / "long.toml"
    f.write_text(LONG)
    job = subprocess.Popen([*RIGD, "run", f, "--socket", sock], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True, cwd=ROOT, env=env)
    wait_driven(r, job, 1.0)
    daemon.kill()
    daemon.communicate(timeout=30)
    out, err = job.communicate(timeout=60)
    assert job.returncode == 4, err
    assert "stop NOT confirmed: the daemon closed the connection (did it die?); cut power" in err


def test_a_schedule_with_no_size_is_read_to_the_limit_only():
    """Before: /dev/zero as a schedule read 7.7 GB in 5 s and never ended."""
    r = subprocess.run([*RIGD, "run", "/dev/zero", "--sim", "--no-record"], capture_output=True, text=True,
                       timeout=60, cwd=ROOT)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "rigd: error: /dev/zero: more than 8 MB of TOML; a schedule is at most 8 MB (use repeat for long patterns)"]


def test_identify_checks_its_output_before_the_motor_turns(tmp_path):
    """Before: a minute of staircase, then "[Errno 2] No such file or directory", exit 1."""
    for out, why in ((tmp_path / "nodir" / "m.toml", "does not exist"), (tmp_path, "a folder")):
        t0 = time.monotonic()
        r = subprocess.run([*RIGD, "identify", "--sim", "-o", out], capture_output=True, text=True, timeout=60,
                           cwd=ROOT)
        assert r.returncode == 2 and why in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert time.monotonic() - t0 < 30                    # refused, not run


def test_true_is_not_a_number(tmp_path):
    """Before: `speed_rad_s=true` held 1 rad/s; `--set control.kp=true` ran with kp 1.0."""
    from rigd.service import protocol as P
    try:
        P.parse({"cmd": "hold", "speed_rad_s": True, "duration_s": 1})
        raise AssertionError("a bool was taken as a speed")
    except P.BadRequest as exc:
        assert "speed_rad_s" in str(exc)
    f = tmp_path / "s.toml"
    f.write_text('name = "s"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 5\nduration_s = 1\n')
    r = subprocess.run([*RIGD, "run", f, "--sim", "--no-record", "--set", "control.kp=true"], capture_output=True,
                       text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "control.kp: a number, not true/false" in r.stderr, r.stderr


def test_an_idle_estop_does_not_claim_the_rig_forgot_it():
    """Before: every idle `rigd estop` printed "the rig no longer reported the latched e-stop:
    re-asserted" from a frame older than the e-stop, and sent two more."""
    from test_end_states import muted_service
    service, device, faults = muted_service()
    assert service.handle({"cmd": "estop"})["ok"]
    for _ in range(50):
        service._tick_between_jobs()
    assert not any("re-asserted" in text for _, text in service.loop.events), list(service.loop.events)


def test_an_arm_the_rig_refuses_is_not_a_stop_of_a_driven_motor(tmp_path):
    """Before: "arm refused by the rig: e-stop latched; motor stopped (stop confirmed ...)",
    stop_confirmed true: the README's row says nothing was driven."""
    f = tmp_path / "s.toml"
    f.write_text('name = "s"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 5\nduration_s = 1\n')
    r = subprocess.run([*RIGD, "run", f, "--sim", "--twin-preset", "none", "--runs-dir", tmp_path / "runs",
                        "--fault", "estop=0:100"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 3, r.stderr
    assert "arm refused by the rig" in r.stderr and "the motor was not driven by this job" in r.stderr, r.stderr
    run = json.loads(next((tmp_path / "runs").glob("*/run.json")).read_text())
    assert run["status"] == "aborted" and run["stop_confirmed"] is None


def test_sigterm_while_connecting_closes_the_run_folder_in_one_line(tmp_path):
    """Before: exit 143 with no line, run.json "running" until the next run found it."""
    master, slave = os.openpty()                             # a port with no rig on it: it waits
    port = os.ttyname(slave)
    f = tmp_path / "s.toml"
    f.write_text('name = "s"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 5\nduration_s = 1\n')
    env = {**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")}
    p = subprocess.Popen([*RIGD, "run", f, "--port", port, "--model", model_file(tmp_path), "--twin-preset", "none",
                          "--runs-dir", tmp_path / "runs"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         cwd=ROOT, env=env)
    deadline = time.monotonic() + 60
    while not list((tmp_path / "runs").glob("*/run.json")):
        assert time.monotonic() < deadline and p.poll() is None, p.communicate()
        time.sleep(0.05)
    time.sleep(0.3)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=60)
    os.close(master)
    os.close(slave)
    assert p.returncode == 143, err
    assert "Traceback" not in err and err.strip().splitlines()[-1] == "rigd: interrupted", err
    run = json.loads(next((tmp_path / "runs").glob("*/run.json")).read_text())
    assert run["status"] == "interrupted" and run["ended"].startswith("not started: interrupted while connecting")
