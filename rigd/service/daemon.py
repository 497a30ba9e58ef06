"""`rigd serve`: the daemon. One control loop at a fixed rate, one job at a time, stop
and e-stop preempting anything, and a local control socket.

Protocol: JSON lines over a Unix socket (mode 0600: owner only) or a loopback TCP port that
requires a token. Requests {"cmd": ..., ...}; replies {"ok": true, ...} or
{"ok": false, "error": "..."}. Commands: status, stop, estop, clear_estop, arm, set_speed
(rad_s), ramp (to_rad_s, duration_s), settle (speed_rad_s, tolerance_frac, min_s,
timeout_s), hold (speed_rad_s, duration_s), mark (text), run (schedule: TOML text),
subscribe (count: a JSON line per control tick). Segment commands block until done and
return the segment's statistics. After a trip or an e-stop nothing moves until an
explicit arm (and clear_estop).
"""
from __future__ import annotations

import json
import os
import queue
import secrets
import socket
import socketserver
import sys
import threading
import tomllib
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from pydantic import TypeAdapter, ValidationError

from rigd.control.loop import ControlLoop, LoopSettings, Preempted, RunAborted
from rigd.link import rigd_mavlink as mav
from rigd.schedule.model import Schedule, Segment

DEFAULT_SOCKET = Path(os.environ.get("XDG_RUNTIME_DIR", "/tmp")) / "rigd.sock"
_SEGMENT = TypeAdapter(Segment)


@dataclass
class Job:
    name: str
    segments: list                      # (path, segment)
    done: threading.Event = field(default_factory=threading.Event)
    result: dict | None = None
    error: str | None = None


class RigService:
    def __init__(self, session, settings: LoopSettings, recorded=None):
        self.session = session
        self.recorded = recorded          # a RecordedRun: run folder, Rerun stream, twin
        self.loop = ControlLoop(session, settings, on_sample=self._publish,
                                on_event=recorded.on_event if recorded else None)
        self._subscribers: list[queue.Queue] = []
        self.jobs: queue.Queue[Job] = queue.Queue()
        self.current: Job | None = None
        self.hold_speed = 0.0           # what the loop holds between jobs while armed
        self.last_trip: str | None = None
        self.estopped = False
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._requests: queue.Queue = queue.Queue()   # arm / clear_estop, run on the loop thread

    # ---------------------------------------------------------------- loop thread
    def run(self) -> None:
        loop, dt = self.loop, self.loop.s.tick_s
        while not self._stop.is_set():
            try:
                self._serve_requests()
                if not self.jobs.empty():
                    if not loop.armed:
                        self._fail_queued("the rig is not armed (stopped, tripped or e-stopped)")
                        continue
                    self.current = self.jobs.get()
                    self._run_job(self.current)
                    self.current = None
                    continue
                if loop.armed:
                    loop.tick(self.hold_speed)
                else:
                    self.session.advance(dt)
            except RunAborted as exc:
                self._trip(str(exc))
            except Exception as exc:        # never die silently with the motor running
                traceback.print_exc()
                self._trip(f"internal error: {exc!r}")
                if loop.armed:
                    loop.stop("internal error")
        if loop.armed:
            loop.stop("service stopped")

    def _run_job(self, job: Job) -> None:
        stats = []
        try:
            for index, (path, seg) in enumerate(job.segments):
                stats.append(self.loop.run_segment(index, path, seg))
                if hasattr(seg, "speed_rad_s"):
                    self.hold_speed = seg.speed_rad_s
                elif hasattr(seg, "to_rad_s"):
                    self.hold_speed = seg.to_rad_s
            job.result = {"segments": stats}
        except Preempted as exc:
            self._serve_requests()          # the stop or e-stop itself, before the reply
            job.error = f"preempted: {exc}"
        except RunAborted as exc:
            self._trip(str(exc))
            job.error = str(exc)
        finally:
            self.loop.preempt = None
            job.done.set()

    def _trip(self, cause: str) -> None:
        self.last_trip = cause
        self.hold_speed = 0.0
        self.loop.event(f"trip: {cause}")
        print(f"rigd serve: trip at {self.loop.time_s:.3f} s: {cause}", file=sys.stderr, flush=True)
        self._fail_queued(cause)

    def _fail_queued(self, why: str) -> None:
        while not self.jobs.empty():
            j = self.jobs.get()
            j.error = why
            j.done.set()

    def _serve_requests(self) -> None:
        while not self._requests.empty():
            what, reply = self._requests.get()
            try:
                if what == "stop":
                    self.hold_speed = 0.0
                    if self.loop.armed:
                        self.loop.stop("stop requested")
                elif what == "estop":
                    self.hold_speed = 0.0
                    self.loop.estop()
                    self.estopped = True
                elif what == "clear_estop":
                    self.loop.link.send_command(mav.RIG_CMD_CLEAR_ESTOP)
                    self.session.advance(self.loop.s.tick_s)
                    self.estopped = False
                elif what == "arm":
                    if self.estopped:
                        raise RunAborted("e-stop latched: clear_estop first")
                    self.last_trip = None
                    if not self.loop.armed:
                        self.loop.start()
                reply.put({"ok": True})
            except RunAborted as exc:
                reply.put({"ok": False, "error": str(exc)})

    def _publish(self, sample) -> None:
        if self.recorded is not None:
            self.recorded.on_sample(sample)
        for q in list(self._subscribers):
            if q.qsize() < 1000:                 # a slow subscriber loses samples, never the loop
                q.put(sample)

    def subscribe(self) -> queue.Queue:
        q: queue.Queue = queue.Queue()
        self._subscribers.append(q)
        return q

    def unsubscribe(self, q) -> None:
        if q in self._subscribers:
            self._subscribers.remove(q)

    # ---------------------------------------------------------------- any thread
    def request(self, what: str, timeout: float = 5.0) -> dict:
        if what in ("stop", "estop"):
            self.loop.preempt = what        # ends a running segment at its next tick
            self._fail_queued(f"preempted: {what}")
        reply: queue.Queue = queue.Queue()
        self._requests.put((what, reply))
        try:
            return reply.get(timeout=timeout)
        except queue.Empty:
            return {"ok": False, "error": f"{what}: the control loop did not answer"}

    def _ready_to_move(self) -> dict | None:
        """None if motion may start (arming a fresh service on the way), else the refusal.
        After an e-stop or a trip nothing moves until an explicit arm."""
        if self.estopped:
            return {"ok": False, "error": "e-stop latched: clear_estop, then arm"}
        if self.last_trip:
            return {"ok": False, "error": f"tripped ({self.last_trip}): send arm to re-arm"}
        if not self.loop.armed:
            r = self.request("arm")
            if not r["ok"]:
                return r
        return None

    def submit(self, job: Job, timeout: float | None = None) -> dict:
        refused = self._ready_to_move()
        if refused:
            return refused
        self.jobs.put(job)
        job.done.wait(timeout)
        if job.error:
            return {"ok": False, "error": job.error}
        return {"ok": True, **(job.result or {})}

    def status(self) -> dict:
        tel = self.loop.link.telemetry
        return {"ok": True, "armed": self.loop.armed, "estop": self.estopped,
                "setpoint_rad_s": self.loop.setpoint, "speed_rad_s": self.loop.est.omega,
                "measured_rad_s": self.loop.est.measured, "duty": self.loop.reg.duty,
                "time_s": self.loop.time_s, "job": self.current.name if self.current else None,
                "queued": self.jobs.qsize(), "last_trip": self.last_trip,
                "rig_state": tel.state if tel else None, "faults": tel.faults if tel else None,
                "link": self.loop.link.summary()}

    def shutdown(self) -> None:
        self._stop.set()

    # ---------------------------------------------------------------- requests from clients
    def handle(self, req: dict) -> dict:
        cmd = req.get("cmd")
        try:
            if cmd == "status":
                return self.status()
            if cmd in ("stop", "estop", "clear_estop", "arm"):
                return self.request(cmd)
            if cmd == "set_speed":
                speed = float(req["rad_s"])
                if not 0.0 <= speed <= self.loop.s.max_speed_rad_s:
                    return {"ok": False, "error": f"set_speed: rad_s {speed} outside 0..{self.loop.s.max_speed_rad_s}"}
                refused = self._ready_to_move()
                if refused:
                    return refused
                self.hold_speed = speed
                return {"ok": True}
            if cmd == "mark":
                self.loop.event(f"mark: {req['text']}")
                return {"ok": True}
            if cmd in ("ramp", "settle", "hold"):
                seg = _SEGMENT.validate_python({"kind": cmd, **{k: v for k, v in req.items() if k != "cmd"}})
                return self.submit(Job(cmd, [("1", seg)]))
            if cmd == "run":
                schedule = Schedule.model_validate(tomllib.loads(req["schedule"]))
                return self.submit(Job(schedule.name, schedule.primitives()))
            return {"ok": False, "error": f"unknown command {cmd!r} (status, stop, estop, clear_estop, "
                                          "arm, set_speed, ramp, settle, hold, mark, run)"}
        except ValidationError as exc:
            return {"ok": False, "error": f"{cmd}: " + "; ".join(
                f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())}
        except (KeyError, ValueError, tomllib.TOMLDecodeError) as exc:
            return {"ok": False, "error": f"{cmd}: bad request: {exc}"}


class _Handler(socketserver.StreamRequestHandler):
    def handle(self):
        server = self.server
        for line in self.rfile:
            try:
                req = json.loads(line)
            except json.JSONDecodeError:
                self._reply({"ok": False, "error": "not JSON"})
                continue
            if server.token is not None and req.get("token") != server.token:
                self._reply({"ok": False, "error": "bad or missing token"})
                continue
            if req.get("cmd") == "subscribe":
                self._stream(server.service, int(req.get("count", 0)))
                continue
            try:
                reply = server.service.handle(req)
            except Exception as exc:        # a bad request must not drop the connection
                reply = {"ok": False, "error": f"internal error: {exc!r}"}
            self._reply(reply)

    def _reply(self, obj):
        self.wfile.write((json.dumps(obj) + "\n").encode())

    def _stream(self, service, count: int) -> None:
        """One JSON line per control tick (t, setpoint, speed, duty) until `count` (0: forever)."""
        q = service.subscribe()
        sent = 0
        try:
            while count == 0 or sent < count:
                try:
                    s = q.get(timeout=1.0)
                except queue.Empty:
                    continue
                self._reply({"t": s.t, "setpoint_rad_s": s.setpoint, "speed_rad_s": s.estimate, "duty": s.duty})
                sent += 1
        except OSError:
            pass                                     # the subscriber went away
        finally:
            service.unsubscribe(q)


class UnixControlServer(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
    daemon_threads = True

    def __init__(self, path: Path, service: RigService):
        path = Path(path)
        if path.exists():
            try:                                    # a live daemon answers; a stale file does not
                with socket.socket(socket.AF_UNIX) as s:
                    s.connect(str(path))
                raise RuntimeError(f"{path}: a rigd daemon is already serving there")
            except ConnectionRefusedError:
                path.unlink()
        old = os.umask(0o177)                       # the socket is created 0600: owner only
        try:
            super().__init__(str(path), _Handler)
        finally:
            os.umask(old)
        self.service, self.token, self.path = service, None, path

    def server_close(self):
        super().server_close()
        self.path.unlink(missing_ok=True)


class TcpControlServer(socketserver.ThreadingMixIn, socketserver.TCPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, port: int, service: RigService, token: str | None = None):
        super().__init__(("127.0.0.1", port), _Handler)   # loopback only
        self.service, self.token = service, token or secrets.token_hex(16)


class Client:
    """A connection to a running daemon (JSON lines)."""

    def __init__(self, path: str | Path = DEFAULT_SOCKET, tcp: int | None = None, token: str | None = None):
        self.token = token
        if tcp is not None:
            self.sock = socket.create_connection(("127.0.0.1", tcp))
        else:
            self.sock = socket.socket(socket.AF_UNIX)
            self.sock.connect(str(path))
        self.file = self.sock.makefile("rwb")

    def call(self, cmd: str, **args) -> dict:
        req = {"cmd": cmd, **args}
        if self.token:
            req["token"] = self.token
        self.file.write((json.dumps(req) + "\n").encode())
        self.file.flush()
        line = self.file.readline()
        if not line:
            raise ConnectionError("the rigd daemon closed the connection")
        return json.loads(line)

    def close(self):
        self.file.close()
        self.sock.close()
