"""Fault injection for simulated rigs (contract of `rigd sim --fault`).

  garbage=RATE            fraction of bytes (both directions) replaced by random ones
  drop=RATE               fraction of bytes (both directions) lost
  unplug=AT_S:FOR_S       the device vanishes (pty closed, link removed) and comes back
  tach-dropout=AT_S:FOR_S no tach edges
  stall=AT_S:FOR_S        locked rotor
  sag=AT_S:FOR_S:VOLTS    supply at VOLTS
Times are seconds of device (simulated) time.
"""
from __future__ import annotations

import random
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Window:
    at_s: float
    for_s: float
    value: float | None = None

    def active(self, t: float) -> bool:
        return self.at_s <= t < self.at_s + self.for_s


@dataclass
class Faults:
    garbage: float = 0.0
    drop: float = 0.0
    unplug: list[Window] = field(default_factory=list)
    tach_dropout: list[Window] = field(default_factory=list)
    stall: list[Window] = field(default_factory=list)
    sag: list[Window] = field(default_factory=list)
    seed: int = 1

    def __post_init__(self):
        self._rng = random.Random(self.seed)

    @classmethod
    def parse(cls, specs: list[str], seed: int = 1) -> "Faults":
        f = cls(seed=seed)
        for spec in specs:
            name, _, arg = spec.partition("=")
            try:
                if name in ("garbage", "drop"):
                    rate = float(arg)
                    if not 0 <= rate <= 1:
                        raise ValueError("RATE must be within 0..1")
                    setattr(f, name, rate)
                elif name in ("unplug", "tach-dropout", "stall", "sag"):
                    parts = [float(x) for x in arg.split(":")]
                    want = 3 if name == "sag" else 2
                    if len(parts) != want:
                        raise ValueError("expected AT_S:FOR_S" + (":VOLTS" if name == "sag" else ""))
                    if parts[0] < 0 or parts[1] <= 0:
                        raise ValueError("AT_S must be >= 0 and FOR_S > 0")
                    getattr(f, name.replace("-", "_")).append(Window(*parts))
                else:
                    raise ValueError("unknown fault (garbage, drop, unplug, tach-dropout, stall, sag)")
            except ValueError as exc:
                raise ValueError(f"--fault {spec}: {exc}") from None
        f._rng = random.Random(seed)
        return f

    def corrupt(self, data: bytes) -> bytes:
        """Apply the byte faults to data crossing the link."""
        if not data or (self.garbage <= 0 and self.drop <= 0):
            return data
        out = bytearray()
        rng = self._rng
        for b in data:
            if self.drop and rng.random() < self.drop:
                continue
            if self.garbage and rng.random() < self.garbage:
                b = rng.randrange(256)
            out.append(b)
        return bytes(out)

    def unplugged(self, t: float) -> bool:
        return any(w.active(t) for w in self.unplug)

    def tach_lost(self, t: float) -> bool:
        return any(w.active(t) for w in self.tach_dropout)

    def stalled(self, t: float) -> bool:
        return any(w.active(t) for w in self.stall)

    def supply(self, t: float, nominal: float) -> float:
        for w in self.sag:
            if w.active(t):
                return w.value
        return nominal
