"""`rigd runs`: the run folders under a root, newest last, from each folder's run.json
(rigd.record.run_folder): name, start, target, status, duration. Reads only: a dead run
still marked "running" is shown as interrupted (the next run there marks it so)."""
from __future__ import annotations

import json
import time
from pathlib import Path

from rigd.config import ConfigError


def add_parser(sub) -> None:
    p = sub.add_parser("runs", help="list the run folders (name, start, target, status, duration)")
    p.add_argument("--runs-dir", help="root of run folders (default: ~/.local/share/rigd/runs, "
                                      "$XDG_DATA_HOME/rigd/runs)")
    p.add_argument("--json", action="store_true",
                   help="one JSON object: runs_dir, and runs (per run: path, name, start, target, status, "
                        "duration_s, ended)")
    p.set_defaults(func=cmd_runs)


def list_runs(root: Path) -> list[dict]:
    from rigd.record.run_folder import is_live
    rows = []
    for meta_path in sorted(root.glob("*/run.json")):
        folder = meta_path.parent
        try:
            meta = json.loads(meta_path.read_text())
            if not isinstance(meta, dict):
                raise ValueError(f"a JSON {type(meta).__name__}, not an object")
        except (OSError, ValueError) as exc:          # JSONDecodeError and UnicodeDecodeError too
            rows.append({"path": str(folder), "folder": folder.name, "name": None, "start": None,
                         "target": None, "status": "unreadable", "duration_s": None,
                         "ended": f"run.json: {exc}"})
            continue
        status = meta.get("status")
        start, end = (v if isinstance(v, (int, float)) else None
                      for v in (meta.get("start_wall"), meta.get("end_wall")))
        if status == "running" and not is_live(folder):
            status, end = "interrupted", None             # its process died; not yet marked
        elif status == "running":
            end = time.time()
        duration = (end - start) if isinstance(start, (int, float)) and isinstance(end, (int, float)) else None
        rows.append({"path": str(folder), "folder": folder.name, "name": meta.get("name"),
                     "start": _iso(start), "start_wall": start, "target": meta.get("target"),
                     "status": status, "duration_s": round(duration, 1) if duration is not None else None,
                     "ended": meta.get("ended"), "exit_code": meta.get("exit_code")})
    rows.sort(key=lambda r: (r.get("start_wall") or 0, r["folder"]))
    return rows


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
    root = Path(args.runs_dir) if args.runs_dir else DEFAULT_ROOT
    if args.runs_dir and not root.is_dir():
        raise ConfigError(f"--runs-dir {root}: no such directory (runs go to "
                          f"{DEFAULT_ROOT} unless --runs-dir names another)")
    rows = list_runs(root) if root.is_dir() else []
    if args.json:
        print(json.dumps({"runs_dir": str(root), "runs": rows}, indent=2))
        return 0
    if not rows:
        print(f"no runs in {root}")
        return 0
    table = [("FOLDER", "NAME", "START", "TARGET", "STATUS", "DURATION")]
    for r in rows:
        table.append((r["folder"], r["name"] or "-", r["start"] or "-", r["target"] or "-",
                      r["status"] or "-", _duration(r["duration_s"])))
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    for row in table:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip())
    print(f"{len(rows)} run{'s' if len(rows) != 1 else ''} in {root}")
    return 0
