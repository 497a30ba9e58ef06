"""Where a picture, a page or a table goes, checked before any work: a file (not a folder)
in a folder that exists and takes a file, of the right kind, and never one of a run folder's
own files (run.json, the recordings, the link log)."""
from __future__ import annotations

import re
import tempfile
from pathlib import Path

from rigd.config import ConfigError

_RUN_FILES = re.compile(r"^(run\.json|run\.lock|blueprint\.rbl|run(\.\d+)?\.rrd|link(\.\d+)?\.tlog)$")


def check_output(out: str | Path, flag: str, suffixes: tuple[str, ...] = (), run_dirs=()) -> Path:
    """`out` checked for `flag` (e.g. "-o"); `suffixes`: the kinds allowed (".png"); `run_dirs`:
    folders whose own files must not be overwritten. Raises ConfigError (one line)."""
    out = Path(out)
    if out.is_dir():
        raise ConfigError(f"{flag} {out}: is a folder; give a file's name")
    if suffixes and out.suffix.lower() not in suffixes:
        raise ConfigError(f"{flag} {out}: must end in {' or '.join(suffixes)}")
    for d in run_dirs:
        if out.resolve().parent == Path(d).resolve() and _RUN_FILES.match(out.name):
            raise ConfigError(f"{flag} {out}: is the run folder's own {out.name}; refusing to overwrite it")
    parent = out.parent
    if not parent.is_dir():
        why = "is not a folder" if parent.exists() else "does not exist"
        raise ConfigError(f"{flag} {out}: cannot write there: {parent} {why}")
    try:     # tried, not guessed from permissions: root passes every access check
        with tempfile.NamedTemporaryFile(dir=parent, prefix=f".{out.name}.", suffix=".tmp"):
            pass
    except OSError as exc:
        raise ConfigError(f"{flag} {out}: cannot write there ({exc.strerror or exc})") from None
    return out
