"""Fault injection for simulated rigs (contract of `rigd sim --fault`).

  garbage=RATE            fraction of bytes (both directions) replaced by random ones
  drop=RATE               fraction of bytes (both directions) lost
  unplug=AT_S:FOR_S       the device vanishes (pty closed, link removed) and comes back
  tach-dropout=AT_S:FOR_S no tach edges
  tach-chatter=AT_S:FOR_S:RATE_HZ
                          spurious extra tach edges, RATE_HZ a second evenly spaced from AT_S
                          (a laser tach on a shiny arm), besides the real ones. rigd rides
                          through up to 2 spurious edges in 8 marker intervals and trips "tach
                          chatter" at 3: at 15 rad/s with one marker (2.39 edges/s) 0.5 Hz rode
                          through 55 s (true speed -2.4/+0.7 %), 0.75 Hz tripped within 3 s
  stall=AT_S:FOR_S        locked rotor
  sag=AT_S:FOR_S:VOLTS    supply at VOLTS
  estop=AT_S:FOR_S        the e-stop input is open (switch pressed, wire broken) meanwhile
  reset=AT_S              the MCU resets (as by USB DTR) once, at AT_S
  mute=AT_S:FOR_S         the rig neither hears the host nor sends
                          anything meanwhile, while its clock, watchdog and motor run on (a hung
                          USB bridge; what a rig frozen mid-run looks like from the host)
  misreport=PARAM         virtual rig only: every RIG_PARAM_VALUE for PARAM reports the value
                          in force + 1 (PARAM: watchdog_ms, telemetry_hz, min_edge_us,
                          max_duty, pwm_hz, markers_per_rev, overspeed_us)
Times are seconds of simulated time since the simulation started (the plant's clock, 1 ms
a slice); an MCU reset sets the MCU's own clock back to 0 but not this one. Every fault
may be given more than once.
The device-level faults (estop, reset) are applied by whatever drives the device
(sim.pty_server) through the device's set_estop_input() and reset(): `apply_to_device`.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

from rigd.link import rigd_mavlink as mav

# misreport names: the RIG_PARAM names, lower case, without the prefix
PARAM_NAMES = {name: getattr(mav, "RIG_PARAM_" + name.upper())
               for name in ("watchdog_ms", "telemetry_hz", "min_edge_us", "max_duty", "pwm_hz",
                            "markers_per_rev", "overspeed_us")}
KINDS = ("garbage", "drop", "unplug", "tach-dropout", "tach-chatter", "stall", "sag", "estop", "reset", "misreport", "mute")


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
    tach_chatter: list[Window] = field(default_factory=list)     # value: spurious edges a second
    stall: list[Window] = field(default_factory=list)
    sag: list[Window] = field(default_factory=list)
    estop: list[Window] = field(default_factory=list)
    reset: list[float] = field(default_factory=list)
    misreport: set[int] = field(default_factory=set)     # RIG_PARAM ids
    mute: list[Window] = field(default_factory=list)
    seed: int = 1

    def __post_init__(self):
        self._rng = random.Random(self.seed)
        self._estop_applied = False
        self._resets_done = 0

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
                elif name in ("unplug", "tach-dropout", "tach-chatter", "stall", "sag", "estop", "mute"):
                    third = {"sag": ":VOLTS", "tach-chatter": ":RATE_HZ"}.get(name, "")
                    want = 3 if third else 2
                    form = "AT_S:FOR_S" + third
                    try:
                        parts = [float(x) for x in arg.split(":")]
                    except ValueError:
                        raise ValueError(f"expected {form} (numbers)") from None
                    if len(parts) != want:
                        raise ValueError(f"expected {form}")
                    if not (parts[0] >= 0 and parts[1] > 0):
                        raise ValueError("AT_S must be >= 0 and FOR_S > 0")
                    if name == "tach-chatter" and not 0 < parts[2] <= 1000:
                        raise ValueError("RATE_HZ must be within 0..1000 (exclusive of 0)")
                    getattr(f, name.replace("-", "_")).append(Window(*parts))
                elif name == "reset":
                    try:
                        at = float(arg)
                    except ValueError:
                        raise ValueError("expected AT_S (seconds, a number)") from None
                    if not at >= 0 or at == float("inf"):
                        raise ValueError("AT_S must be a finite number >= 0")
                    f.reset.append(at)
                elif name == "misreport":
                    if arg not in PARAM_NAMES:
                        raise ValueError(f"unknown parameter {arg!r} (one of {', '.join(PARAM_NAMES)})")
                    f.misreport.add(PARAM_NAMES[arg])
                else:
                    raise ValueError(f"unknown fault ({', '.join(KINDS)})")
            except ValueError as exc:
                raise ValueError(f"--fault {spec}: {exc}") from None
        f.reset.sort()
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

    def chatter_edges(self, t0: float, t1: float) -> list[float]:
        """Times of the spurious tach edges in [t0, t1), in order."""
        out = []
        for w in self.tach_chatter:
            lo, hi = max(t0, w.at_s), min(t1, w.at_s + w.for_s)
            k = math.ceil((lo - w.at_s) * w.value - 1e-9)
            while (t := w.at_s + k / w.value) < hi:
                out.append(t)
                k += 1
        return sorted(out)

    def stalled(self, t: float) -> bool:
        return any(w.active(t) for w in self.stall)

    def muted(self, t: float) -> bool:
        return any(w.active(t) for w in self.mute)

    def estop_open(self, t: float) -> bool:
        return any(w.active(t) for w in self.estop)

    def supply(self, t: float, nominal: float | None = None) -> float | None:
        """The sagged supply voltage at t, else `nominal` (None: the plant's own)."""
        for w in self.sag:
            if w.active(t):
                return w.value
        return nominal

    def apply_to_device(self, device, t: float) -> None:
        """Drive the device-level faults at simulated time t (call before each slice):
        the e-stop input follows its windows, each reset happens once when its time comes."""
        if self.estop or self._estop_applied:
            open_ = self.estop_open(t)
            if open_ != self._estop_applied:
                device.set_estop_input(open_)
                self._estop_applied = open_
        while self._resets_done < len(self.reset) and self.reset[self._resets_done] <= t:
            self._resets_done += 1
            device.reset()


class FaultDriven:
    """A device with its device-level faults (estop, reset) applied before each of its 1 ms
    slices, on the simulated clock: for whoever steps a device itself (rigd's in-process
    lockstep sessions). sim.pty_server applies them for a plain device it serves."""

    SLICE_S = 1e-3

    def __init__(self, device, faults: Faults):
        self.device = device
        self.faults = faults
        self.slices = 0

    def __getattr__(self, name):                  # time_s, write, read, plant, close, ...
        return getattr(self.device, name)

    def slice(self) -> None:
        self.faults.apply_to_device(self.device, self.slices * self.SLICE_S)
        self.device.slice()
        if self.faults.muted(self.slices * self.SLICE_S):
            self.device.read()                    # what it sent meanwhile never arrives
        self.slices += 1

    def write(self, data: bytes) -> None:
        if not self.faults.muted(self.slices * self.SLICE_S):
            self.device.write(data)

    def step(self, dt: float) -> None:
        for _ in range(max(1, int(round(dt / self.SLICE_S)))):
            self.slice()
