"""The host's e-stop latch, kept on disk so that it outlives the process that set it.

An Arduino resets when its port is opened (DTR), and its own latch with it; a daemon that
restarts forgets what it held in memory. So an e-stop is also written here, one small file
per serial port under $XDG_STATE_HOME/rigd/estop/ (default ~/.local/state/rigd/estop/): a
`rigd serve` or `rigd run --port` that finds it re-asserts the e-stop on the rig before
anything else and refuses motion until clear-estop (then arm). A simulated rig (--sim) is a
new rig each time: it has no file.
"""
from __future__ import annotations

import json
import os
import re
import tempfile
import time
from pathlib import Path


def state_dir() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "rigd" / "estop"


class HostEstopLatch:
    def __init__(self, path: Path):
        self.path = Path(path)

    @classmethod
    def for_port(cls, port: str) -> "HostEstopLatch":
        """The latch of the rig on `port`: its resolved path (a by-id link and its tty are one
        rig), except a pseudo-terminal's (/dev/pts/N is handed to whatever opens one next: a
        simulated rig is the link's own path)."""
        real = os.path.realpath(port)
        if real.startswith("/dev/pts/"):
            real = os.path.abspath(port)
        return cls(state_dir() / (re.sub(r"[^A-Za-z0-9._-]+", "_", real).strip("_") + ".json"))

    def read(self) -> dict | None:
        """{"since": wall time, "cause": words} when latched, else None (an unreadable file
        counts as latched: the safe reading)."""
        try:
            data = json.loads(self.path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            return {"since": None, "cause": f"latch file {self.path} unreadable ({exc})"}
        return data if isinstance(data, dict) else {"since": None, "cause": "latch file malformed"}

    @property
    def latched(self) -> bool:
        return self.read() is not None

    def describe(self) -> str:
        data = self.read()
        if data is None:
            return "not latched"
        since = data.get("since")
        when = time.strftime(" since %Y-%m-%d %H:%M:%S", time.localtime(since)) if isinstance(since, (int, float)) else ""
        return f"e-stop latched on the host{when} ({data.get('cause') or 'e-stop'}; {self.path})"

    def set(self, cause: str) -> str | None:
        """Latch (atomically); None, or why it could not be kept on disk."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # a temporary file of its own (two threads may latch at once), synced before the
            # rename: the latch must be on the disk, not in a cache, when the power goes
            fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=self.path.name, suffix=".tmp")
            try:
                with os.fdopen(fd, "w") as fh:
                    fh.write(json.dumps({"since": time.time(), "cause": cause}))
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, self.path)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
            return None
        except OSError as exc:
            return f"the e-stop latch could not be kept on disk ({self.path}: {exc.strerror or exc})"

    def clear(self) -> str | None:
        try:
            self.path.unlink(missing_ok=True)
            return None
        except OSError as exc:
            return f"the e-stop latch file could not be removed ({self.path}: {exc.strerror or exc})"
