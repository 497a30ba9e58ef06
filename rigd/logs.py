"""Logging for every `rigd` command: -v (info), -vv (debug), -q (errors only).

Under systemd (JOURNAL_STREAM names our stderr) each line carries its syslog priority as
a `<N>` prefix, which journald turns into the entry's level: `journalctl -u rigd -p warning`
then shows warnings and worse."""
from __future__ import annotations

import logging
import os
import sys

_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


class JournalFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        prio = _PRIORITY.get(record.levelno, 6)
        return "\n".join(f"<{prio}>{line}" for line in super().format(record).splitlines() or [""])


def to_journal(stream=None) -> bool:
    """True when `stream` (stderr) is the journal stream systemd gave us."""
    spec = os.environ.get("JOURNAL_STREAM", "")
    try:
        dev, ino = (int(x) for x in spec.split(":"))
        st = os.fstat((stream or sys.stderr).fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


def level_for(verbosity: int) -> int:
    if verbosity <= -1:
        return logging.ERROR
    return {0: logging.WARNING, 1: logging.INFO}.get(verbosity, logging.DEBUG)


def setup(verbosity: int = 0, stream=None) -> None:
    stream = stream or sys.stderr
    handler = logging.StreamHandler(stream)
    fmt = "%(name)s: %(message)s" if verbosity < 2 else "%(asctime)s %(name)s %(levelname)s: %(message)s"
    handler.setFormatter(JournalFormatter(fmt) if to_journal(stream) else logging.Formatter(fmt))
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_rigd", False):
            root.removeHandler(h)
    handler._rigd = True
    root.addHandler(handler)
    root.setLevel(level_for(verbosity))
