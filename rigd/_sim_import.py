"""Inside rigd's process, `import sim` means rigd's simulated rigs, wherever they live.

The repo's sim/ folder installs as the subpackage rigd._sim (pyproject.toml's package-dir),
never as a top-level `sim` that would shadow another package of that name for every
program in the environment. sim/'s own modules import each other as `sim.x`, and
rigd/sim_command.py (the one place rigd reaches sim/) imports `sim.x` too: `ensure()`
registers that folder under the name `sim` for this process only. `rigd.cli.main` calls it
before any command runs."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path


def sim_dir() -> Path:
    """The folder of the simulated rigs: rigd/_sim when installed, else the checkout's sim/."""
    try:
        spec = importlib.util.find_spec("rigd._sim")
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.submodule_search_locations:
        return Path(list(spec.submodule_search_locations)[0]).resolve()
    return (Path(__file__).resolve().parents[1] / "sim").resolve()


def ensure() -> None:
    """Make `sim` importable as rigd's simulated rigs (idempotent); ImportError when a
    different package named `sim` is already imported in this process."""
    here = sim_dir()
    mod = sys.modules.get("sim")
    if mod is not None:
        where = getattr(mod, "__file__", None)
        if where and Path(where).resolve().parent == here:
            return
        raise ImportError(f"another package named 'sim' ({where}) is imported in this process; "
                          f"rigd's simulated rigs are {here}")
    init = here / "__init__.py"
    if not init.is_file():
        raise ImportError(f"rigd's simulated rigs are missing ({init}): reinstall rigd")
    spec = importlib.util.spec_from_file_location("sim", init, submodule_search_locations=[str(here)])
    module = importlib.util.module_from_spec(spec)
    sys.modules["sim"] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop("sim", None)
        raise
