"""The rig on one of two clocks: the sessions a control loop drives.

A SimSession advances an in-process simulated device (virtual rig or firmware in simavr)
in lockstep with the control loop: deterministic, and as fast as the CPU allows (or N
times real time). A PortSession runs on the wall clock over a serial port. The loop is
the same (rigd.control.loop); jobs run on it through rigd.service.engine.
"""
from __future__ import annotations

import threading
import time
from typing import Protocol

from rigd import realtime

from rigd.config import LinkConfig
from rigd.link.link import RigLink
from rigd.link.tlog import simulated_clock

__all__ = ["Session", "SimSession", "PortSession"]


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
    `realtime`     True on the wall clock (ticks can be late), False in lockstep.
    `priority`     the scheduling the loop's thread got (rigd.realtime), None in lockstep.
    """
    link: RigLink
    realtime: bool

    def advance(self, dt: float) -> None: ...
    def clock(self) -> float: ...
    def due(self) -> bool: ...
    def true_speed(self) -> float | None: ...
    def close(self) -> None: ...


class SimSession:
    """Lockstep: each tick advances the device by exactly one tick of its own time."""
    realtime = False
    priority = None                        # nothing to be late for: normal scheduling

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
        # for rigd.service.pace: the first time the session was ahead of N x the wall clock
        # (its start-up backlog caught up), as (device s, wall s)
        self.caught_up: tuple[float, float] | None = None

    def advance(self, dt: float) -> None:
        self.device.step(dt)
        self.link.feed(self.device.read())
        if self.speedup:
            ahead = (self.device.time_s - self._sim0) / self.speedup - (time.monotonic() - self._wall0)
            if ahead > 0:
                if self.caught_up is None:
                    self.caught_up = (self.device.time_s, time.monotonic())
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
    realtime = True

    def __init__(self, port: str, cfg: LinkConfig | None = None):
        # out of the garbage collector's reach (rigd.realtime): what exists before the link's
        # reader runs (the collection first: a pause nothing waits on yet), and what exists
        # when the loop starts (the twin, the recording: see advance)
        self.frozen_objects = realtime.freeze_heap(full=True)
        self.link = RigLink(cfg or LinkConfig(port=port)).open()
        self.process_priority = realtime.nice_process(self.link.cfg.realtime_priority)
        self._next = time.perf_counter()
        self._dt = 0.01
        self.priority: str | None = None       # the loop thread's scheduling (rigd.realtime)
        self._elevated: set[int] = set()       # the threads that drove it (the loop's, mostly)

    SPIN_S = 0.0008                        # sleep to this short of the tick, then spin

    def advance(self, dt: float) -> None:
        if threading.get_ident() not in self._elevated:    # a thread that drives the rig
            self._elevated.add(threading.get_ident())
            self.priority = realtime.elevate(realtime.LOOP, self.link.cfg.realtime_priority)
            self.frozen_objects = realtime.freeze_heap()   # what exists as the loop starts
        self._dt = dt
        self._next += dt
        delay = self._next - time.perf_counter()
        if delay <= 0:
            self._next = time.perf_counter()   # late: do not try to catch up in a burst
            return
        # the OS wakes a sleeper up to ~1 ms late under load (not at real-time priority):
        # the last fraction is spun
        spin = 0.0 if self.priority.startswith("SCHED_FIFO") else self.SPIN_S
        if delay > spin:
            time.sleep(delay - spin)
        while time.perf_counter() < self._next:
            time.sleep(0)                  # yield the GIL: the link's reader must run meanwhile

    def clock(self) -> float:
        return time.perf_counter()

    def due(self) -> bool:
        return time.perf_counter() >= self._next + self._dt

    def true_speed(self) -> float | None:
        return None

    def close(self) -> None:
        if threading.get_ident() in self._elevated:
            realtime.restore()             # what the thread does next (reports, plots) is not urgent
        realtime.unfreeze_heap()
        self.link.close()
