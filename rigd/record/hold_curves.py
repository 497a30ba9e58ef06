"""Live points for the curves against speed: one per hold segment, the mean speed, twin tip
radius and verticality over the hold's settled last half (as `rigd plot curves` takes them
from the recording afterwards, rigd/plots/curves.py). Fed from the recording's own sample
stream; a hold ends at its "segment PATH done" event (rigd.schedule.events), or where the
next segment starts or the run ends if that never came (a stop, an abort)."""
from __future__ import annotations

import itertools
from collections import deque

from rigd.schedule.events import SEGMENT_DONE, SEGMENT_START, SETTLED_FRACTION

MAX_SAMPLES = 400_000          # a hold's twin samples kept (over an hour at 100 Hz); older ones go


class HoldCurves:
    def __init__(self, settled_fraction: float = SETTLED_FRACTION):
        self.settled_fraction = settled_fraction
        self.points: list[dict] = []
        self._hold: tuple[str, float] | None = None        # (segment path, start t)
        self._samples: deque = deque(maxlen=MAX_SAMPLES)  # (t, speed, tip radius, verticality)

    def add(self, t: float, speed: float, tip_radius_m: float, verticality_m: float) -> None:
        if self._hold is not None:
            self._samples.append((t, speed, tip_radius_m, verticality_m))

    def on_event(self, t: float, text: str) -> dict | None:
        """A segment event: ends the hold in progress (its point, or None) and starts the next."""
        if SEGMENT_DONE.match(text):
            return self.end(t)
        m = SEGMENT_START.match(text)
        if m is None:
            return None
        point = self.end(t)
        if m.group(2) == "hold":
            self._hold = (m.group(1), t)
        return point

    def end(self, t: float) -> dict | None:
        if self._hold is None:
            return None
        segment, t0 = self._hold
        self._hold = None
        cut = t - self.settled_fraction * (t - t0)
        # on the control thread (events come from the loop): walk back only over the settled
        # part, not the whole hold
        settled = list(itertools.takewhile(lambda s: s[0] >= cut, reversed(self._samples)))
        self._samples.clear()
        if not settled:
            return None
        n = len(settled)
        point = {"segment": segment, "speed_rad_s": sum(s[1] for s in settled) / n,
                 "tip_radius_m": sum(s[2] for s in settled) / n, "verticality_m": sum(s[3] for s in settled) / n}
        self.points.append(point)
        return point
