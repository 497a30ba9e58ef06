"""The browser tests' driver: a Node script under tests/browser/ (playwright-core driving
Debian's Chromium, headless), one JSON command in and one JSON answer out, each answer
waited for with a bound. tests/test_viewer_browser.py and tests/test_web_browser.py."""
from __future__ import annotations

import json
import os
import queue
import shutil
import subprocess
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PW = Path(os.environ.get("PLAYWRIGHT_CORE_DIR", ROOT / ".ci" / "node" / "node_modules" / "playwright-core"))
HAVE = bool(shutil.which("node") and Path("/usr/bin/chromium").exists() and PW.exists())


class NodeScript:
    """tests/browser/SCRIPT on URL."""

    def __init__(self, script: str, url: str):
        self.script = script
        self.proc = subprocess.Popen(["node", str(ROOT / "tests" / "browser" / script), url],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env={**os.environ, "PLAYWRIGHT_CORE_DIR": str(PW)})
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: [self.lines.put(x) for x in self.proc.stdout], daemon=True).start()

    def ask(self, cmd: dict | None, timeout_s: float = 30) -> dict:
        """Send `cmd` (None: only wait) and return the next answer, or fail after timeout_s."""
        if cmd is not None:
            self.proc.stdin.write(json.dumps(cmd) + "\n")
            self.proc.stdin.flush()
        try:
            return json.loads(self.lines.get(timeout=timeout_s))
        except queue.Empty:
            raise AssertionError(f"{self.script} gave no answer to {cmd} in {timeout_s:g} s") from None

    def close(self) -> str:
        """Quit the script; its stderr."""
        try:
            self.proc.stdin.write(json.dumps({"quit": True}) + "\n")
            self.proc.stdin.close()        # node ends at the end of its input: without this, wait() timed out (30 s)
            self.proc.wait(30)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()
        return self.proc.stderr.read()
