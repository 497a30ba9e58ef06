"""The TCP door (issue 21, item 7) and `rigd serve`'s SIGHUP (item 8): unauthenticated
clients cannot lock the owner out, the login deadline counts from accept, a bad guess never
delays a correct token, a second daemon is refused before it touches a file, and a closed
terminal stops the motor. Bounds are generous for a loaded 2-core machine; what is asserted is
the property (answered / dropped / unchanged), never a share of wall time."""
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from net_support import free_port, wait_for
from rigd.service import servers
from rigd.service.servers import Client, SocketSecurityError, TcpControlServer, UnixControlServer

TOKEN = "t" * 32
RIGD = [sys.executable, "-m", "rigd.cli"]


class FakeService:
    """Answers every request ok: the listener is what is under test."""

    def handle(self, obj, alive=None, on_progress=None):
        return {"ok": True, "echo": obj.get("cmd") if isinstance(obj, dict) else None}


@contextmanager
def listening(server):
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield server
    finally:
        server.shutdown()
        server.server_close()


class Squatters:
    """`n` loopback connections that never authenticate: each sends a byte every `every_s`
    (so no single read ever times out) and, dropped, connects again after `pause_s`."""

    def __init__(self, port: int, n: int, every_s: float, pause_s: float = 0.05, reconnect: bool = True):
        self.port, self.every_s, self.pause_s, self.reconnect = port, every_s, pause_s, reconnect
        self.done = threading.Event()
        self.lives: list[float] = []            # seconds from connect to being dropped
        self.connects = 0
        self._lock = threading.Lock()
        self.threads = [threading.Thread(target=self._squat, daemon=True) for _ in range(n)]
        for t in self.threads:
            t.start()

    def _squat(self):
        while not self.done.is_set():
            try:
                s = socket.create_connection(("127.0.0.1", self.port), timeout=self.every_s)
            except OSError:
                time.sleep(self.pause_s)
                continue
            t0 = time.monotonic()
            with self._lock:
                self.connects += 1
            try:
                while not self.done.is_set():
                    try:
                        if not s.recv(4096):            # dropped by the daemon
                            break
                    except socket.timeout:
                        s.sendall(b" ")                 # a byte, never a newline
            except OSError:
                pass
            finally:
                s.close()
            if not self.done.is_set():
                with self._lock:
                    self.lives.append(time.monotonic() - t0)
            if not self.reconnect:
                return
            time.sleep(self.pause_s)

    def stop(self):
        self.done.set()
        for t in self.threads:
            t.join(10)


def test_forty_squatters_cannot_lock_out_the_owners_stop_and_status(tmp_path, monkeypatch):
    """Reproduced: 40 such connections held all 32 slots and the owner was refused "too many
    connections" (the login deadline was per read). Here the deadline is 1 s and they send a
    byte every 0.3 s and reconnect when dropped."""
    monkeypatch.setattr(servers, "AUTH_TIMEOUT_S", 1.0)
    service = FakeService()
    d = tmp_path / "d"
    d.mkdir(mode=0o700)
    with listening(TcpControlServer(0, service, token=TOKEN, backoff_s=0.05)) as tcp, \
            listening(UnixControlServer(d / "rigd.sock", service)):
        port = tcp.server_address[1]
        squat = Squatters(port, 40, every_s=0.3)
        try:
            wait_for(lambda: squat.connects >= 40, 30, "40 squatters connected")
            time.sleep(0.5)                             # they are in (and trickling) before the owner tries
            took = []
            for _ in range(6):                          # across several of their login deadlines
                t0 = time.monotonic()
                owner = Client(tcp=port, token=TOKEN, timeout=10)
                try:
                    assert owner.call("status")["ok"]
                    assert owner.call("stop")["ok"]
                finally:
                    owner.close()
                took.append(time.monotonic() - t0)
                assert Client(d / "rigd.sock", timeout=10).call("estop")["ok"]   # the Unix socket too
                time.sleep(0.4)
        finally:
            squat.stop()
    print(f"owner login+status+stop with 40 squatters: {max(took) * 1e3:.0f} ms at most; "
          f"squatter connections made: {squat.connects}")


def test_an_unauthenticated_connection_is_dropped_at_its_deadline_counted_from_accept(monkeypatch):
    """A byte every 0.2 s used to keep a 1 s per-read deadline alive for ever."""
    monkeypatch.setattr(servers, "AUTH_TIMEOUT_S", 1.0)
    with listening(TcpControlServer(0, FakeService(), token=TOKEN, backoff_s=0.05)) as tcp:
        squat = Squatters(tcp.server_address[1], 3, every_s=0.2, reconnect=False)
        try:
            wait_for(lambda: len(squat.lives) == 3, 1.0 + 10, "the squatters to be dropped")
        finally:
            squat.stop()
    print(f"dropped after {', '.join(f'{t:.2f}' for t in sorted(squat.lives))} s (deadline 1 s)")
    assert all(t >= 0.9 for t in squat.lives)          # never before the deadline


def test_a_correct_token_is_never_delayed_by_bad_guesses():
    """The old backoff was one lock per peer address (127.0.0.1 for every client): the owner's
    valid token waited behind an attacker's sleeps."""
    with listening(TcpControlServer(0, FakeService(), token=TOKEN, backoff_s=3.0)) as tcp:
        port = tcp.server_address[1]
        done = threading.Event()
        guesses = []

        def guess():
            while not done.is_set():
                try:
                    Client(tcp=port, token="guess-guess-guess", timeout=60)
                except (SocketSecurityError, OSError):
                    guesses.append(time.monotonic())
        attackers = [threading.Thread(target=guess, daemon=True) for _ in range(3)]
        for t in attackers:
            t.start()
        time.sleep(0.5)                                 # their guesses are being answered slowly
        took = []
        try:
            for _ in range(4):
                t0 = time.monotonic()
                owner = Client(tcp=port, token=TOKEN, timeout=8)
                took.append(time.monotonic() - t0)
                assert owner.call("stop")["ok"]
                owner.close()
                time.sleep(0.3)
        finally:
            done.set()
    print(f"owner logins beside 3 guessers: {', '.join(f'{t * 1e3:.0f}' for t in took)} ms")
    assert max(took) < 2.0                              # a bad guess waits >= 3 s


def test_a_full_pool_still_answers_stop_estop_and_status(tmp_path):
    """32 of the owner's connections held open: a 33rd still gets stop, e-stop or status
    answered (then closed); anything else is refused "too many connections"."""
    d = tmp_path / "d"
    d.mkdir(mode=0o700)
    with listening(UnixControlServer(d / "rigd.sock", FakeService())), \
            listening(TcpControlServer(0, FakeService(), token=TOKEN, backoff_s=0.05)) as tcp:
        for connect in (lambda: Client(d / "rigd.sock", timeout=10),
                        lambda: Client(tcp=tcp.server_address[1], token=TOKEN, timeout=10)):
            held = [connect() for _ in range(servers.MAX_CONNECTIONS)]
            try:
                for c in held:
                    assert c.call("status")["ok"]      # all 32 in and served
                for cmd in ("stop", "estop", "status"):
                    extra = connect()
                    assert extra.call(cmd) == {"ok": True, "echo": cmd}
                    extra.close()
                extra = connect()
                reply = extra.call("hold", speed_rad_s=5.0, duration_s=1.0)
                extra.close()
                assert not reply["ok"] and "too many connections" in reply["error"]
            finally:
                for c in held:
                    c.close()


# ---------------------------------------------------------------- with a real daemon
def test_the_owner_stops_a_held_motor_over_tcp_while_forty_squat(tmp_path, monkeypatch):
    """The reproduction on the daemon: the motor holds 10 rad/s on the virtual rig, 40
    squatters trickle; the owner's status and stop over TCP are answered and the rig confirms
    the stop."""
    from daemon_support import served_daemon

    from rigd.control.loop import LoopSettings
    from rigd.control.model import MotorModel
    from rigd.link import rigd_mavlink as mav
    from sim.plant import MotorParams
    monkeypatch.setattr(servers, "AUTH_TIMEOUT_S", 1.0)
    settings = LoopSettings(model=MotorModel.from_plant_params(MotorParams()))
    with served_daemon(tmp_path, settings) as (path, service, device):
        with listening(TcpControlServer(0, service, token=TOKEN)) as tcp:
            port = tcp.server_address[1]
            assert Client(path, timeout=30).call("set_speed", rad_s=10.0)["ok"]
            wait_for(lambda: (Client(path, timeout=30).call("status").get("measured_rad_s") or 0) > 9.0, 60,
                     "the motor at 10 rad/s")
            squat = Squatters(port, 40, every_s=0.3)
            try:
                wait_for(lambda: squat.connects >= 40, 30, "40 squatters connected")
                time.sleep(1.5)                         # past their first login deadline
                t0 = time.monotonic()
                owner = Client(tcp=port, token=TOKEN, timeout=30)
                st = owner.call("status")
                assert st["ok"] and st["armed"] and st["measured_rad_s"] > 9.0
                stop = owner.call("stop")
                assert stop["ok"] and stop["confirmed"], stop
                took = time.monotonic() - t0
                after = owner.call("status")
                owner.close()
            finally:
                squat.stop()
            assert not after["armed"]
            wait_for(lambda: device.duty == 0, 30, "the rig's duty at 0")
            assert device.state != mav.RIG_STATE_ARMED
    print(f"at 10 rad/s beside 40 squatters ({squat.connects} connections): the owner's login, status and "
          f"stop took {took * 1e3:.0f} ms; {stop['text']}")


def _tree(root: Path, token: Path) -> tuple:
    """Every path under root, the token file's (inode, mtime_ns, content) and each run's
    status (the first daemon's own live files grow: only a second daemon's marks count)."""
    paths = sorted(str(p.relative_to(root)) for p in root.rglob("*"))
    st = token.stat()
    runs = {str(p.parent.name): json.loads(p.read_text()).get("status") for p in root.rglob("run.json")}
    return paths, (st.st_ino, st.st_mtime_ns, token.read_text()), runs


def test_a_second_daemon_is_refused_before_it_touches_a_file(tmp_path):
    """Reproduced: a second `rigd serve --tcp` on the same port, refused, had first rewritten
    the running daemon's rigd.token (the owner then got "bad or missing token") and made a run
    folder. Three second daemons for real: same socket and port, same port only, same socket
    only; after each the first's token, run folder and state are unchanged and the owner works
    over TCP and the socket."""
    d = tmp_path / "d"
    d.mkdir(mode=0o700)
    runs = tmp_path / "runs"
    port = free_port()
    base = [*RIGD, "serve", "--sim", "--twin-preset", "none", "--runs-dir", str(runs)]
    first = subprocess.Popen([*base, "--socket", str(d / "rigd.sock"), "--tcp", str(port),
                              "--serve-port", str(free_port())],
                             stdout=subprocess.DEVNULL, stderr=open(tmp_path / "first.log", "w"))
    try:
        def up():
            try:
                return Client(d / "rigd.sock", timeout=5).call("status")["ok"]
            except OSError:
                return False
        wait_for(up, 60, "the first daemon")
        token = (d / "rigd.token").read_text().strip()
        other = tmp_path / "other"
        other.mkdir(mode=0o700)
        before = _tree(tmp_path, d / "rigd.token")
        for what, sock, tcp in (("same socket and port", d / "rigd.sock", port),
                                ("same port", other / "rigd.sock", port),
                                ("same socket", d / "rigd.sock", free_port())):
            t0 = time.monotonic()
            r = subprocess.run([*base, "--socket", str(sock), "--tcp", str(tcp), "--serve-port", str(free_port())],
                               capture_output=True, text=True, timeout=60)
            print(f"{what}: refused in {time.monotonic() - t0:.2f} s: {r.stderr.strip()}")
            assert _tree(tmp_path, d / "rigd.token") == before, what    # nothing written, made or removed
            assert r.returncode == 2, (what, r.stderr)
            assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, (what, r.stderr)
            assert ("in use" if tcp == port else "already serving") in r.stderr, r.stderr
            assert not (other / "rigd.sock").exists() and not (other / "rigd.token").exists()
            assert first.poll() is None
            owner = Client(tcp=port, token=token, timeout=30)
            assert owner.call("status")["ok"], what
            owner.close()
            assert up()
        out = subprocess.run([*RIGD, "status", "--tcp", str(port), "--token-file", str(d / "rigd.token")],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
    finally:
        first.terminate()
        first.wait(30)


# ---------------------------------------------------------------- SIGHUP (through the pty)
def test_sighup_stops_the_motor_and_finalises_the_run(tmp_path):
    """Reproduced: `rigd serve` had no SIGHUP handler, so a closed terminal killed it with no
    host stop (the firmware's watchdog stopped the motor) and run.json stayed "running". Now:
    the rig's own telemetry, in the daemon's link log, shows it disarmed with duty 0 before the
    daemon exits 129, and run.json is finalised."""
    from test_realtime_daemon import Bench, _tlog_traffic

    from rigd.client import Rig
    from rigd.link import rigd_mavlink as mav
    bench = Bench(tmp_path)
    try:
        bench.sim()
        daemon = bench.serve(record=True)
        rig = Rig.connect(socket=bench.sock)
        assert rig.set_speed(9.0)["ok"]
        wait_for(lambda: (Rig.connect(socket=bench.sock).status().get("measured_rad_s") or 0) > 8.5, 20,
                 "the motor at 9 rad/s")
        os.kill(daemon.pid, signal.SIGHUP)
        rc = daemon.wait(60)
        folder = next((tmp_path / "runs").iterdir())
        meta = json.loads((folder / "run.json").read_text())
        telemetry, _ = _tlog_traffic(folder / "link.tlog")
    finally:
        bench.close()
    assert rc == 129, (rc, (tmp_path / "serve1.log").read_text()[-2000:])
    assert meta["status"] == "interrupted" and "SIGHUP" in meta["ended"] and meta.get("exit_code") == 129, meta
    assert meta["stop_confirmed"] is True and "motor stopped" in meta["ended"], meta
    said = (tmp_path / "serve1.log").read_text().strip().splitlines()[-1]
    assert "SIGHUP" in said and "motor stopped" in said and "Traceback" not in said, said
    armed = [i for i, f in enumerate(telemetry) if f[3] == mav.RIG_STATE_ARMED and f[2] > 0]
    assert armed                                      # it was driving
    last = telemetry[-1]
    assert last[3] == mav.RIG_STATE_DISARMED and last[2] == 0, last   # the host's stop, not the watchdog's
