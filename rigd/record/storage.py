"""Storage faults of a run's files (run.rrd, link.tlog, run.json, rotation): an OSError there
(ENOSPC, EIO, EROFS, a file deleted under it) or a Rerun file writer that gave up becomes one
line naming the cause, "storage: no space left on device writing run.rrd", latched where it
happened (any thread) and raised as a RunAborted on the control loop's thread at its next
tick (rigd.service.recorded). Nothing raises past the recording boundary."""
from __future__ import annotations

import os
import shutil
import threading
from pathlib import Path

# below this, a writer's failure is put down to the full disk (a Rerun chunk is a few kB)
FULL_BYTES = 1 << 20


def describe(exc: BaseException, what: str) -> str:
    """One line: "storage: <the OS's reason, in lower case> <what>" (an OSError raised with
    words of its own, "link.tlog was deleted under the link log", says them instead)."""
    if isinstance(exc, OSError) and exc.errno is not None:
        plain = os.strerror(exc.errno)
        if exc.strerror and exc.strerror != plain:
            return f"storage: {exc.strerror}"
        return f"storage: {plain.lower()} {what}"
    text = (str(exc).splitlines() or [""])[0] or type(exc).__name__
    return f"storage: {text} {what}"


def free_bytes(path: Path) -> int | None:
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return None


def writer_failed(path: Path, exc: BaseException) -> str:
    """Why a writer that does not say (Rerun's "File-writer thread shut down prematurely")
    stopped writing `path`: the file gone, the disk full, else its own words."""
    path = Path(path)
    if not path.exists():
        return f"storage: {path.name} was deleted under the recording"
    free = free_bytes(path.parent)
    if free is not None and free < FULL_BYTES:
        return f"storage: no space left on device writing {path.name}"
    return describe(exc, f"writing {path.name}")


class FaultLatch:
    """The first storage fault of a run, in one line; set from any thread, read every tick."""

    def __init__(self):
        self.cause: str | None = None
        self._lock = threading.Lock()

    def report(self, cause: str) -> None:
        with self._lock:
            if self.cause is None:
                self.cause = cause
