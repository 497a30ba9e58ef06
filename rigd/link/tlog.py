"""The MAVLink ecosystem's .tlog: each frame preceded by its 8-byte big-endian time in
microseconds since the epoch. Frames in both directions go here, as sent and as received,
so pymavlink's mavlogdump.py and MAVExplorer read it."""
from __future__ import annotations

import struct
import threading
import time
from pathlib import Path


class TlogWriter:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._fh = open(self.path, "ab", buffering=0)   # unbuffered: nothing lost on a crash
        self._lock = threading.Lock()
        self.frames = 0

    def write(self, frame: bytes, t: float | None = None) -> None:
        stamp = int((time.time() if t is None else t) * 1e6)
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
