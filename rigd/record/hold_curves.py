"""Live points for the curves against speed: one per hold segment, the mean speed, twin tip
radius and verticality over the hold's settled last half (as `rigd plot curves` takes them
from the recording afterwards, rigd/plots/curves.py). Fed from the recording's own sample
stream; a hold ends at its "segment PATH done" event (rigd.schedule.events), or where the
next segment starts or the run ends if that never came (a stop, an abort).

A hold's figure is defined once, here (`settled_start`, `settled_mean`): the mean of the
finite samples from `settled_start(t0, t1)` to the hold's end. run.json's hold figures
(`twin_tip_radius_m`, `twin_verticality_m`: `HoldCurves.end`, taken by
rigd.service.recorded.RecordedRun.camera_hold) and the ones read back from a recording
(rigd.plots.curves.hold_point, for runs whose run.json has none) both use it."""
from __future__ import annotations

import itertools
from collections import deque

from rigd.schedule.events import SEGMENT_DONE, SEGMENT_START, SETTLED_FRACTION

MAX_SAMPLES = 400_000          # a hold's twin samples kept (over an hour at 100 Hz); older ones go


def settled_start(t0: float, t1: float, settled_fraction: float = SETTLED_FRACTION) -> float:
    """Where a hold from t0 to t1 counts as settled: its last `settled_fraction`."""
    return t1 - settled_fraction * (t1 - t0)


def settled_mean(values) -> float | None:
    """The mean of a settled part's finite values, or None when it has none."""
    finite = [v for v in values if v == v and abs(v) != float("inf")]
    return sum(finite) / len(finite) if finite else None


class HoldCurves:
    def __init__(self, settled_fraction: float = SETTLED_FRACTION):
        self.settled_fraction = settled_fraction
        self.points: list[dict] = []
        self.last: dict | None = None       # the point of the hold that ended last (None: none since taken)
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
        cut = settled_start(t0, t, self.settled_fraction)
        # on the control thread (events come from the loop): walk back only over the settled
        # part, not the whole hold
        settled = list(itertools.takewhile(lambda s: s[0] >= cut, reversed(self._samples)))
        self._samples.clear()
        if not settled:
            return None
        point = {"segment": segment, "speed_rad_s": settled_mean(s[1] for s in settled),
                 "tip_radius_m": settled_mean(s[2] for s in settled),
                 "verticality_m": settled_mean(s[3] for s in settled)}
        if None in point.values():             # nothing finite to show
            return None
        self.points.append(point)
        self.last = point
        return point

    def take(self, segment: str) -> dict | None:
        """The point of hold `segment` if it is the one that ended last and was not taken yet."""
        point, self.last = self.last, None
        return point if point is not None and point["segment"] == segment else None
