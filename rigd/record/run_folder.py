"""A run folder: run.rrd (Rerun), link.tlog (all traffic), run.json (what ran, how it ended).

run.json is written at the start with "status": "running" and rewritten at the end; a run
whose process died keeps "running", and the next run in the same root marks it
"interrupted" (its .rrd stays readable up to the last flushed batch).
"""
from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path

from rigd import __version__

DEFAULT_ROOT = Path(os.environ.get("XDG_DATA_HOME", Path.home() / ".local" / "share")) / "rigd" / "runs"


def finalize_unfinished(root: Path) -> list[Path]:
    fixed = []
    for meta in root.glob("*/run.json"):
        try:
            data = json.loads(meta.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if data.get("status") == "running":
            data["status"] = "interrupted"
            data["ended"] = "the process stopped without closing the run (killed?)"
            data["finalized_at"] = time.time()
            meta.write_text(json.dumps(data, indent=2))
            fixed.append(meta.parent)
    return fixed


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
        self.meta = {"status": "running", "name": name, "software_version": __version__,
                     "start_wall": time.time(), **meta}
        self._write()

    @property
    def rrd(self) -> Path:
        return self.path / "run.rrd"

    @property
    def tlog(self) -> Path:
        return self.path / "link.tlog"

    def _write(self) -> None:
        tmp = self.path / "run.json.tmp"
        tmp.write_text(json.dumps(self.meta, indent=2, default=str))
        tmp.replace(self.path / "run.json")        # atomic: never a half-written file

    def update(self, **fields) -> None:
        self.meta.update(fields)
        self._write()

    def close(self, ended: str, **fields) -> None:
        self.meta.update(status="completed" if ended == "completed" else "aborted", ended=ended,
                         end_wall=time.time(), **fields)
        self._write()
