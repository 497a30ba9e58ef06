"""`rigd view RUN_DIR --web` in a real browser: Debian's Chromium, headless, driven by
playwright-core (.ci/run installs both). The screenshot must show the blueprint's views
drawn (plot lines in several colours), not the viewer's welcome, loading or crash page."""
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
PW = Path(os.environ.get("PLAYWRIGHT_CORE_DIR", ROOT / ".ci" / "node" / "node_modules" / "playwright-core"))
HAVE = shutil.which("node") and Path("/usr/bin/chromium").exists() and PW.exists()
pytestmark = pytest.mark.skipif(not HAVE and not os.environ.get("CI"),
                                reason="needs Debian's chromium and playwright-core (see .ci/run)")


def saturated_hues(png: Path) -> int:
    """How many of 12 hue bands hold at least 150 strongly coloured pixels."""
    hsv = np.asarray(Image.open(png).convert("HSV")).reshape(-1, 3).astype(int)
    coloured = hsv[(hsv[:, 1] > 100) & (hsv[:, 2] > 80)]
    return int((np.bincount(coloured[:, 0] * 12 // 256, minlength=12) >= 150).sum())


def test_web_viewer_renders_the_run_blueprint(tmp_path):
    sched = tmp_path / "s.toml"
    sched.write_text('name = "view"\n[[segment]]\nkind = "ramp"\nto_rad_s = 12\nduration_s = 2\n'
                     '[[segment]]\nkind = "hold"\nspeed_rad_s = 12\nduration_s = 4\n')
    subprocess.run([sys.executable, "-m", "rigd.cli", "run", str(sched), "--sim", "--runs-dir",
                    str(tmp_path / "runs")], check=True, capture_output=True)
    run_dir = next((tmp_path / "runs").iterdir())
    viewer = subprocess.Popen([sys.executable, "-m", "rigd.cli", "view", str(run_dir), "--web",
                               "--web-port", "9391"], stderr=subprocess.PIPE, text=True)
    try:
        url = viewer.stderr.readline().split("rigd view: ", 1)[1].strip()
        assert url.startswith("http://127.0.0.1:9391/")
        time.sleep(2)
        shot = tmp_path / "viewer.png"
        r = subprocess.run(["node", str(ROOT / "tests" / "browser" / "screenshot.mjs"), url, str(shot), "25000"],
                           capture_output=True, text=True, timeout=120,
                           env={**os.environ, "PLAYWRIGHT_CORE_DIR": str(PW)})
        assert r.returncode == 0, r.stderr
        assert '"errors":[]' in r.stdout, r.stdout
        assert saturated_hues(shot) >= 4, "the views did not render (welcome, loading or crash page?)"
    finally:
        viewer.terminate()
        viewer.wait(10)
