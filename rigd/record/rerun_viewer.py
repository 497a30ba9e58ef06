"""Where the Rerun viewer is: the binary rerun-sdk installs (found without PATH), else `rerun`
on PATH. For `rigd serve --viewer` (the native viewer) and the web page's live viewer alike."""
from __future__ import annotations

import os
import shutil
from pathlib import Path


def viewer_binary() -> str | None:
    try:
        import rerun_cli
        path = Path(rerun_cli.__file__).parent / "rerun"
        if path.is_file() and os.access(path, os.X_OK):
            return str(path)
    except ImportError:
        pass
    return shutil.which("rerun")
