"""How late the host's control ticks are, measured by the loop itself.

A tick is late by how much longer than one tick it came after the one before (on the
session's clock: the wall clock in real time, the device's in lockstep, where nothing is
ever late). Lateness is what a busy PC costs: a tick 250 ms late is a 250 ms gap in the
commands, and the rig's watchdog stops the motor. So the loop warns well before that, and a
trip that follows a late host names the host, not the link (rigd.control.safety).

Kept: a histogram over the whole run (0.5 ms bins: p50/p99 without keeping every tick) and
the lateness of the last second's ticks (what a trip looks at).
"""
from __future__ import annotations

from collections import deque

import numpy as np

__all__ = ["TickLateness"]

_BIN_S = 0.0005                  # histogram resolution (ticks rounded to the nearest bin)
_BINS = 4000                     # to 2 s; later ticks land in the last bin (max is exact)


class TickLateness:
    """`note(dt, t)` once a tick; `warning` is set (once per `quiet_s`) when a tick is
    `warn_s` or more late."""

    def __init__(self, tick_s: float, warn_s: float, watchdog_s: float, quiet_s: float = 10.0):
        self.tick_s, self.warn_s, self.watchdog_s, self.quiet_s = tick_s, warn_s, watchdog_s, quiet_s
        self.hist = np.zeros(_BINS, dtype=np.int64)
        self.ticks = 0
        self.max_s = 0.0
        self.over_warn = 0
        self.last_s = 0.0
        # (t, lateness) of the last second, latenesses decreasing: its first is the worst
        # (a plain window cost a 100-entry scan per tick, a tenth of a virtual run's time)
        self._recent: deque[tuple[float, float]] = deque()
        self._warned_at: float | None = None
        self._unwarned = 0

    def note(self, dt: float, t: float) -> str | None:
        """Take one tick's length on the session's clock at time t; returns a warning to tell
        the person, or None."""
        late = max(0.0, dt - self.tick_s)
        self.last_s = late
        self.ticks += 1
        self.hist[min(int(round(late / _BIN_S)), _BINS - 1)] += 1
        self.max_s = max(self.max_s, late)
        recent = self._recent
        while recent and recent[-1][1] <= late:
            recent.pop()                       # never the worst again while this one is recent
        recent.append((t, late))
        while recent[0][0] < t - 1.0:
            recent.popleft()
        if late < self.warn_s:
            return None
        self.over_warn += 1
        if self._warned_at is not None and t - self._warned_at < self.quiet_s:
            self._unwarned += 1
            return None
        also = f"; {self._unwarned} more since the last warning" if self._unwarned else ""
        self._warned_at, self._unwarned = t, 0
        return (f"host late: tick {late * 1e3:.0f} ms late (warns at {self.warn_s * 1e3:.0f} ms; the rig's "
                f"watchdog stops the motor at {self.watchdog_s * 1e3:.0f} ms without a command){also}")

    def recent_max_s(self) -> float:
        """The latest second's worst lateness."""
        return self._recent[0][1] if self._recent else 0.0

    def percentile_s(self, q: float) -> float:
        if not self.ticks:
            return 0.0
        rank = q / 100 * self.ticks
        i = int(np.searchsorted(np.cumsum(self.hist), rank))
        return min(i * _BIN_S, self.max_s)           # the bin's centre (+-0.25 ms), never above the max

    def summary(self) -> dict:
        """For run.json and status: ms, with the bin's resolution."""
        return {"ticks": self.ticks, "p50_ms": round(self.percentile_s(50) * 1e3, 1),
                "p99_ms": round(self.percentile_s(99) * 1e3, 1), "max_ms": round(self.max_s * 1e3, 1),
                "warn_ms": round(self.warn_s * 1e3, 1), "ticks_over_warn": self.over_warn}
