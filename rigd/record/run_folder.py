"""A run folder: run.rrd (Rerun), link.tlog (all traffic), run.json (what ran, how it ended).

run.json is written at the start with "status": "running" and rewritten at the end; a run
whose process died keeps "running", and the next run in the same root marks it
"interrupted" (its .rrd stays readable up to the last flushed batch).

A live run holds an exclusive fcntl.flock on `run.lock` in its folder from before run.json
exists until it is closed; the kernel drops the lock when the process dies (kill -9
included). `finalize_unfinished` marks a "running" run interrupted only when it can take
that lock itself, so another process's live run is never touched. (A folder without
run.lock, from an older rigd, counts as dead.)

Segments (the daemon's recordings, see rigd.service.recorded): the live segment is always
run.rrd + link.tlog; a rotation renames them to run.NNNN.rrd + link.NNNN.tlog (NNNN counts
up from 0001) and starts fresh ones. `recording_files()` lists a folder's .rrd in time
order; `enforce_budget()` removes the oldest archived pairs first until the folder's
recordings fit the budget (the live segment is never removed).

Storage faults (rigd.record.storage): run.json is always replaced whole (written beside it,
then os.replace). A write that fails during the run is latched in `faults` (the run trips at
its next tick), never raised. Room for the final state is kept from the start: run.json.reserve,
preallocated, is overwritten in place with the final run.json and renamed over it, so a disk
that another writer filled still takes the run's last word. close() never raises; what it
could not write is in `final_error`. The final run.json lists the files that exist (`files`).
"""
from __future__ import annotations

import fcntl
import json
import os
import re
import threading
import time
from pathlib import Path

from rigd import __version__
from rigd.record.storage import FaultLatch, describe

DEFAULT_ROOT = Path(os.environ.get("XDG_DATA_HOME", Path.home() / ".local" / "share")) / "rigd" / "runs"


LOCK_NAME = "run.lock"
RESERVE_NAME = "run.json.reserve"
RESERVE_BYTES = 1 << 20      # a daemon's final run.json with hundreds of segments is ~100 kB


def _replace_json(folder: Path, data: dict, final: bool = False) -> None:
    """run.json replaced whole (never half-written). `final`: through the reserve, which
    needs no new space (its blocks are allocated), else a plain temporary file."""
    text = json.dumps(data, indent=2, default=str).encode()
    reserve = folder / RESERVE_NAME
    try:
        room = reserve.stat().st_size if final else 0
    except FileNotFoundError:
        room = 0
    if len(text) <= room:
        with open(reserve, "r+b") as fh:          # in place: no truncation before the write
            fh.write(text)
            fh.truncate()
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(reserve, folder / "run.json")
        return
    if final:
        try:
            reserve.unlink()                      # too small to hold it: its room helps the write
        except FileNotFoundError:
            pass
    tmp = folder / "run.json.tmp"
    try:
        tmp.write_bytes(text)
        tmp.replace(folder / "run.json")
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise


def _try_lock(path: Path):
    """An open file holding an exclusive flock on `path`, or None if another holds it."""
    fh = open(path, "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.close()
        return None
    return fh


def is_live(folder: Path) -> bool:
    """True while some process holds the run's lock."""
    lock = Path(folder) / LOCK_NAME
    if not lock.exists():
        return False
    fh = _try_lock(lock)
    if fh is None:
        return True
    fh.close()
    return False


def finalize_unfinished(root: Path) -> list[Path]:
    """Mark dead "running" runs interrupted (never a live one: see the module's docstring)."""
    fixed = []
    for meta in root.glob("*/run.json"):
        try:
            data = json.loads(meta.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if data.get("status") != "running":
            continue
        lock = meta.parent / LOCK_NAME
        held = _try_lock(lock) if lock.exists() else None
        if lock.exists() and held is None:
            continue                                  # live: its process holds the lock
        try:
            data["status"] = "interrupted"
            data["ended"] = "the process stopped without closing the run (killed?)"
            data["finalized_at"] = time.time()
            _replace_json(meta.parent, data, final=True)     # its reserve, where it left one
            fixed.append(meta.parent)
        finally:
            if held is not None:
                held.close()
    return fixed


_SEGMENT = re.compile(r"^run\.(\d{4,})\.rrd$")


def recording_files(folder: Path) -> list[Path]:
    """The folder's .rrd segments, oldest first, the live run.rrd last."""
    folder = Path(folder)
    archived = sorted((int(m.group(1)), p) for p in folder.glob("run.*.rrd") if (m := _SEGMENT.match(p.name)))
    live = [folder / "run.rrd"] if (folder / "run.rrd").exists() else []
    return [p for _, p in archived] + live


def segment_paths(folder: Path, index: int) -> tuple[Path, Path]:
    """(rrd, tlog) names of archived segment `index`."""
    return Path(folder) / f"run.{index:04d}.rrd", Path(folder) / f"link.{index:04d}.tlog"


def recordings_bytes(folder: Path) -> int:
    total = 0
    for p in list(Path(folder).glob("*.rrd")) + list(Path(folder).glob("*.tlog")):
        try:
            total += p.stat().st_size
        except FileNotFoundError:
            pass
    return total


def enforce_budget(folder: Path, budget_bytes: int) -> list[int]:
    """Remove archived segments, oldest first, until the folder's .rrd + .tlog total is
    within `budget_bytes` (the live segment stays even if it alone exceeds it). Returns
    the indices removed."""
    folder = Path(folder)
    archived = sorted(int(m.group(1)) for p in folder.glob("run.*.rrd") if (m := _SEGMENT.match(p.name)))
    archived += [i for i in sorted(int(p.name.split(".")[1]) for p in folder.glob("link.*.tlog")
                                   if p.name.split(".")[1].isdigit()) if i not in archived]
    archived = sorted(set(archived))
    total, removed = recordings_bytes(folder), []
    for index in archived:
        if total <= budget_bytes:
            break
        for p in segment_paths(folder, index):
            try:
                total -= p.stat().st_size
                p.unlink()
            except FileNotFoundError:
                pass
        removed.append(index)
    return removed


class RunFolder:
    def __init__(self, root: str | Path, name: str, meta: dict):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.recovered = finalize_unfinished(self.root)
        slug = re.sub(r"[^A-Za-z0-9]+", "-", name).strip("-")[:40] or "run"
        stamp = time.strftime("%Y%m%d-%H%M%S")
        path = self.root / f"{stamp}-{slug}"
        k = 1
        while path.exists():
            k += 1
            path = self.root / f"{stamp}-{slug}-{k}"
        path.mkdir()
        self.path = path
        self._lock = _try_lock(path / LOCK_NAME)     # held for the life of the run
        self.faults = FaultLatch()          # the run's first storage fault (any of its files)
        self.final_error: str | None = None  # why the final run.json could not be written
        self._write_lock = threading.Lock()  # the loop and the recording thread both update it
        self.meta = {"status": "running", "name": name, "software_version": __version__,
                     "start_wall": time.time(), **meta}
        # at the start a failure raises: nothing has moved yet
        _replace_json(self.path, self.meta)
        with open(self.path / RESERVE_NAME, "wb") as fh:
            os.posix_fallocate(fh.fileno(), 0, RESERVE_BYTES)

    @property
    def rrd(self) -> Path:
        return self.path / "run.rrd"

    @property
    def tlog(self) -> Path:
        return self.path / "link.tlog"

    def _write(self, final: bool = False) -> None:
        with self._write_lock:
            _replace_json(self.path, self.meta, final)

    def update(self, **fields) -> None:
        """Never raises: a failed write is latched in `faults` (the run trips on it)."""
        self.meta.update(fields)
        try:
            self._write()
        except OSError as exc:
            self.faults.report(describe(exc, "writing run.json"))

    def files(self) -> dict[str, int]:
        """The run's recordings that exist, name -> bytes."""
        out = {}
        for p in sorted(self.path.iterdir()):
            if p.suffix in (".rrd", ".tlog", ".rbl"):
                try:
                    out[p.name] = p.stat().st_size
                except FileNotFoundError:
                    pass
        return out

    def close(self, ended: str, **fields) -> None:
        """The final run.json, through the reserve; never raises (see the module docstring)."""
        fields.setdefault("status", "completed" if ended == "completed" else "aborted")
        if self.faults.cause is not None:
            fields.setdefault("storage_fault", self.faults.cause)
        try:
            fields["files"] = self.files()
        except OSError as exc:
            fields["files"] = f"not listed: {describe(exc, 'listing the run folder')}"
        self.meta.update(ended=ended, end_wall=time.time(), **fields)
        try:
            self._write(final=True)
        except OSError as exc:
            self.final_error = describe(exc, "writing the final run.json")
        self.release()

    def release(self) -> None:
        """Drop the live-run lock (close() does; a process that dies drops it too)."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None
