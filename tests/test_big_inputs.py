"""Issue 21, item 5: big inputs and slow work never stall the control tick.

Before: a 50 000-segment nested-repeat schedule handed to a daemon holding 10 rad/s stalled
its loop 1.2 s (parsed and expanded on the loop thread), and the rig's 250 ms command
watchdog tripped FAILSAFE; the daemon's 64 KB request limit made the documented 100 000
segments unreachable. Now the schedule is parsed beside the hold, on the caller's thread
(measured here: the longest gap between the loop's ticks 47-71 ms for the nested schedule,
171 ms for 50 000 explicit segments, whose validation is one call into pydantic-core), and the
request limit follows the schedule's own (rigd.schedule.model.MAX_TEXT_BYTES)."""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time

from fil_support import ROOT
from rigd.link import rigd_mavlink as mav
from rigd.schedule.model import MAX_PRIMITIVES, MAX_TEXT_BYTES
from test_end_states import _client, _serve, env_for
from test_realtime_run import rig  # noqa: F401  (the pty rig fixture)

NESTED = """name = "nested"
[[segment]]
kind = "repeat"
count = 500
[[segment.segment]]
kind = "repeat"
count = 100
[[segment.segment.segment]]
kind = "hold"
speed_rad_s = 10
duration_s = 0.05
"""


def explicit(n: int, name="explicit") -> str:
    seg = '[[segment]]\nkind = "hold"\nspeed_rad_s = 9\nduration_s = 0.05\n'
    return f'name = "{name}"\n' + seg * n


def send_run(sock, text: str) -> socket.socket:
    c = socket.socket(socket.AF_UNIX)
    c.connect(str(sock))
    c.sendall((json.dumps({"cmd": "run", "schedule": text}) + "\n").encode())
    return c


def test_a_big_schedule_handed_to_a_holding_daemon_does_not_trip_its_watchdog(rig, tmp_path):
    """Real time through the pty: the rig's watchdog (250 ms) runs on its own clock."""
    env = env_for(tmp_path)
    sock = tmp_path / "rigd.sock"
    r = rig(False)
    daemon = _serve(tmp_path, r.link, sock, env)
    try:
        assert _client(sock, env, "set-speed", "10").returncode == 0
        time.sleep(2.0)                                     # holding
        t_sent = time.monotonic()
        c = send_run(sock, NESTED)
        deadline = time.monotonic() + 60
        while True:                                         # until the run is the daemon's job
            st = json.loads(_client(sock, env, "status", "--json").stdout)
            if st["job"] == "run":
                break
            assert time.monotonic() < deadline and not st["tripped"], st
            time.sleep(0.2)
        time.sleep(1.0)
        assert _client(sock, env, "stop").returncode == 0
        c.close()
    finally:
        daemon.send_signal(signal.SIGTERM)
        out, err = daemon.communicate(timeout=30)
    assert "FAILSAFE" not in err and "trip" not in err, err
    during = [(w, d) for w, _, _, d in r.samples if w >= t_sent and r.device.state != mav.RIG_STATE_FAILSAFE]
    driven = [w for w, d in during if d > 0]
    gaps = [b - a for a, b in zip(driven, driven[1:])]
    assert driven and max(gaps) < 0.25, max(gaps)            # the duty never dropped meanwhile


def test_a_schedule_over_the_limit_is_one_line_standalone_and_to_the_daemon(tmp_path):
    f = tmp_path / "huge.toml"
    f.write_text(explicit(MAX_TEXT_BYTES // 50 + 10))
    for where in (["--sim"], ["--socket", tmp_path / "none.sock"]):
        r = subprocess.run([sys.executable, "-m", "rigd.cli", "run", f, *where], capture_output=True, text=True,
                           timeout=60, cwd=ROOT)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and f"a schedule is at most {MAX_TEXT_BYTES // 2**20} MB" in lines[0], lines


def test_the_documented_segment_limit_is_reachable_on_the_daemon(tmp_path):
    from daemon_support import served_daemon
    from rigd.control.loop import LoopSettings
    from rigd.sim_command import sim_motor_model
    text = explicit(MAX_PRIMITIVES)
    assert len(json.dumps(text)) > 64 * 1024 * 50            # far over the old 64 KB line
    tmp_path.chmod(0o700)
    with served_daemon(tmp_path, LoopSettings(model=sim_motor_model())) as (sock, service, device):
        c = send_run(sock, text)
        deadline = time.monotonic() + 120
        while service.current is None or service.current.req.cmd != "run":
            assert time.monotonic() < deadline, "the run never started"
            time.sleep(0.1)
        assert service.handle({"cmd": "stop"})["ok"]
        c.settimeout(60)
        reply = json.loads(c.makefile().readline())
        c.close()
    assert reply["status"] == "interrupted" and reply["stop_confirmed"] is True, reply


def test_a_stalled_serial_write_is_a_link_fault_not_a_hang():
    """Before: no write timeout; a port nobody drains blocked the control tick in write()."""
    import os
    import threading
    import serial
    from rigd.link.ports import WRITE_TIMEOUT_S, open_exclusive
    master, slave = os.openpty()                  # nobody reads the master: writes back up
    port = open_exclusive(os.ttyname(slave))
    outcome = []

    def flood():
        try:
            for _ in range(100_000):
                port.write(b"x" * 1024)
            outcome.append("never stalled")
        except serial.SerialTimeoutException:
            outcome.append("timed out")
    t = threading.Thread(target=flood, daemon=True)
    t.start()
    t.join(30)
    port.close()
    os.close(master)
    os.close(slave)
    assert outcome == ["timed out"], outcome or "write() blocked for 30 s"
    assert WRITE_TIMEOUT_S <= 0.5


def test_deeply_nested_toml_is_one_line_not_an_internal_error(tmp_path):
    """Probe finding: a schedule (or config) nested thousands deep raised RecursionError in
    the TOML reader: `rigd run` said "internal error ... please report it", the daemon's web
    page dropped the connection. Now one line naming the file, exit 2."""
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    for args in (["run", deep, "--dry-run"], ["twin", "steady", "--config", deep, "--omega", "3"],
                 ["run", ROOT / "examples" / "thesis-experiment.toml", "--sim", "--model", deep]):
        r = subprocess.run([sys.executable, "-m", "rigd.cli", *args], capture_output=True, text=True,
                           timeout=60, cwd=ROOT)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, r.stderr[-2000:]
        assert f"{deep}: not valid TOML: nested too deeply" in lines[0], lines

