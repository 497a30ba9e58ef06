"""The twin in lockstep with the rig: each control tick it advances to the rig's time with
the arm at the angle integrated from tach edges, substepping its physics.

Threaded (real time): the control loop only posts the latest (t, angle, speed) and never
waits; a worker advances the twin to the newest post, skipping stale ones (never queued).
Synchronous (virtual time): the twin advances inside post(), so a run stays deterministic.

Lag is the twin's time behind the rig's: the rig's MCU time of the latest sample handed to
the twin minus the twin's simulated time. It is sampled once per post, just before the new
sample is handed over (the twin cannot have reached a sample that has only now arrived), so
a twin that keeps up reads 0 (within one physics step), and one that needs more than a tick
of wall time per tick of rig time reads a growing lag. `lag_s` is the latest value;
`lag_summary()` gives the maximum, the 99th percentile (from a fixed log-spaced histogram:
bounded memory for runs of days, ~2 % resolution), and how often and for how long (rig
time) the lag exceeded `max_lag_s`.

A gap in the posts longer than IDLE_GAP_S (a daemon posts only while a job runs: between
jobs the motor is stopped, often for minutes) is not followed step by step: the twin
restarts hanging at rest at the new sample's time (`resyncs`). Integrating a hanging line
through a 6-minute idle took the twin's process past its 2 s tick deadline at every job after
the first (a restart each, and a "lag" of 390 s in run.json).
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np

from rigd.config import TwinConfig
from rigd.twin.engine import Observation, Twin, TwinUnstable

# lag histogram: 1 µs .. 10⁴ s, 100 bins a decade (bin edges 2.3 % apart); 0 and below in bin 0
_LAG_LO, _LAG_DECADES, _LAG_PER_DECADE = 1e-6, 10, 100
_LAG_BINS = _LAG_DECADES * _LAG_PER_DECADE + 2
# s without a post after which the line is taken to hang at rest (after a stop from 25 rad/s
# its joints turn at 0.24 rad/s 8 s later: tests/test_twin_robustness.py)
IDLE_GAP_S = 10.0


def _lag_bin(lag: float) -> int:
    if not lag > _LAG_LO:
        return 0
    k = int(math.log10(lag / _LAG_LO) * _LAG_PER_DECADE) + 1
    return min(k, _LAG_BINS - 1)


def _bin_upper(k: int) -> float:
    return 0.0 if k == 0 else _LAG_LO * 10 ** (k / _LAG_PER_DECADE)


class LagStats:
    """Lag samples folded into bounded state: latest, max, histogram, time over a limit."""

    def __init__(self, limit_s: float):
        self.limit_s = limit_s
        self.latest = 0.0
        self.max = 0.0
        self.samples = 0
        self.hist = np.zeros(_LAG_BINS, dtype=np.int64)
        self.over_episodes = 0        # times the lag rose above the limit
        self.over_samples = 0
        self.over_s = 0.0             # rig time spent above the limit
        self._over = False
        self._t_prev: float | None = None

    def add(self, t_rig: float, lag: float) -> None:
        lag = max(lag, 0.0)
        self.latest = lag
        self.samples += 1
        self.max = max(self.max, lag)
        self.hist[_lag_bin(lag)] += 1
        over = lag > self.limit_s
        if over:
            self.over_samples += 1
            if not self._over:
                self.over_episodes += 1
            elif self._t_prev is not None:
                self.over_s += max(t_rig - self._t_prev, 0.0)
        self._over = over
        self._t_prev = t_rig

    def quantile(self, q: float) -> float:
        """Upper edge of the bin holding the q-quantile (never under the truth), capped at max."""
        if not self.samples:
            return 0.0
        k = int(np.searchsorted(np.cumsum(self.hist), math.ceil(q * self.samples)))
        return min(_bin_upper(k), self.max)

    def summary(self) -> dict:
        return {"max_s": round(self.max, 6), "p99_s": round(self.quantile(0.99), 6),
                "limit_s": self.limit_s, "over_count": self.over_episodes,
                "over_samples": self.over_samples, "over_s": round(self.over_s, 6), "samples": self.samples}


class LockstepTwin:
    def __init__(self, cfg: TwinConfig | None, threaded: bool, max_lag_s: float = 0.05, twin=None):
        """`twin`: an object with Twin's lockstep interface (time, advance_to, observe,
        reset_to_rest, close) to use instead of building one from `cfg`: in real time
        rigd.twin.twin_process.TwinProcess (the physics in a process of its own); tests: a
        slow twin, a twin without physics."""
        self.twin = twin if twin is not None else Twin(cfg)
        self.cfg = cfg                # the configuration it runs (None: a given twin's own): what shapes plan on
        self.threaded = threaded
        self.max_lag_s = max_lag_s
        self.lag = LagStats(max_lag_s)
        self.latest: Observation | None = None
        self._t0: float | None = None
        self._post: tuple[float, float, float, bool] | None = None   # t, angle, speed, restart first
        self._given_t: float | None = None     # rig time (since t0) of the latest sample handed over
        self._twin_t = 0.0                     # the twin's simulated time (since t0), as last advanced
        self._cv = threading.Condition()
        self._stop = False
        self.busy_s = 0.0             # wall time spent stepping, for the benchmark
        self.skipped = 0              # posts the worker never took (it was behind)
        self.resets = 0               # times the physics diverged and the twin restarted
        self.resyncs = 0              # times it restarted at rest after an idle gap in the posts
        self.last_error: str | None = None
        if threaded:
            self._thread = threading.Thread(target=self._worker, name="rigd-twin", daemon=True)
            self._thread.start()

    @property
    def lag_s(self) -> float:
        """The latest lag sample, s."""
        return self.lag.latest

    @property
    def lag_events(self) -> int:
        """Times the lag rose above max_lag_s."""
        return self.lag.over_episodes

    def lag_summary(self) -> dict:
        return self.lag.summary()

    def post(self, t_mcu: float, angle: float, omega: float) -> None:
        if self._t0 is None:
            self._t0 = t_mcu
            self._twin_t = float(self.twin.time)
        t = t_mcu - self._t0
        idle = self._given_t is not None and t - self._given_t > IDLE_GAP_S
        item = (t, angle, omega, idle)
        if idle:
            self.resyncs += 1
        if not self.threaded:
            self._advance(*item)
            self._given_t = t
            self.lag.add(t, t - self._twin_t)
            return
        with self._cv:
            if self._given_t is not None and not idle:
                self.lag.add(self._given_t, self._given_t - self._twin_t)
            if self._post is not None:
                self.skipped += 1              # the worker is behind: the stale post is dropped
                idle = idle or self._post[3]   # ...but not the restart it asked for
            if idle:
                self._twin_t = t               # restarting there: not behind by the gap
            self._post = (t, angle, omega, idle)
            self._given_t = t
            self._cv.notify()

    def _advance(self, t: float, angle: float, omega: float, idle: bool = False) -> None:
        w0 = time.perf_counter()
        try:
            if idle:                           # hang the line at rest at t instead of integrating the gap
                self.latest = None
                self.twin.reset_to_rest(t, angle, omega)
            if self.twin.advance_to(t, angle, omega):
                self.latest = self.twin.observe()
        except TwinUnstable as exc:
            # the twin must never take the rig down with it: restart it hanging at rest,
            # on the rig's clock, and count it; what it said before is not the rig's now
            self.resets += 1
            self.last_error = str(exc)
            self.latest = None
            try:
                self.twin.reset_to_rest(t, angle, omega)
            except Exception as again:       # no twin for now: the next post tries again
                self.last_error = f"{exc}; its restart failed: {again}"
        self._twin_t = float(self.twin.time)
        self.busy_s += time.perf_counter() - w0

    def _worker(self) -> None:
        while True:
            with self._cv:
                while self._post is None and not self._stop:
                    self._cv.wait(0.1)
                if self._stop:
                    return
                item, self._post = self._post, None
            try:
                self._advance(*item)
            except Exception as exc:         # the worker never dies: the twin would freeze
                self.last_error = f"{type(exc).__name__}: {exc}"
                self.latest = None

    def load_torque(self) -> float | None:
        """The latest predicted load on the arm (for feedforward), N m."""
        obs = self.latest
        return obs.load_torque_Nm if obs is not None else None

    def close(self) -> None:
        if self.threaded:
            with self._cv:
                self._stop = True
                self._cv.notify()
            self._thread.join(2)
        self.twin.close()                  # a twin in its own process ends it
