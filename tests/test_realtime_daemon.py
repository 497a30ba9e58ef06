"""`rigd serve --port PTY` as a subprocess against `rigd sim --realtime --link PTY` (another
subprocess), in real time, through the pty: the path a lab uses. Each test starts its own
pair (about 2 s) and keeps its jobs short."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import net_support
from net_support import free_port
from rigd.client import Rig, RigError
from rigd.control.model import MotorModel
from rigd.link import rigd_mavlink as mav
from sim.plant import MotorParams

RIGD = [sys.executable, "-m", "rigd.cli"]


def wait_for(cond, timeout, what):
    """A daemon not yet up (no socket) or not yet answering is not yet."""
    return net_support.wait_for(cond, timeout, what, ignore=(OSError, RigError))


class Bench:
    """A `rigd sim` and the `rigd serve` daemons started against it, cleaned up after."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.pty = tmp / "rig.pty"
        self.sock = tmp / "rigd.sock"
        self.model = tmp / "motor.toml"
        self.model.write_text(MotorModel.from_plant_params(MotorParams()).to_toml())
        self.procs: list[subprocess.Popen] = []
        self.t_sim = None

    def sim(self, *faults):
        args = [*RIGD, "sim", "--realtime", "--link", str(self.pty)]
        for f in faults:
            args += ["--fault", f]
        p = subprocess.Popen(args, stderr=subprocess.DEVNULL)
        self.procs.append(p)
        wait_for(self.pty.exists, 20, "the sim's pty")
        self.t_sim = time.monotonic()
        return p

    def serve(self, *extra, record=False):
        args = [*RIGD, "serve", "--port", str(self.pty), "--model", str(self.model), "--socket", str(self.sock),
                "--twin-preset", "none"]
        args += ["--runs-dir", str(self.tmp / "runs"), "--serve-port", str(free_port())] if record else ["--no-record"]
        p = subprocess.Popen([*args, *extra], stderr=open(self.tmp / f"serve{len(self.procs)}.log", "w"))
        self.procs.append(p)
        wait_for(lambda: self.sock.exists() and Rig.connect(socket=self.sock).status()["connected"], 90,
                 "the daemon's socket")
        return p

    def close(self):
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


@pytest.fixture
def bench(tmp_path):
    b = Bench(tmp_path)
    yield b
    b.close()


def test_three_client_sessions_in_a_row_then_two_at_once(bench):
    """Each `with` ends with a stop (it used to leave a preempt behind: ok, fail, fail). Two
    clients at once: the daemon serves their jobs one after the other, in arrival order."""
    bench.sim()
    bench.serve()
    for k in range(3):
        with Rig.connect(socket=bench.sock) as rig:
            assert rig.hold(5.0 + k, 0.4)["ok"]
    a, b = Rig.connect(socket=bench.sock), Rig.connect(socket=bench.sock)
    out = {}
    t = threading.Thread(target=lambda: out.__setitem__("a", a.hold(6.0, 0.8)))
    t0 = time.monotonic()
    t.start()
    time.sleep(0.1)
    out["b"] = b.hold(7.0, 0.4)                 # queued behind a's job, then run
    t.join(10)
    assert out["a"]["ok"] and out["b"]["ok"] and time.monotonic() - t0 >= 1.2
    assert out["b"]["segments"][0]["setpoint_rad_s"] == 7.0
    a.stop()
    a.close()
    b.close()


def test_unplug_mid_job_answers_link_lost_and_the_daemon_stays_up(bench):
    bench.sim("unplug=5:1")                      # sim time: the cable goes at 5 s, for 1 s
    daemon = bench.serve()
    rig = Rig.connect(socket=bench.sock)
    with pytest.raises(RigError, match="link lost"):
        rig.hold(8.0, 20.0)
    assert time.monotonic() - bench.t_sim < 8.0
    assert daemon.poll() is None                  # still up
    out = rig.status()                           # still unplugged (most runs): no rate said
    assert out["connected"] or out["link"]["telemetry_hz"] == 0.0, out["link"]
    wait_for(lambda: rig.status()["connected"], 10, "the link to come back")
    st = rig.status()
    assert st["tripped"].startswith("link lost") and st["link_losses"] >= 1 and not st["armed"]
    assert isinstance(st["rig_state"], str) and st["link"]["reconnects"] >= 1
    with pytest.raises(RigError, match=r"tripped \(link lost.*re-arm with `rigd arm`"):
        rig.hold(5.0, 0.3)                       # refused until re-armed
    assert rig.arm()["ok"]
    assert rig.hold(5.0, 0.5)["ok"]
    rig.stop()
    rig.close()


def _tlog_traffic(path: Path):
    """The tlog (unbuffered) as ([(host_s, mcu_us, duty, state)] telemetry received,
    [(host_s, duty)] SET_DUTY commands sent)."""
    raw, i, telemetry, commands = path.read_bytes(), 0, [], []
    m = mav.MAVLink(None)
    m.robust_parsing = True
    while i + 10 <= len(raw):
        if raw[i + 8] != 0xFD:
            break
        host_s = int.from_bytes(raw[i:i + 8], "big") / 1e6
        n = 12 + raw[i + 9] + (13 if raw[i + 10] & 1 else 0)
        for msg in m.parse_buffer(raw[i + 8:i + 8 + n]) or []:
            if msg.get_type() == "RIG_TELEMETRY":
                telemetry.append((host_s, msg.time_us, msg.duty, msg.state))
            elif msg.get_type() == "RIG_COMMAND" and msg.command == mav.RIG_CMD_SET_DUTY:
                commands.append((host_s, msg.duty))
        i += 8 + n
    assert telemetry and commands
    return telemetry, commands


def _last_drive_mcu_us(telemetry, commands) -> int:
    """MCU time of the daemon's last SET_DUTY that drove the motor (duty > 0), as the MCU time of
    the last telemetry the daemon had received when it sent it: the command reached the rig no
    earlier, so a stop counted from here is, if anything, counted long."""
    host = max(h for h, duty in commands if duty > 0)
    return max(mcu for h, mcu, *_ in telemetry if h <= host)


def _pty_backlog(pty: Path):
    """What the rig sent after the daemon died: (time_us, duty, state) per telemetry frame."""
    fd = os.open(os.path.realpath(pty), os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
    data = bytearray()
    try:
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            try:
                chunk = os.read(fd, 65536)
                if chunk:
                    data += chunk
                    continue
            except BlockingIOError:
                pass
            time.sleep(0.02)
    finally:
        os.close(fd)
    m = mav.MAVLink(None)
    m.robust_parsing = True
    return [(t.time_us, t.duty, t.state) for t in m.parse_buffer(bytes(data)) or []
            if t.get_type() == "RIG_TELEMETRY"]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")   # expected of a killed daemon
def test_kill_9_mid_job_the_firmware_stops_the_motor_and_the_next_start_recovers(bench):
    from rerun.chunk import RrdReader
    bench.sim()
    first = bench.serve(record=True)
    rig = Rig.connect(socket=bench.sock)
    threading.Thread(target=lambda: pytest.raises((ConnectionError, OSError, RigError), rig.hold, 9.0, 30.0),
                     daemon=True).start()
    wait_for(lambda: Rig.connect(socket=bench.sock).status()["measured_rad_s"] > 8.5, 10, "the hold")
    os.kill(first.pid, signal.SIGKILL)
    first.wait()
    time.sleep(0.6)                                # the watchdog's 250 ms and its ramp, then some
    folder = next((bench.tmp / "runs").iterdir())
    telemetry, commands = _tlog_traffic(folder / "link.tlog")
    # from the daemon's last driving command, not its last telemetry read: the watchdog counts
    # from commands, and once on CI (2 cores) the failsafe had tripped before the daemon's last
    # read telemetry (its commands had stopped >= 250 ms before its reader did)
    t_last_cmd = _last_drive_mcu_us(telemetry, commands)
    frames = sorted({f[1:] for f in telemetry} | set(_pty_backlog(bench.pty)))
    stopped, _, state = next(f for f in frames if f[0] > t_last_cmd and f[1] == 0)
    assert state == mav.RIG_STATE_FAILSAFE
    print(f"duty 0 after {(stopped - t_last_cmd) / 1e3:.0f} ms of MCU time since the last driving command "
          f"(the last telemetry read {(telemetry[-1][1] - t_last_cmd) / 1e3:.0f} ms after it; the longest "
          f"gap between commands {max(b[0] - a[0] for a, b in zip(commands, commands[1:])) * 1e3:.0f} ms)")
    assert (stopped - t_last_cmd) / 1e3 <= 350                   # the firmware's own command watchdog
    assert json.loads((folder / "run.json").read_text())["status"] == "running"
    speeds = []
    for chunk in RrdReader(str(folder / "run.rrd")).stream():   # no footer: still readable
        if chunk.entity_path == "/rig/speed_rad_s":
            speeds += chunk.to_record_batch().column("Scalars:scalars").to_pylist()
    assert len(speeds) > 50 and max(s[0] for s in speeds) > 8.0
    bench.serve(record=True)                                     # the stale socket is replaced
    assert json.loads((folder / "run.json").read_text())["status"] == "interrupted"
    with Rig.connect(socket=bench.sock) as rig2:
        assert rig2.hold(5.0, 0.4)["ok"]


def test_unplug_and_replug_with_an_mcu_reset_is_back_with_its_limits_within_3_s(bench):
    """Issue 22 item 5: the cable out for 1 s at sim time 5 s, the MCU reset as it comes back
    (USB DTR): the daemon is connected, has pushed and read back the rig's safety limits and
    is disarmed within 3 s of the replug, before anyone arms."""
    bench.sim("unplug=5:1", "reset=6")
    bench.serve()
    rig = Rig.connect(socket=bench.sock)
    wait_for(lambda: rig.status()["limits_pushed"], 10, "the first push of the limits")
    first = rig.status()["limits_pushed_at"]
    wait_for(lambda: rig.status()["link_losses"] >= 1, 15, "the unplug")
    replug = bench.t_sim + 6.0                  # sim time is real time (rigd sim --realtime)

    def back():
        st = rig.status()
        return st["connected"] and st["limits_pushed"] and st["limits_pushed_at"] > first
    wait_for(back, 10, "connected with the limits pushed again")
    back_s = time.monotonic() - replug
    st = rig.status()
    print(f"back {back_s:.2f} s after the replug; rig {st['rig_state']}")
    assert back_s <= 3.0
    assert not st["armed"] and st["rig_state"] == "disarmed"
    rig.close()
