"""The complete command line (issue 13, item 3), from the outside: the CLI as a subprocess
against `rigd serve --sim` (virtual rig at 20x, no recording) and against short --sim runs."""
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from net_support import free_port

ROOT = Path(__file__).resolve().parents[1]
HOLD = 'name = "short"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 6\nduration_s = {d}\n'
PAUSED = ('name = "paused"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 5\nduration_s = 0.5\n'
          '[[segment]]\nkind = "pause"\ntext = "swap the drogue"\n'
          '[[segment]]\nkind = "hold"\nspeed_rad_s = 6\nduration_s = 0.5\n')


def rigd(*args, timeout=60, env=None, check=None, cwd=None):
    r = subprocess.run([sys.executable, "-m", "rigd.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, env=env, cwd=cwd)
    if check is not None:
        assert r.returncode == check, (r.returncode, r.stdout, r.stderr)
    return r


def one_line_error(r, needle: str, code: int = 2) -> str:
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr                       # one line, never a traceback
    assert "Traceback" not in r.stderr and needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = tmp_path_factory.mktemp("daemon")
    os.chmod(d, 0o700)
    sock = d / "rigd.sock"
    proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "serve", "--sim", "--speedup", "20", "--no-record",
                             "--socket", sock, "--set", "control.max_speed_rad_s=20"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not sock.exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.poll() else "slow"
        time.sleep(0.1)
    yield sock, d
    proc.send_signal(signal.SIGTERM)
    proc.wait(20)


def test_run_schedule_with_socket_submits_to_that_daemon(daemon):
    sock, d = daemon
    sched = d / "short.toml"
    sched.write_text(HOLD.format(d=1))
    r = rigd("run", sched, "--socket", sock, check=0)
    assert "completed on the daemon" in r.stderr
    r = rigd("run", sched, "--socket", sock, "--json", check=0)
    reply = json.loads(r.stdout)
    assert reply["ok"] and reply["segments"][0]["setpoint_rad_s"] == 6
    one_line_error(rigd("run", sched, "--socket", d / "none.sock"), "no rigd daemon there")


def test_resume_goes_on_past_a_pause_and_says_so_when_nothing_waits(daemon):
    sock, d = daemon
    one_line_error(rigd("resume", "--socket", sock), "nothing is paused", code=1)
    sched = d / "paused.toml"
    sched.write_text(PAUSED)
    run = subprocess.Popen([sys.executable, "-m", "rigd.cli", "run", sched, "--socket", sock, "--json"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not json.loads(rigd("status", "--socket", sock, "--json").stdout).get("paused"):
            assert run.poll() is None and time.monotonic() < deadline, run.communicate()
            time.sleep(0.1)
        assert "PAUSED" in rigd("status", "--socket", sock, check=0).stdout
        r = rigd("resume", "--socket", sock, check=0)
        assert "resumed" in r.stdout and r.stdout.count("\n") == 1
        out, err = run.communicate(timeout=30)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 0, err
    assert json.loads(out)["ok"]
    assert json.loads(rigd("resume", "--socket", sock, "--json").stdout)["ok"] is False


def test_status_is_for_people_and_json_for_machines(daemon):
    sock, _ = daemon
    r = rigd("status", "--socket", sock, check=0)
    text = r.stdout
    for needle in ("rig:", "connected", "speed:", "rad/s", "rpm", "setpoint", "duty", "safety:", "job:",
                   "twin:", "link:"):
        assert needle in text, (needle, text)
    assert not text.lstrip().startswith("{") and '"rig_state": 0' not in text
    st = json.loads(rigd("status", "--socket", sock, "--json", check=0).stdout)
    assert isinstance(st["rig_state"], str) and st["ok"]


def test_set_speed_holds_until_stop_and_every_command_says_what_it_did(daemon):
    sock, _ = daemon
    r = rigd("set-speed", "60", "--rpm", "--socket", sock, check=0)
    assert re.search(r"holding 6\.283 rad/s \(60\.0 rpm\)", r.stdout), r.stdout
    time.sleep(0.5)
    st = json.loads(rigd("status", "--socket", sock, "--json", check=0).stdout)
    assert st["armed"] and st["setpoint_rad_s"] == pytest.approx(6.2832, rel=1e-3)
    assert "HOLDING 6.283 rad/s" in rigd("status", "--socket", sock, check=0).stdout
    r = rigd("stop", "--socket", sock, check=0)
    assert r.stdout.count("\n") == 1 and "stop" in r.stdout and "confirmed" in r.stdout
    st = json.loads(rigd("status", "--socket", sock, "--json", check=0).stdout)
    assert not st["armed"]
    r = rigd("set-speed", "5", "--duration", "1", "--socket", sock, check=0)
    assert r.stdout.startswith("held 5.000 rad/s") and r.stdout.count("\n") == 1, r.stdout
    st = json.loads(rigd("status", "--socket", sock, "--json", check=0).stdout)
    assert not st["armed"] or not st.get("holding_rad_s")          # --duration ends stopped
    one_line_error(rigd("set-speed", "500", "--socket", sock), "set_speed", code=1)
    reply = json.loads(rigd("set-speed", "3", "--socket", sock, "--json", check=0).stdout)
    assert reply["ok"] and reply["setpoint_rad_s"] == 3
    rigd("stop", "--socket", sock, check=0)
    at_rest(sock)


def at_rest(sock, timeout=30):
    """Wait for the arm to stop turning (a stopped motor coasts; the next test arms afresh)."""
    deadline = time.monotonic() + timeout
    while abs(json.loads(rigd("status", "--socket", sock, "--json").stdout)["true_speed_rad_s"] or 0) > 0.05:
        assert time.monotonic() < deadline, "the arm never came to rest"
        time.sleep(0.5)


def test_estop_clear_arm_and_json_replies(daemon):
    sock, _ = daemon
    for cmd, needle in (("estop", "e-stop"), ("clear-estop", "clear"), ("arm", "arm"), ("stop", "stop")):
        r = rigd(cmd, "--socket", sock, check=0)
        assert needle in r.stdout.lower() and r.stdout.count("\n") == 1, (cmd, r.stdout)
    for cmd in ("arm", "stop"):                                # --json: the daemon's whole reply
        reply = json.loads(rigd(cmd, "--socket", sock, "--json", check=0).stdout)
        assert reply["ok"] is True and "text" in reply


@pytest.fixture(scope="module")
def a_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    sched = d / "short.toml"
    sched.write_text(HOLD.format(d=2))
    rigd("run", sched, "--sim", "--runs-dir", d / "runs", "--twin-preset", "none", "--serve-port", free_port(),
         check=0, timeout=120)
    return d


def test_runs_lists_the_run_folders(a_run):
    r = rigd("runs", "--runs-dir", a_run / "runs", check=0)
    assert "short" in r.stdout and "completed" in r.stdout and "sim (virtual rig)" in r.stdout
    assert r.stdout.splitlines()[0].split()[:6] == ["FOLDER", "NAME", "START", "TARGET", "STATUS", "DURATION"]
    runs = json.loads(rigd("runs", "--runs-dir", a_run / "runs", "--json", check=0).stdout)["runs"]
    assert len(runs) == 1 and runs[0]["status"] == "completed" and runs[0]["name"] == "short"
    assert runs[0]["duration_s"] is not None and Path(runs[0]["path"]).is_dir()
    one_line_error(rigd("runs", "--runs-dir", a_run / "nowhere"), "no such directory")


def test_export_csv_dash_writes_to_stdout(a_run, tmp_path):
    folder = next((a_run / "runs").iterdir())
    r = rigd("export", folder, "--csv", "-", cwd=tmp_path, check=0)
    assert r.stdout.startswith("time_s,") and len(r.stdout.splitlines()) > 100
    assert not (tmp_path / "-").exists()


def test_errors_are_one_line_naming_what_to_do(tmp_path):
    sched = tmp_path / "short.toml"
    sched.write_text(HOLD.format(d=1))
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        one_line_error(rigd("run", sched, "--sim", "--runs-dir", tmp_path, "--serve-port", port), "port in use")
        one_line_error(rigd("serve", "--sim", "--runs-dir", tmp_path, "--serve-port", port,
                            "--socket", tmp_path / "s.sock"), "--serve-port")
    assert not any(tmp_path.glob("*/run.json"))                # refused before anything opened
    line = one_line_error(rigd("link", "monitor", "--port", "/dev/ttyNOPE", "--seconds", "1"), "no such port",
                          code=1)
    assert "ports here" in line or "no serial ports here" in line
    one_line_error(rigd("serve", "--sim", "--speedup", "max", "--socket", tmp_path / "s.sock",
                        "--serve-port", free_port()), "--speedup max")
    line = one_line_error(rigd("run", sched, "--sim", "--no-record", "--set", "control.kpp=0.1"), "did you mean")
    assert "control.kp'" in line
    cfg = tmp_path / "rig.toml"
    cfg.write_text("[control]\nmax_sped_rad_s = 20\n")
    line = one_line_error(rigd("run", sched, "--sim", "--no-record", "--config", cfg), "did you mean")
    assert "max_speed_rad_s" in line


def test_serve_viewer_without_rerun_is_one_line(tmp_path):
    """No `rerun` on PATH and no rerun-sdk viewer binary: refused before the rig opens."""
    env = {**os.environ, "PATH": "/usr/bin:/bin"}
    code = ("import sys; sys.modules['rerun_cli'] = None; from rigd.cli import main; "
            f"sys.exit(main(['serve', '--sim', '--viewer', '--runs-dir', {str(tmp_path)!r}, "
            f"'--socket', {str(tmp_path / 's.sock')!r}, '--serve-port', '{free_port()}']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    one_line_error(r, "--viewer: no Rerun viewer")
    assert not any(tmp_path.glob("*/run.json"))


def test_a_speedup_not_reached_is_reported_and_one_reached_is_not(tmp_path):
    sched = tmp_path / "hold.toml"
    sched.write_text(HOLD.format(d=30))
    r = rigd("run", sched, "--sim", "--no-record", "--speedup", "1000000", check=0, timeout=120)
    assert re.search(r"warning: --speedup 1e\+06 asked, [\d.]+x reached", r.stderr), r.stderr
    sched.write_text(HOLD.format(d=6))
    r = rigd("run", sched, "--sim", "--no-record", "--speedup", "1.5", check=0, timeout=120)
    assert "warning" not in r.stderr, r.stderr


def test_serve_reports_a_speedup_it_did_not_reach(tmp_path):
    os.chmod(tmp_path, 0o700)
    sock = tmp_path / "rigd.sock"
    proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "serve", "--sim", "--speedup", "1000000",
                             "--no-record", "--socket", sock], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 60
    while not sock.exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    time.sleep(3.0)                               # the pace is judged after 2 s
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert "warning: --speedup 1e+06 asked" in err, err


def _paced_session(speedup):
    from rigd.service.runner import SimSession
    from rigd.sim_command import make_device
    device, _ = make_device(False, [])
    return SimSession(device, speedup)


def test_a_speedup_not_reached_is_judged_on_the_device_clock_not_on_wall_time():
    """A fast machine runs a 3 s session in well under the 2 s of wall time the old check
    waited for before judging, and said nothing of a 1e6x it never reached."""
    from rigd.service.pace import shortfall
    session = _paced_session(1e6)
    for _ in range(300):                          # 3 s of device time, as fast as the CPU goes
        session.advance(0.01)
    line = shortfall(session, 1e6)
    assert line is not None and "--speedup 1e+06 asked" in line, line
    session = _paced_session(5.0)                 # reached, even on a loaded machine: it sleeps
    for _ in range(300):
        session.advance(0.01)
    assert session.caught_up is not None
    assert shortfall(session, 5.0) is None
