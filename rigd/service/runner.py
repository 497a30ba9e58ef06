"""Run a schedule on a rig, on one of two clocks.

A SimSession advances an in-process simulated device (virtual rig or firmware in simavr)
in lockstep with the control loop: deterministic, and as fast as the CPU allows (or N
times real time). A PortSession runs on the wall clock over a serial port. The loop is
the same (rigd.control.loop).
"""
from __future__ import annotations

import time

from rigd.config import LinkConfig
from rigd.control.loop import ControlLoop, LoopSettings, RunAborted
from rigd.link.link import RigLink
from rigd.schedule.model import Schedule

__all__ = ["SimSession", "PortSession", "run_schedule", "RunAborted"]


class SimSession:
    """Lockstep: each tick advances the device by exactly one tick of its own time."""

    def __init__(self, device, speedup: float | None = None, tlog=None):
        self.device = device
        self.link = RigLink(LinkConfig(port="sim", tlog=str(tlog) if tlog else None), writer=device.write)
        self.speedup = speedup
        self._wall0 = time.monotonic()
        self._sim0 = device.time_s

    def advance(self, dt: float) -> None:
        self.device.step(dt)
        self.link.feed(self.device.read())
        if self.speedup:
            ahead = (self.device.time_s - self._sim0) / self.speedup - (time.monotonic() - self._wall0)
            if ahead > 0:
                time.sleep(ahead)

    def true_speed(self) -> float | None:
        return self.device.plant.omega_rad_s

    def close(self) -> None:
        getattr(self.device, "close", lambda: None)()


class PortSession:
    """Real time over a serial port (the rig, or `rigd sim` on a pty)."""

    def __init__(self, port: str, cfg: LinkConfig | None = None):
        self.link = RigLink(cfg or LinkConfig(port=port)).open()
        self._next = time.perf_counter()

    SPIN_S = 0.0008                        # sleep to this short of the tick, then spin

    def advance(self, dt: float) -> None:
        self._next += dt
        delay = self._next - time.perf_counter()
        if delay <= 0:
            self._next = time.perf_counter()   # late: do not try to catch up in a burst
            return
        # the OS wakes a sleeper up to ~1 ms late under load; the last fraction is spun
        if delay > self.SPIN_S:
            time.sleep(delay - self.SPIN_S)
        while time.perf_counter() < self._next:
            pass

    def true_speed(self) -> float | None:
        return None

    def close(self) -> None:
        self.link.close()


def run_schedule(schedule: Schedule, session, settings: LoopSettings, loop: ControlLoop | None = None) -> dict:
    settings.max_speed_rad_s = min(settings.max_speed_rad_s, schedule.max_speed_rad_s)
    loop = loop or ControlLoop(session, settings)
    loop.start()
    segments, ended = [], "completed"
    try:
        for index, (path, seg) in enumerate(schedule.primitives()):
            segments.append(loop.run_segment(index, path, seg))
    except RunAborted as exc:
        ended = str(exc)
        raise
    finally:
        if loop.armed:
            loop.stop(ended)
    return {"name": schedule.name, "ended": ended, "segments": segments,
            "link": loop.link.summary(), "rejected_edges": loop.est.rejected, "loop": loop}
