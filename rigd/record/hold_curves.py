"""Live points for the curves against speed: one per hold segment, the mean speed, twin tip
radius and verticality over the hold's settled last half (as `rigd plot curves` takes them
from the recording afterwards, rigd/plots/curves.py). Fed from the recording's own sample
stream; a hold ends where the next segment starts or the run ends."""
from __future__ import annotations

import re
from collections import deque

_SEGMENT = re.compile(r"^segment (\S+) \((\w+)\)$")
MAX_SAMPLES = 400_000          # a hold's twin samples kept (over an hour at 100 Hz); older ones go


class HoldCurves:
    def __init__(self, settled_fraction: float = 0.5):
        self.settled_fraction = settled_fraction
        self.points: list[dict] = []
        self._hold: tuple[str, float] | None = None        # (segment path, start t)
        self._samples: deque = deque(maxlen=MAX_SAMPLES)  # (t, speed, tip radius, verticality)

    def add(self, t: float, speed: float, tip_radius_m: float, verticality_m: float) -> None:
        if self._hold is not None:
            self._samples.append((t, speed, tip_radius_m, verticality_m))

    def on_event(self, t: float, text: str) -> dict | None:
        """A segment event: ends the hold in progress (its point, or None) and starts the next."""
        m = _SEGMENT.match(text)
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
        settled = [s for s in self._samples if s[0] >= cut]
        self._samples.clear()
        if not settled:
            return None
        n = len(settled)
        point = {"segment": segment, "speed_rad_s": sum(s[1] for s in settled) / n,
                 "tip_radius_m": sum(s[2] for s in settled) / n, "verticality_m": sum(s[3] for s in settled) / n}
        self.points.append(point)
        return point
