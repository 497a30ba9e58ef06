"""The rig's clock (the MCU's time) seen from the host's monotonic clock, from telemetry.

Each telemetry frame carries the MCU's time at send and arrives some delay later (serial
transmission, USB, the OS waking the reader: >= 0, now and then tens of ms). So
host - mcu = offset + drift * mcu + delay: its lower envelope over a window is the offset
line (the least delay is the best estimate). The envelope is taken from the least sample of
each short bin (a stall delays a few frames, never every frame of a bin), a line fitted
through those minima (with outlying bins dropped) gives the drift (a crystal's tens of ppm),
and the line is lowered onto the lowest of them.

One-way times cannot show the least delay itself (the link's latency with no queueing at all):
give it as `min_delay_s` (at least a telemetry frame's serial time, `serial_frame_s`), or
to_mcu reads that much early."""
from __future__ import annotations

import math
import threading
from collections import deque

import numpy as np


def serial_frame_s(nbytes: int, baud: int = 250000) -> float:
    """The time one frame of `nbytes` takes on the wire (8N1: 10 bits a byte)."""
    return nbytes * 10.0 / baud


class McuClock:
    """`observe(host_arrival_s, mcu_time_s)` for each telemetry frame (any thread);
    `to_mcu(host_s) -> (mcu_s, uncertainty_s)`, (nan, inf) before the first frame.

    `window_s`   the fit's span (the latest ~30 s of MCU time).
    `bin_s`      the envelope's bin: the least delay of each.
    `max_ppm`    the drift assumed at most, before there is enough for a fit (and the bound
                 on an impossible sample: one that arrived before it was sent).
    MCU time going backwards is a reset of the MCU: the estimate starts again (times before
    the reset keep mapping through the previous estimate, `resets` counts them). Samples far
    below the envelope (arrived before they were sent: a corrupt time) are `rejected`; a run
    of them in agreement is a new epoch (the first frames after opening the port were an old
    backlog) and the estimate starts again on them."""

    REJECT_S = 0.02          # below the envelope by more than this (+ drift): not a real sample
    REJECT_RUN = 5           # this many such in a row: the envelope was wrong, start again

    def __init__(self, window_s: float = 30.0, bin_s: float = 0.5, min_delay_s: float = 0.0,
                 max_ppm: float = 200.0):
        self.window_s = window_s
        self.bin_s = bin_s
        self.min_delay_s = min_delay_s
        self.max_ppm = max_ppm
        self.resets = 0
        self.rejected = 0
        self.observed = 0
        self._lock = threading.Lock()
        self._previous: tuple[float, tuple] | None = None   # (host time of the reset, its fit)
        self._start()

    def _start(self) -> None:
        self._bins: deque = deque()       # [bin key, least y, its mcu, its host, count]
        self._last_mcu: float | None = None
        self._last_host: float | None = None
        self._first_host: float | None = None
        self._fit: tuple | None = None
        self._dirty = True
        self._odd: list[tuple[float, float]] = []

    # -- input ------------------------------------------------------------------------------
    def observe(self, host_arrival_s: float, mcu_time_s: float) -> None:
        h, m = float(host_arrival_s), float(mcu_time_s)
        with self._lock:
            self.observed += 1
            if self._last_mcu is not None and m < self._last_mcu:
                self._restart(h)
            elif self._bins and self._below_envelope(h, m):
                self.rejected += 1
                self._odd.append((h, m))
                if len(self._odd) < self.REJECT_RUN:
                    return
                odd = self._odd
                self._restart(odd[0][0])
                for oh, om in odd:
                    self._add(oh, om)
                return
            self._odd = []
            self._add(h, m)

    def _restart(self, host_s: float) -> None:
        fit = self._current_fit()
        if fit is not None:
            self._previous = (host_s, fit)
        self.resets += 1
        self._start()

    def _below_envelope(self, h: float, m: float) -> bool:
        fit = self._current_fit()
        if fit is None:
            a, b, xc = min(bn[1] for bn in self._bins), 0.0, self._bins[-1][2]
        else:
            a, b, xc = fit[:3]
        allow = self.REJECT_S + self.max_ppm * 1e-6 * abs(m - xc)
        return (h - m) < a + b * (m - xc) - allow

    def _add(self, h: float, m: float) -> None:
        y = h - m
        key = math.floor(m / self.bin_s)
        if self._bins and self._bins[-1][0] == key:
            bn = self._bins[-1]
            bn[4] += 1
            if y < bn[1]:
                bn[1], bn[2], bn[3] = y, m, h
                self._dirty = True                 # the fit changes only with the minima
        else:
            self._bins.append([key, y, m, h, 1])
            self._dirty = True
        while self._bins and self._bins[0][2] < m - self.window_s:
            self._bins.popleft()
        self._last_mcu, self._last_host = m, h
        if self._first_host is None:
            self._first_host = h

    # -- the fit ----------------------------------------------------------------------------
    def _current_fit(self):
        if self._dirty:
            self._fit = self._compute() if self._bins else None
            self._dirty = False
        return self._fit

    def _compute(self):
        """(a, b, xc, sigma_b, env_u, n, x_lo, x_hi): y = a + b (x - xc) on the envelope."""
        x = np.array([bn[2] for bn in self._bins])
        y = np.array([bn[1] for bn in self._bins])
        xc = float(x.mean())
        keep = np.ones(len(x), bool)
        b, sigma_b = 0.0, self.max_ppm * 1e-6
        if len(x) >= 4 and x.max() - x.min() >= 4 * self.bin_s:
            for _ in range(3):
                xs, ys = x[keep] - xc, y[keep]
                sxx = float((xs - xs.mean()) @ (xs - xs.mean()))
                b = float((xs - xs.mean()) @ (ys - ys.mean()) / sxx)
                r = y - (ys.mean() + b * (x - xc - xs.mean()))
                mad = 1.4826 * float(np.median(np.abs(r[keep] - np.median(r[keep]))))
                new = np.abs(r - np.median(r[keep])) <= max(5 * mad, 50e-6)
                if new.sum() < 3 or (new == keep).all():
                    break
                keep = new
            xs, ys = x[keep] - xc, y[keep]
            r = ys - (ys.mean() + b * (xs - xs.mean()))
            sxx = float((xs - xs.mean()) @ (xs - xs.mean()))
            sd = float(np.sqrt((r @ r) / max(len(r) - 2, 1)))
            sigma_b = sd / math.sqrt(sxx)
        # lowered onto the lowest of the minima (kept): the envelope, not the minima's mean
        res = y[keep] - b * (x[keep] - xc)
        a = float(res.min())
        # how well the envelope is pinned: the minima sit this far above it, typically
        # (a floor the delays rarely reach sits high by about as much)
        env_u = float(np.median(res - a)) if len(res) > 1 else 1e-3
        return (a, b, xc, sigma_b, env_u, int(keep.sum()), float(x.min()), float(x.max()))

    # -- output -----------------------------------------------------------------------------
    @property
    def synced(self) -> bool:
        with self._lock:
            return bool(self._bins)

    def offset(self) -> dict | None:
        """The estimate as it stands: offset (host - mcu at the window's centre, s), drift (ppm),
        their spreads, the samples it stands on."""
        with self._lock:
            fit = self._current_fit()
            if fit is None:
                return None
            a, b, xc, sigma_b, env_u, n, lo, hi = fit
            return {"offset_s": a - self.min_delay_s,
                    "at_mcu_s": xc, "drift_ppm": b * 1e6, "drift_sigma_ppm": sigma_b * 1e6,
                    "envelope_s": env_u, "bins": n, "span_s": hi - lo,
                    "resets": self.resets, "rejected": self.rejected}

    def to_mcu(self, host_s: float) -> tuple[float, float]:
        """The MCU's time at host time `host_s` and its uncertainty (s): the envelope's own
        (the minima's typical height above it), the drift's (its standard error, doubled, times
        the distance from the window's centre) and the clocks' resolution."""
        h = float(host_s)
        with self._lock:
            fit = self._current_fit()
            if self._previous is not None and h < self._previous[0]:
                fit = self._previous[1]
            if fit is None:
                return math.nan, math.inf
            a, b, xc, sigma_b, env_u, n, lo, hi = fit
            a -= self.min_delay_s              # the envelope is the offset plus the least delay
            # host - mcu = a + b (mcu - xc)  ->  mcu
            m = (h - a + b * xc) / (1.0 + b)
            u = 2.0 * env_u + 2.0 * sigma_b * abs(m - xc) + 2e-6
            return m, u
