"""The job history for the page: the run folders under the daemon's root as `rigd runs` lists
them (newest first here), each daemon session's jobs from its run.json, its recordings for
download, and its report: `rigd report`, made in a child process of its own at low priority
when asked for (never in the daemon's process, where drawing would take the interpreter from
the control loop), one at a time, and kept until the run's run.json changes."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
from pathlib import Path
from urllib.parse import quote

LISTED = 50                 # the newest run folders the page lists
REPORT_TIMEOUT_S = 600.0


def run_folder(root: Path | None, name: str) -> Path | None:
    """The run folder `name` under `root` (a bare folder name with a run.json, really inside
    the root: a symbolic link out of it is not one), else None."""
    if root is None or not name or Path(name).name != name or name.startswith("."):
        return None
    folder = root / name
    return folder if served(root, folder / "run.json") else None


def served(root: Path | None, path: Path) -> bool:
    """Whether the page may serve `path`: a regular file whose real path, links followed, is
    inside the runs root (a link under it could name the token file, or anything the daemon reads)."""
    try:
        real, base = path.resolve(strict=True), root.resolve(strict=True)
    except (OSError, RuntimeError, AttributeError):
        return False
    return real.is_relative_to(base) and real != base and real.is_file()


def history(root: Path | None, known: callable) -> dict:
    """The newest run folders with their jobs, recordings and report links. `known(sha256)`:
    whether the page holds that schedule's text (so the run can be resumed from the page)."""
    from rigd.record.run_folder import recording_files
    from rigd.service.runs_cli import run_row
    if root is None or not root.is_dir():
        return {"runs_dir": str(root) if root else None, "runs": []}
    # a run folder's name starts with its start time (YYYYMMDD-HHMMSS): the newest by name, and
    # only their run.json read (a lab's runs folder holds thousands)
    names = sorted((p.name for p in root.iterdir() if not p.name.startswith(".") and (p / "run.json").is_file()),
                   reverse=True)[:LISTED]
    runs = []
    for name in names:
        if not served(root, root / name / "run.json"):     # a link out of the runs folder: not listed
            continue
        try:
            meta = json.loads((root / name / "run.json").read_text())
            if not isinstance(meta, dict):
                raise ValueError(f"a JSON {type(meta).__name__}, not an object")
        except (OSError, ValueError) as exc:
            meta = f"run.json: {exc}"
        runs.append((run_row(root / name, meta), meta if isinstance(meta, dict) else {}))
    runs.sort(key=lambda r: (r[0].get("start_wall") or 0, r[0]["folder"]), reverse=True)   # as `rigd runs`
    rows = []
    for row, meta in runs:
        folder = Path(row["path"])
        rows.append(row)
        row["jobs"] = _jobs(meta, known)
        row["cut_segment"] = meta.get("cut_segment") if isinstance(meta.get("cut_segment"), dict) else None
        row["schedule"] = _standalone_schedule(meta, known)
        row["report"] = f"/runs/{quote(folder.name)}/report"     # a name with a space or a # still opens
        row["recordings"] = [{"name": p.name, "bytes": p.stat().st_size, "url": f"/runs/{quote(folder.name)}/{quote(p.name)}"}
                             for p in recording_files(folder) if served(root, p)]
    return {"runs_dir": str(root), "runs": rows}


def _schedule(ref, known) -> dict | None:
    if not isinstance(ref, dict) or not isinstance(ref.get("sha256"), str):
        return None
    return {"name": ref.get("name"), "sha256": ref["sha256"], "from_index": ref.get("from_index"),
            "known": bool(known(ref["sha256"]))}


def _jobs(meta: dict, known) -> list[dict]:
    jobs = []
    for j in meta.get("jobs") or []:
        if isinstance(j, dict):
            jobs.append({"job_no": j.get("job_no"), "job": j.get("job"), "status": j.get("status"),
                         "ended": j.get("ended"), "segments_finished": j.get("segments_finished"),
                         "cut_segment": j.get("cut_segment") if isinstance(j.get("cut_segment"), dict) else None,
                         "schedule": _schedule(j.get("schedule"), known)})
    return jobs[::-1]


def _standalone_schedule(meta: dict, known) -> dict | None:
    """A standalone run's schedule (run.json keeps it whole) by name and fingerprint."""
    stored = meta.get("schedule")
    if isinstance(meta.get("jobs"), list) or not isinstance(stored, dict):
        return None
    from rigd.schedule.model import schedule_fingerprint
    return _schedule({"name": stored.get("name"), "sha256": schedule_fingerprint(stored)}, known)


class _Making:
    def __init__(self):
        self.done = threading.Event()
        self.error: str | None = None


class Reports:
    """Reports made on request into `cache` (a private folder), one child at a time."""

    def __init__(self, cache: Path):
        self.cache = cache
        self._lock = threading.Lock()
        self._one = threading.Lock()             # two cores: one report drawn at a time
        self._making: dict[str, _Making] = {}

    def path(self, folder: Path) -> Path:
        return self.cache / f"{folder.name}.html"

    def fresh(self, folder: Path) -> bool:
        out = self.path(folder)
        try:
            return out.stat().st_mtime >= (folder / "run.json").stat().st_mtime
        except OSError:
            return False

    def report(self, folder: Path, wait_s: float) -> tuple[Path | None, str | None]:
        """(the report, None) once made (waiting up to `wait_s`), (None, why not) else."""
        with self._lock:
            if self.fresh(folder):
                return self.path(folder), None
            making = self._making.get(folder.name)
            if making is None or making.done.is_set():
                making = self._making[folder.name] = _Making()
                threading.Thread(target=self._make, args=(folder, making), daemon=True).start()
        if not making.done.wait(wait_s):
            return None, "the report is still being made"
        if making.error:
            return None, making.error
        return self.path(folder), None

    def _make(self, folder: Path, making: _Making) -> None:
        out = self.path(folder)
        nice = ["nice", "-n", "10"] if shutil.which("nice") else []
        cmd = [*nice, sys.executable, "-m", "rigd.cli", "report", str(folder), "-o", str(out), "--no-branch"]
        try:
            with self._one:
                done = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                                      timeout=REPORT_TIMEOUT_S)
            if done.returncode != 0:
                lines = [x for x in done.stderr.splitlines() if x.strip()]
                making.error = (lines[-1] if lines else f"rigd report exited {done.returncode}").removeprefix(
                    "rigd: error: ")
        except (OSError, subprocess.TimeoutExpired) as exc:
            making.error = f"rigd report: {exc}"
        finally:
            making.done.set()
