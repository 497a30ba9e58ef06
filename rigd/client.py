"""The Python client for scripts: the same calls against the real rig (through the
daemon) and against the simulated one (in process, in virtual time).

    with Rig.connect(sim=True) as rig:        # or Rig.connect() for a running `rigd serve`
        rig.settle(12.0, tolerance_frac=0.01, min_s=5, timeout_s=60)
        rig.hold(12.0, 25)
        rig.mark("12 rad/s measured")
        rig.stop()
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Callable

from pydantic import TypeAdapter

from rigd.schedule.model import Segment

_SEGMENT = TypeAdapter(Segment)


class RigError(RuntimeError):
    pass


class Rig:
    def __init__(self, backend):
        self._b = backend

    @classmethod
    def connect(cls, socket: str | Path | None = None, sim: bool = False, fil: bool = False,
                model: str | None = None, on_sample: Callable | None = None) -> "Rig":
        """sim=True: an in-process simulated rig in virtual time (no daemon needed);
        otherwise the daemon's control socket."""
        return cls(_Local(fil, model, on_sample) if sim else _Remote(socket))

    def set_speed(self, rad_s: float) -> None:
        self._b.call("set_speed", rad_s=rad_s)

    def ramp(self, to_rad_s: float, duration_s: float) -> dict:
        return self._b.call("ramp", to_rad_s=to_rad_s, duration_s=duration_s)

    def settle(self, speed_rad_s: float, tolerance_frac: float = 0.01, min_s: float = 5.0,
               timeout_s: float = 60.0) -> dict:
        """Go to the speed and return once it stayed within tolerance for min_s."""
        return self._b.call("settle", speed_rad_s=speed_rad_s, tolerance_frac=tolerance_frac,
                            min_s=min_s, timeout_s=timeout_s)

    def hold(self, speed_rad_s: float, duration_s: float) -> dict:
        return self._b.call("hold", speed_rad_s=speed_rad_s, duration_s=duration_s)

    def mark(self, text: str) -> None:
        self._b.call("mark", text=text)

    def stop(self) -> None:
        self._b.call("stop")

    def estop(self) -> None:
        self._b.call("estop")

    def status(self) -> dict:
        return self._b.call("status")

    def arm(self) -> None:
        """Re-arm after a trip (re-arming is always explicit)."""
        self._b.call("arm")

    def telemetry(self, count: int):
        """Yield `count` control-tick samples (dicts: t, setpoint_rad_s, speed_rad_s, duty)."""
        yield from self._b.subscribe(count)

    def close(self) -> None:
        self._b.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        try:
            self.stop()
        finally:
            self.close()


class _Remote:
    def __init__(self, socket_path):
        from rigd.service.daemon import DEFAULT_SOCKET, Client
        self.path = socket_path or DEFAULT_SOCKET
        self.c = Client(self.path)

    def call(self, cmd, **args) -> dict:
        reply = self.c.call(cmd, **args)
        if not reply.get("ok"):
            raise RigError(reply.get("error", "unknown error"))
        return reply

    def subscribe(self, count: int):
        from rigd.service.daemon import Client
        c = Client(self.path)
        try:
            c.file.write((json.dumps({"cmd": "subscribe", "count": count}) + "\n").encode())
            c.file.flush()
            for _ in range(count):
                yield json.loads(c.file.readline())
        finally:
            c.close()

    def close(self):
        self.c.close()


class _Local:
    """The daemon's service without a thread or a socket: each call runs to completion on
    the simulated clock, so a script is deterministic and fast."""

    def __init__(self, fil: bool, model: str | None, on_sample):
        from rigd.control.loop import ControlLoop, LoopSettings
        from rigd.control.model import MotorModel
        from rigd.service.runner import SimSession
        from rigd.sim_command import make_device
        from sim.plant import MotorParams
        device, _ = make_device(fil)
        self.session = SimSession(device)
        m = MotorModel.load(model) if model else MotorModel.from_plant_params(MotorParams())
        self.loop = ControlLoop(self.session, LoopSettings(model=m), on_sample=on_sample)
        self.hold_speed = 0.0
        self._n = 0

    def call(self, cmd, **args) -> dict:
        from rigd.control.loop import RunAborted
        loop = self.loop
        try:
            if cmd == "status":
                return {"ok": True, "armed": loop.armed, "setpoint_rad_s": loop.setpoint,
                        "speed_rad_s": loop.est.omega, "measured_rad_s": loop.est.measured,
                        "time_s": loop.time_s, "true_speed_rad_s": self.session.true_speed()}
            if cmd == "stop":
                if loop.armed:
                    loop.stop("stop requested")
                return {"ok": True}
            if cmd == "estop":
                loop.estop()
                return {"ok": True}
            if cmd == "mark":
                loop.event(f"mark: {args['text']}")
                return {"ok": True}
            if cmd == "arm":
                if not loop.armed:
                    loop.start()
                return {"ok": True}
            if not loop.armed:
                loop.start()
            if cmd == "set_speed":
                self.hold_speed = args["rad_s"]
                return {"ok": True}
            seg = _SEGMENT.validate_python({"kind": cmd, **args})
            self._n += 1
            stats = loop.run_segment(self._n - 1, str(self._n), seg)
            self.hold_speed = getattr(seg, "speed_rad_s", getattr(seg, "to_rad_s", self.hold_speed))
            return {"ok": True, "segments": [stats]}
        except RunAborted as exc:
            raise RigError(str(exc)) from None

    def subscribe(self, count: int):
        """In virtual time samples only come while a call runs: hold at the setpoint."""
        got = []
        cb, self.loop.on_sample = self.loop.on_sample, got.append
        try:
            while len(got) < count:
                self.loop.tick(self.hold_speed) if self.loop.armed else self.session.advance(self.loop.s.tick_s)
                if not self.loop.armed:
                    got.append(None)
        finally:
            self.loop.on_sample = cb
        for s in got[:count]:
            yield None if s is None else {"t": s.t, "setpoint_rad_s": s.setpoint, "speed_rad_s": s.estimate,
                                          "duty": s.duty}

    def close(self):
        self.session.close()
