"""The twin in lockstep with the rig: each control tick it advances to the rig's time with
the arm at the angle integrated from tach edges, substepping its physics.

Threaded (real time): the control loop only posts the latest (t, angle, speed) and never
waits; a worker advances the twin. If the twin falls behind by more than `max_lag_s` the
stale posts are skipped and counted as lag, never queued. Synchronous (virtual time): the
twin advances inside post(), so a run stays deterministic.
"""
from __future__ import annotations

import threading
import time

from rigd.config import TwinConfig
from rigd.twin.engine import Observation, Twin, TwinUnstable


class LockstepTwin:
    def __init__(self, cfg: TwinConfig, threaded: bool, max_lag_s: float = 0.05):
        self.twin = Twin(cfg)
        self.threaded = threaded
        self.max_lag_s = max_lag_s
        self.lag_events = 0           # times the twin could not keep up (posts skipped)
        self.latest: Observation | None = None
        self._t0: float | None = None
        self._post: tuple[float, float, float] | None = None
        self._cv = threading.Condition()
        self._stop = False
        self.busy_s = 0.0             # wall time spent stepping, for the benchmark
        self.resets = 0               # times the physics diverged and the twin restarted
        self.last_error: str | None = None
        if threaded:
            self._thread = threading.Thread(target=self._worker, name="rigd-twin", daemon=True)
            self._thread.start()

    def post(self, t_mcu: float, angle: float, omega: float) -> None:
        if self._t0 is None:
            self._t0 = t_mcu
        item = (t_mcu - self._t0, angle, omega)
        if not self.threaded:
            self._advance(*item)
            return
        with self._cv:
            if self._post is not None and item[0] - self._post[0] > self.max_lag_s:
                self.lag_events += 1          # the worker is behind: drop the stale post
            self._post = item
            self._cv.notify()

    def _advance(self, t: float, angle: float, omega: float) -> None:
        w0 = time.perf_counter()
        try:
            if self.twin.advance_to(t, angle, omega):
                self.latest = self.twin.observe()
        except TwinUnstable as exc:
            # the twin must never take the rig down with it: restart it hanging at rest,
            # on the rig's clock, and count it
            self.resets += 1
            self.last_error = str(exc)
            self.twin.reset_to_rest(t, angle, omega)
            self.latest = None
        self.busy_s += time.perf_counter() - w0

    def _worker(self) -> None:
        while True:
            with self._cv:
                while self._post is None and not self._stop:
                    self._cv.wait(0.1)
                if self._stop:
                    return
                item, self._post = self._post, None
            self._advance(*item)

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
