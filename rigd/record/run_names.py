"""Run folders by name: every command that takes a run folder (RUN_DIR) also takes the
folder's name as `rigd runs` prints it, a unique prefix of it, or `latest` (the newest),
looked up under `--runs-dir` (default rigd.record.run_folder.DEFAULT_ROOT, where runs are
recorded). A path that exists, or any with a `/`, is used as is (the command's own error
says what is wrong with a bad one). rigd.cli resolves them once, after parsing,
for every command whose parser took `add_run_argument`, so no command resolves its own."""
from __future__ import annotations

import json
from pathlib import Path

from rigd.config import ConfigError

LATEST = "latest"
_FORMS = ("its path, its name as `rigd runs` prints it, a unique prefix of the name, or 'latest' "
          "(the newest), under --runs-dir")
RUNS_DIR_HELP = "root of run folders, where RUN_DIR names are looked up (default: ~/.local/share/rigd/runs, " \
                "$XDG_DATA_HOME/rigd/runs)"


def runs_root(runs_dir: str | None) -> Path:
    """The root of run folders: --runs-dir, else where runs are recorded by default."""
    from rigd.record.run_folder import DEFAULT_ROOT
    return Path(runs_dir) if runs_dir else DEFAULT_ROOT


def add_run_argument(p, many: bool = False) -> None:
    """RUN_DIR (`many`: one or more, as `run_dirs`) and --runs-dir, on a command's parser."""
    if many:
        p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run folders, each by " + _FORMS)
    else:
        p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder: " + _FORMS)
    p.add_argument("--runs-dir", metavar="DIR", help=RUNS_DIR_HELP)


def read_runs(root: Path) -> list[tuple[Path, dict | str]]:
    """The run folders under `root` (each folder with a run.json), newest last (by start,
    then name), each with its run.json, or why it cannot be read (a string)."""
    runs = []
    for meta_path in root.glob("*/run.json"):
        try:
            meta = json.loads(meta_path.read_text())
            if not isinstance(meta, dict):
                raise ValueError(f"a JSON {type(meta).__name__}, not an object")
        except (OSError, ValueError) as exc:          # JSONDecodeError and UnicodeDecodeError too
            meta = f"run.json: {exc}"
        runs.append((meta_path.parent, meta))

    def started(run):
        t = run[1].get("start_wall") if isinstance(run[1], dict) else None
        return (t if isinstance(t, (int, float)) else 0, run[0].name)
    return sorted(runs, key=started)


def resolve(text: str, runs_dir: str | None) -> str:
    """The run folder `text` names (see the module docstring), or one ConfigError line."""
    if Path(text).exists() or "/" in text:           # a path: the command says what is wrong with it
        return text
    root = runs_root(runs_dir)
    if runs_dir and not root.is_dir():
        raise ConfigError(f"--runs-dir {root}: no such directory, to look up run {text} in")
    names = [folder.name for folder, _ in read_runs(root)] if root.is_dir() else []
    if text == LATEST:
        if not names:
            raise ConfigError(f"run latest: no run folders under {root} (give --runs-dir where they are)")
        return str(root / names[-1])
    if text in names:
        return str(root / text)
    matches = [n for n in names if n.startswith(text)]
    if len(matches) == 1:
        return str(root / matches[0])
    if matches:
        shown = ", ".join(matches[-3:])          # the newest three + (f" and {len(matches) - 3} more" if len(matches) > 3 else "")
        raise ConfigError(f"run {text}: {len(matches)} run folders match ({shown}): name one")
    raise ConfigError(f"run {text}: no run folder of that name under {root} (rigd runs lists them)")


def resolve_args(args) -> None:
    """RUN_DIR arguments of parsed args, resolved in place (those of add_run_argument)."""
    given = vars(args)
    if "run_dir" in given:
        args.run_dir = resolve(args.run_dir, given.get("runs_dir"))
    if "run_dirs" in given:
        args.run_dirs = [resolve(d, given.get("runs_dir")) for d in args.run_dirs]
