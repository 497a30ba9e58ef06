"""The MAVLink ecosystem's .tlog: each frame preceded by its 8-byte big-endian time in
microseconds since the epoch. Frames in both directions go here, as sent and as received,
so pymavlink's mavlogdump.py and MAVExplorer read it (`rigd-mavlogdump link.tlog`, or
`rigd tlog`).

Whose time: the writer takes a clock (seconds since the epoch). On a real rig it is the wall
clock, the format's own convention: the device and the PC run at the same rate there, the
MCU's clock restarts at every reset (and knows nothing of the frames the PC sends), and a
wall-clock tlog lines up with every other log of the day. In a simulated run on virtual
time the wall clock is wrong: 400 s of device time pass in 25 s of it. There the clock is
`simulated_clock()`: the simulation's time, anchored to the wall clock at the start, so the
tlog spans the run's device time and its dates are still the day's."""
from __future__ import annotations

import struct
import threading
import time
from pathlib import Path
from typing import Callable


def simulated_clock(sim_time_s: Callable[[], float]) -> Callable[[], float]:
    """A tlog clock on simulated time: the wall clock at this call, plus the simulated
    seconds that `sim_time_s()` has advanced since."""
    wall0, sim0 = time.time(), sim_time_s()
    return lambda: wall0 + (sim_time_s() - sim0)


class TlogWriter:
    def __init__(self, path: str | Path, clock: Callable[[], float] | None = None):
        """`clock()`: seconds since the epoch for each frame (default the wall clock)."""
        self.path = Path(path)
        self.clock = clock or time.time
        self._fh = open(self.path, "ab", buffering=0)   # unbuffered: nothing lost on a crash
        self._lock = threading.Lock()
        self.frames = 0

    def write(self, frame: bytes, t: float | None = None) -> None:
        stamp = int(round((self.clock() if t is None else t) * 1e6))
        with self._lock:
            self._fh.write(struct.pack(">Q", stamp) + frame)
            self.frames += 1

    def close(self) -> None:
        with self._lock:
            self._fh.close()


def register_with_pymavlink() -> str:
    """Make the generated dialect importable by pymavlink's tools as dialect "rigd", so that
    mavutil.mavlink_connection(tlog, dialect="rigd") and mavlogdump.py --dialect rigd read
    a rigd .tlog. Returns the dialect name."""
    import importlib
    import os
    import sys

    from rigd.link import rigd_mavlink
    os.environ["MAVLINK20"] = "1"
    for wire in ("v10", "v20"):
        package = importlib.import_module(f"pymavlink.dialects.{wire}")
        sys.modules[f"pymavlink.dialects.{wire}.rigd"] = rigd_mavlink
        setattr(package, "rigd", rigd_mavlink)
    return "rigd"
