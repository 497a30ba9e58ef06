"""Run a schedule on a rig, on one of two clocks.

A SimSession advances an in-process simulated device (virtual rig or firmware in simavr)
in lockstep with the control loop: deterministic, and as fast as the CPU allows (or N
times real time). A PortSession runs on the wall clock over a serial port. The loop is
the same (rigd.control.loop).
"""
from __future__ import annotations

import time

from typing import Protocol

from rigd.config import LinkConfig
from rigd.control.loop import ControlLoop, LoopSettings, Preempted, RunAborted
from rigd.link.link import RigLink
from rigd.link.tlog import simulated_clock
from rigd.schedule.model import Schedule

__all__ = ["Session", "SimSession", "PortSession", "run_schedule", "RunAborted"]


class Session(Protocol):
    """What the control loop drives: a rig on some clock.

    `link`         the RigLink; telemetry, acks and parameter replies land in it.
    `advance(dt)`  let dt seconds of the session's clock pass. Lockstep: the device runs
                   exactly dt of its own time, then its bytes are fed to the link. Real
                   time: returns dt after the previous advance (sleep, then spin), never in
                   a burst to catch up after being late; the link's reader thread feeds it.
    `clock()`      the session's clock, s: device time in lockstep, monotonic wall time
                   otherwise; deadlines (confirmations, parameter replies) use it.
    `due()`        True when the next tick is already due (real time only): zero-time work
                   such as a run of marks ticks then, so the MCU's watchdog is fed.
    `true_speed()` the plant's speed when simulated, else None.
    `close()`      release the device or port.
    """
    link: RigLink

    def advance(self, dt: float) -> None: ...
    def clock(self) -> float: ...
    def due(self) -> bool: ...
    def true_speed(self) -> float | None: ...
    def close(self) -> None: ...


class SimSession:
    """Lockstep: each tick advances the device by exactly one tick of its own time."""

    def __init__(self, device, speedup: float | None = None, tlog=None):
        self.device = device
        # the tlog on simulated time (the plant's: it runs with the MCU's clock and does not
        # restart when the simulated MCU resets), not the wall clock (rigd.link.tlog)
        sim_time = (lambda: device.plant.time_s) if hasattr(device, "plant") else (lambda: device.time_s)
        self.link = RigLink(LinkConfig(port="sim", tlog=str(tlog) if tlog else None), writer=device.write,
                            tlog_clock=simulated_clock(sim_time))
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

    def clock(self) -> float:
        return self.device.time_s

    def due(self) -> bool:
        return False                       # its clock only moves when the loop moves it

    def true_speed(self) -> float | None:
        return self.device.plant.omega_rad_s

    def close(self) -> None:
        getattr(self.device, "close", lambda: None)()


class PortSession:
    """Real time over a serial port (the rig, or `rigd sim` on a pty)."""

    def __init__(self, port: str, cfg: LinkConfig | None = None):
        self.link = RigLink(cfg or LinkConfig(port=port)).open()
        self._next = time.perf_counter()
        self._dt = 0.01

    SPIN_S = 0.0008                        # sleep to this short of the tick, then spin

    def advance(self, dt: float) -> None:
        self._dt = dt
        self._next += dt
        delay = self._next - time.perf_counter()
        if delay <= 0:
            self._next = time.perf_counter()   # late: do not try to catch up in a burst
            return
        # the OS wakes a sleeper up to ~1 ms late under load; the last fraction is spun
        if delay > self.SPIN_S:
            time.sleep(delay - self.SPIN_S)
        while time.perf_counter() < self._next:
            time.sleep(0)                  # yield the GIL: the link's reader must run meanwhile

    def clock(self) -> float:
        return time.perf_counter()

    def due(self) -> bool:
        return time.perf_counter() >= self._next + self._dt

    def true_speed(self) -> float | None:
        return None

    def close(self) -> None:
        self.link.close()


def run_schedule(schedule: Schedule, session, settings: LoopSettings, loop: ControlLoop | None = None,
                 on_segment=None) -> dict:
    """Arm, run every segment, stop; `on_segment(stats)` as each one ends. A RunAborted or
    Preempted carries the segments that finished in `.segments`; the motor is stopped
    (confirmed) however it ends."""
    settings.max_speed_rad_s = min(settings.max_speed_rad_s, schedule.max_speed_rad_s)
    loop = loop or ControlLoop(session, settings)
    segments, ended = [], "completed"
    primitives = schedule.primitives()        # expanded before arming: it takes time
    try:
        loop.start()
        for index, (path, seg) in enumerate(primitives):
            segments.append(loop.run_segment(index, path, seg))
            if on_segment:
                on_segment(segments[-1])
    except (RunAborted, Preempted) as exc:
        ended = str(exc)
        exc.segments = segments
        raise
    finally:
        if loop.armed:
            loop.stop(ended)
    return {"name": schedule.name, "ended": ended, "segments": segments,
            "link": loop.link.summary(), "rejected_edges": loop.est.rejected, "loop": loop}
