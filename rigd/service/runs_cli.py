"""`rigd runs [NAME] [--target TEXT]`: the run folders under a root, newest last, from each
folder's run.json (rigd.record.run_folder): name, start, target, status, wall and experiment
time. Reads only: a dead run still marked "running" is shown as interrupted (the next run
there marks it so). The folder names it prints are what RUN_DIR takes (rigd.record.run_names)."""
from __future__ import annotations

import json
import time
from pathlib import Path

from rigd.config import ConfigError


def add_parser(sub) -> None:
    from rigd.record.run_names import RUNS_DIR_HELP
    p = sub.add_parser("runs", help="list the run folders (name, start, target, status, wall and experiment time)")
    p.add_argument("name", nargs="?", metavar="NAME",
                   help="only the runs whose folder or run name contains NAME (any case)")
    p.add_argument("--target", metavar="TEXT",
                   help="only the runs whose target contains TEXT (any case): sim, simavr, port, /dev/ttyACM0")
    p.add_argument("--runs-dir", metavar="DIR", help=RUNS_DIR_HELP)
    p.add_argument("--json", action="store_true",
                   help="one JSON object: runs_dir, and runs (per run: path, folder, name, start, target, status, "
                        "duration_s (wall), experiment_s (the rig's time), ended)")
    p.set_defaults(func=cmd_runs)


def experiment_s(meta: dict) -> float | None:
    """The rig's time the run's segments covered (the last one's `elapsed_s`, device time:
    at --speedup max far more than the wall time; for a run cut short, the segments it
    finished). None without a segment table (a daemon's `segments` are its recording files,
    without `elapsed_s`)."""
    segments = meta.get("segments")
    times = [s["elapsed_s"] for s in segments if isinstance(s, dict) and isinstance(s.get("elapsed_s"), (int, float))] \
        if isinstance(segments, list) else []
    return max(times) if times else None


def list_runs(root: Path) -> list[dict]:
    from rigd.record.run_names import read_runs
    return [run_row(folder, meta) for folder, meta in read_runs(root)]   # newest last, as `latest` takes them


def run_row(folder: Path, meta: dict | str) -> dict:
    """One run folder's line of `rigd runs`, from its run.json (or why it cannot be read)."""
    from rigd.record.run_folder import is_live
    if isinstance(meta, str):
        return {"path": str(folder), "folder": folder.name, "name": None, "start": None,
                "target": None, "status": "unreadable", "duration_s": None, "experiment_s": None,
                "ended": meta}
    status = meta.get("status")
    start, end = (v if isinstance(v, (int, float)) else None
                  for v in (meta.get("start_wall"), meta.get("end_wall")))
    if status == "running" and not is_live(folder):
        status, end = "interrupted", None             # its process died; not yet marked
    elif status == "running":
        end = time.time()
    duration = (end - start) if isinstance(start, (int, float)) and isinstance(end, (int, float)) else None
    return {"path": str(folder), "folder": folder.name, "name": meta.get("name"),
            "start": _iso(start), "start_wall": start, "target": meta.get("target"),
            "status": status, "duration_s": round(duration, 1) if duration is not None else None,
            "experiment_s": experiment_s(meta),
            "ended": meta.get("ended"), "exit_code": meta.get("exit_code")}


def _matches(row: dict, name: str | None, target: str | None) -> bool:
    def has(value, text):
        return isinstance(value, str) and text.lower() in value.lower()
    return ((name is None or has(row["folder"], name) or has(row["name"], name))
            and (target is None or has(row["target"], target)))


def _iso(t) -> str | None:
    if not isinstance(t, (int, float)):
        return None
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))


def _duration(s) -> str:
    if s is None:
        return "-"
    s = int(round(s))
    h, rest = divmod(s, 3600)
    m, sec = divmod(rest, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else f"{m}m{sec:02d}s" if m else f"{sec}s"


def cmd_runs(args) -> int:
    from rigd.record.run_folder import DEFAULT_ROOT
    from rigd.record.run_names import runs_root
    root = runs_root(args.runs_dir)
    if args.runs_dir and not root.is_dir():
        raise ConfigError(f"--runs-dir {root}: no such directory (runs go to "
                          f"{DEFAULT_ROOT} unless --runs-dir names another)")
    every = list_runs(root) if root.is_dir() else []
    rows = [r for r in every if _matches(r, args.name, args.target)]
    if args.json:
        print(json.dumps({"runs_dir": str(root), "runs": rows}, indent=2))
        return 0
    asked = " ".join(([f"matching {args.name!r}"] if args.name is not None else [])
                     + ([f"with target {args.target!r}"] if args.target is not None else []))
    if not rows:
        print(f"no runs {asked + ' ' if asked else ''}in {root}"
              + (f" ({len(every)} run{'s' if len(every) != 1 else ''} there in all)" if every else ""))
        return 0
    # DURATION: wall clock from start to end; EXPERIMENT: the rig's own time (see experiment_s)
    table = [("FOLDER", "NAME", "START", "TARGET", "STATUS", "DURATION", "EXPERIMENT")]
    for r in rows:
        table.append((r["folder"], r["name"] or "-", r["start"] or "-", r["target"] or "-",
                      r["status"] or "-", _duration(r["duration_s"]), _duration(r["experiment_s"])))
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    for row in table:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip())
    print(f"{len(rows)} run{'s' if len(rows) != 1 else ''} {asked + ' ' if asked else ''}in {root}"
          + (f" (of {len(every)})" if len(rows) != len(every) else ""))
    return 0
