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

import errno
import os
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


# the open writers by absolute path, so that the run that owns a path can ask after its link
# log (rigd.service.recorded): a writer that failed stays here, so its error is never lost
_WRITERS: dict[str, "TlogWriter"] = {}
_CHECK_S = 1.0                    # how often (on its clock) a writer checks that its file is still at its path


def writer_at(path: str | Path) -> "TlogWriter | None":
    """The writer of the .tlog at `path` in this process (one that failed included), or None."""
    return _WRITERS.get(os.path.abspath(path))


class TlogWriter:
    def __init__(self, path: str | Path, clock: Callable[[], float] | None = None):
        """`clock()`: seconds since the epoch for each frame (default the wall clock)."""
        self.path = Path(path)
        self.clock = clock or time.time
        self._fh = open(self.path, "ab", buffering=0)   # unbuffered: nothing lost on a crash
        self._lock = threading.Lock()
        self.frames = 0
        # what stopped it: (the OSError, what it was doing), for the run to name (rigd.record.storage)
        self.error: tuple[OSError, str] | None = None
        self._next_check = self.clock() + _CHECK_S
        self._key = os.path.abspath(self.path)
        _WRITERS[self._key] = self

    def write(self, frame: bytes, t: float | None = None) -> None:
        """Raises OSError when the frame cannot land in the file at `path` (the disk full,
        the file deleted or replaced under it): `error` says why."""
        now = self.clock() if t is None else t
        stamp = int(round(now * 1e6))
        with self._lock:
            try:
                # on the writer's clock (a simulated run's is device time); a clock set back
                # by more than a check's period starts the count again
                if not self._next_check - 2 * _CHECK_S <= now < self._next_check:
                    self._next_check = now + _CHECK_S
                    self._check_file()
                self._fh.write(struct.pack(">Q", stamp) + frame)
            except OSError as exc:
                self._failed(exc, f"writing {self.path.name}")
                raise
            self.frames += 1

    def _check_file(self) -> None:
        # writes to a deleted file succeed and are lost: compare the open file with the path's
        try:
            same = os.stat(self.path).st_ino == os.fstat(self._fh.fileno()).st_ino
        except FileNotFoundError:
            same = False
        if not same:
            raise FileNotFoundError(errno.ENOENT, f"{self.path.name} was deleted under the link log")

    def _failed(self, exc: OSError, what: str) -> None:
        if self.error is None:
            self.error = (exc, what)

    def rotate(self, archive: str | Path) -> None:
        """Rename the file to `archive` and go on in a fresh one at `path`, under the lock (no
        frame split or lost). OSError (with `error` set) if either step fails; the writer then
        goes on in the file it had."""
        archive = Path(archive)
        with self._lock:
            try:
                if self._fh.closed:         # its link closed it, or dropped it after a fault
                    raise OSError(errno.EBADF, f"{self.path.name} is closed: nothing to rotate")
                self._check_file()
                os.replace(self.path, archive)
            except OSError as exc:
                self._failed(exc, f"renaming {self.path.name} to {archive.name}")
                raise
            try:
                fresh = open(self.path, "ab", buffering=0)
            except OSError as exc:
                self._failed(exc, f"opening a fresh {self.path.name}")
                raise
            old, self._fh = self._fh, fresh
        try:
            old.close()
        except OSError:
            pass                          # its frames are written; nothing buffered to lose

    def close(self) -> None:
        """Never raises (nothing is buffered: every frame went out as it came)."""
        with self._lock:
            try:
                self._fh.close()
            except OSError as exc:
                self._failed(exc, f"closing {self.path.name}")
        if self.error is None and _WRITERS.get(self._key) is self:
            del _WRITERS[self._key]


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
