"""`rigd view RUN_DIR --web` in a real browser: Debian's Chromium, headless, driven by
playwright-core (.ci/run installs both). The screenshot must show the blueprint's views
drawn (plot lines in several colours), not the viewer's welcome, loading or crash page. The
recording's default (issue 13: paused) is read from the recording's blueprint (a second
blueprint sent at close to select the whole run made the web viewer open on its welcome page); a check of them in the screenshot (two shots seconds apart alike) was tried and
dropped: on a software renderer sharing two cores the web viewer took minutes to take in a
60 s run's 3,900 chunks, so the picture never settled within a test's time."""
import json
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


def time_panel(rrd: Path) -> dict:
    """The time panel of the recording's last blueprint (the one sent when the run ended, which
    the viewer makes active). `RrdReader.blueprints()` lists the stores in no fixed order (not
    the order they were sent in), so the last one is the one with the newest chunks: chunk ids
    are time-ordered (TUIDs, nanoseconds first)."""
    from rerun.chunk import RrdReader
    reader = RrdReader(str(rrd))
    stores = [list(reader.stream(store=b)) for b in reader.blueprints()]
    newest = max(stores, key=lambda chunks: max(int(str(c.id).rsplit("_", 1)[-1], 16) for c in chunks))
    panel = {}
    for chunk in newest:
        if str(chunk.entity_path) == "/time_panel":
            batch = chunk.to_record_batch()
            panel.update({n: batch.column(n).to_pylist()[-1] for n in batch.schema.names if "TimePanel" in n})
    return panel


def recorded_run(tmp_path, hold_s: float) -> Path:
    sched = tmp_path / "s.toml"
    sched.write_text('name = "view"\n[[segment]]\nkind = "ramp"\nto_rad_s = 12\nduration_s = 2\n'
                     f'[[segment]]\nkind = "hold"\nspeed_rad_s = 12\nduration_s = {hold_s}\n')
    # the 5-link benchmark twin: what is checked is the blueprint, and the 29-link line's run
    # costs the suite ~15 s more
    subprocess.run([sys.executable, "-m", "rigd.cli", "run", str(sched), "--sim", "--twin-preset",
                    "russell-anderson-1977", "--runs-dir", str(tmp_path / "runs")], check=True, capture_output=True)
    return next((tmp_path / "runs").iterdir())


def test_the_recording_opens_paused(tmp_path):
    from rerun.blueprint.components import PlayState
    panel = time_panel(recorded_run(tmp_path, 4) / "run.rrd")
    assert panel["TimePanelBlueprint:play_state"] == [PlayState.Paused.value]


def test_web_viewer_renders_the_run_blueprint(tmp_path):
    run_dir = recorded_run(tmp_path, 4)
    viewer = subprocess.Popen([sys.executable, "-m", "rigd.cli", "view", str(run_dir), "--web",
                               "--web-port", "9391"], stderr=subprocess.PIPE, text=True)
    try:
        url = viewer.stderr.readline().split("rigd view: ", 1)[1].strip()
        assert url.startswith("http://127.0.0.1:9391/")
        time.sleep(2)
        # shots every 10 s from 20 s on, up to 140 s: the CI machine once had drawn nothing
        # at 25 s (two hues: the chrome), where this one draws at ~20 s
        shooter = subprocess.Popen(["node", str(ROOT / "tests" / "browser" / "screenshot.mjs"), url,
                                    str(tmp_path / "viewer"), "20000", "10000", "13"],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                   env={**os.environ, "PLAYWRIGHT_CORE_DIR": str(PW)})
        hues, last = 0, None
        try:
            for line in shooter.stdout:
                last = json.loads(line)
                assert last["errors"] == [], last
                hues = saturated_hues(Path(last["shot"]))
                if hues >= 4:
                    break
        finally:
            shooter.kill()
            _, err = shooter.communicate(timeout=30)
        assert last is not None, f"no screenshot: {err}"
        assert hues >= 4, f"the views did not render by {last['shot']} (welcome, loading or crash page?)"
    finally:
        viewer.terminate()
        viewer.wait(10)
