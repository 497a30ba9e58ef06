"""The Python client for scripts: the same calls against the real rig (through the
daemon) and against the simulated one (in process, in virtual time).

    with Rig.connect(sim=True) as rig:        # or Rig.connect() for a running `rigd serve`
        rig.settle(12.0, tolerance_frac=0.01, min_s=5, timeout_s=60)
        rig.hold(12.0, 25)
        rig.mark("12 rad/s measured")
        rig.stop()

Both backends take the same requests (rigd.service.protocol) through the same dispatch
(rigd.service.scheduler.RigService.handle): over the socket the daemon runs it, in process
the client does. A refused or failed call raises RigError with the daemon's one-line error;
stop(), estop(), arm() and clear_estop() return the reply, whose "text" says whether the rig
confirmed it ("e-stop confirmed by the rig in 12 ms"), and raise RigError when it did not.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable


class RigError(RuntimeError):
    pass


class Rig:
    def __init__(self, backend):
        self._b = backend

    @classmethod
    def connect(cls, socket: str | Path | None = None, sim: bool = False, fil: bool = False,
                model: str | None = None, on_sample: Callable | None = None,
                tcp: int | None = None, token: str | None = None) -> "Rig":
        """sim=True: an in-process simulated rig in virtual time (no daemon needed);
        otherwise the daemon's control socket (default: rigd.service.servers.default_socket()),
        or its TCP listener on 127.0.0.1:tcp with `token` (default: $RIGD_TOKEN)."""
        return cls(_Local(fil, model, on_sample) if sim else _Remote(socket, tcp, token))

    def call(self, cmd: str, **fields) -> dict:
        """Any protocol command; the reply, or RigError."""
        reply = self._b.call({"cmd": cmd, **fields})
        if not reply.get("ok"):
            raise RigError(reply.get("error", "unknown error"))
        return reply

    def set_speed(self, rad_s: float) -> dict:
        return self.call("set_speed", rad_s=rad_s)

    def ramp(self, to_rad_s: float, duration_s: float) -> dict:
        return self.call("ramp", to_rad_s=to_rad_s, duration_s=duration_s)

    def settle(self, speed_rad_s: float, tolerance_frac: float = 0.01, min_s: float = 5.0,
               timeout_s: float = 60.0) -> dict:
        """Go to the speed and return once it stayed within tolerance for min_s."""
        return self.call("settle", speed_rad_s=speed_rad_s, tolerance_frac=tolerance_frac,
                         min_s=min_s, timeout_s=timeout_s)

    def hold(self, speed_rad_s: float, duration_s: float) -> dict:
        return self.call("hold", speed_rad_s=speed_rad_s, duration_s=duration_s)

    def run(self, schedule: str | Path, on_progress: Callable | None = None,
            from_segment: str | None = None) -> dict:
        """A schedule: a TOML file's path, or its text. `on_progress(event)`: each segment's
        start and end (and a pause, a resume's lead-in) as they happen (in-process: once the job
        ended); `from_segment`: resume at that segment (rigd.service.engine.resumed)."""
        text = Path(schedule).read_text() if isinstance(schedule, Path) or (
            isinstance(schedule, str) and "\n" not in schedule and Path(schedule).is_file()) else schedule
        fields = {"from_segment": from_segment} if from_segment is not None else {}
        if on_progress is None:
            return self.call("run", schedule=text, **fields)
        reply = self._b.call({"cmd": "run", "schedule": text, **fields, "progress": True}, on_progress)
        if not reply.get("ok"):
            raise RigError(reply.get("error", "unknown error"))
        return reply

    def mark(self, text: str) -> dict:
        return self.call("mark", text=text)

    def stop(self) -> dict:
        return self.call("stop")

    def estop(self) -> dict:
        return self.call("estop")

    def clear_estop(self) -> dict:
        return self.call("clear_estop")

    def status(self) -> dict:
        return self.call("status")

    def arm(self) -> dict:
        """Re-arm after a trip (re-arming is always explicit)."""
        return self.call("arm")

    def telemetry(self, count: int):
        """Yield `count` control-tick samples (dicts: t, setpoint_rad_s, speed_rad_s, duty, armed)."""
        yield from self._b.telemetry(count)

    def close(self) -> None:
        self._b.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        try:
            self.stop()
        except (RigError, OSError):
            if exc[0] is None:
                raise
        finally:
            self.close()


class _Remote:
    def __init__(self, socket_path, tcp=None, token=None):
        from rigd.service.servers import Client
        self._args = dict(path=socket_path, tcp=tcp, token=token)
        self.c = Client(**self._args)

    def call(self, req: dict, on_progress: Callable | None = None) -> dict:
        if on_progress is not None:               # progress lines, then the reply
            req = {k: v for k, v in req.items() if k != "progress"}
            return self.c.call(req.pop("cmd"), on_progress=on_progress, **req)
        if req.get("cmd") in ("stop", "estop"):
            # on a connection of its own: the main one may be blocked on a job's reply (a
            # Ctrl-C inside `with Rig.connect()`), and its next line would be that reply
            from rigd.service.servers import Client
            c = Client(**self._args)
            try:
                return c._roundtrip(req)
            finally:
                c.close()
        return self.c._roundtrip(req)

    def telemetry(self, count: int):
        from rigd.service.servers import Client
        c = Client(**self._args)
        try:
            c.send({"cmd": "telemetry", "count": count})
            for _ in range(count):
                row = c.readline()
                if row.get("ok") is False:
                    raise RigError(row.get("error"))
                yield row
        finally:
            c.close()

    def close(self):
        self.c.close()


class _Local:
    """The daemon's service without a thread or a socket: each call runs to completion on
    the simulated clock, so a script is deterministic and fast."""

    def __init__(self, fil: bool, model: str | None, on_sample):
        from rigd.control.loop import LoopSettings
        from rigd.control.model import MotorModel
        from rigd.service.runner import SimSession
        from rigd.service.scheduler import RigService
        from rigd.sim_command import make_device, sim_motor_model
        device, _ = make_device(fil)
        self.session = SimSession(device)
        m = MotorModel.load(model) if model else sim_motor_model()
        self.service = RigService(self.session, LoopSettings(model=m), threaded=False, on_sample=on_sample)

    @property
    def loop(self):
        return self.service.loop

    def call(self, req: dict, on_progress: Callable | None = None) -> dict:
        if req.get("cmd") == "telemetry":
            return {"ok": False, "error": "telemetry: use Rig.telemetry(count)"}
        return self.service.handle(req, on_progress=on_progress)

    def telemetry(self, count: int):
        from rigd.service import protocol as P
        try:
            req = P.parse({"cmd": "telemetry", "count": count})
        except P.BadRequest as exc:
            raise RigError(str(exc)) from None
        yield from self.service.telemetry(req.count)

    def close(self):
        self.session.close()
