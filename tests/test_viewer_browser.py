"""`rigd view RUN_DIR --web` in a real browser: Debian's Chromium, headless, driven by
playwright-core (.ci/run installs both). The screenshot must show the blueprint's views
drawn (plot lines in several colours), not the viewer's welcome, loading or crash page; and
the recording's defaults (issue 13): it opens paused (two screenshots of one page seconds
apart are the same picture: a playing viewer moves its time cursor in every plot and the
tether in 3D) on the whole run (the blueprint's time selection spans the run)."""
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


def two_shots_script(path: Path) -> Path:
    """browser/screenshot.mjs taking screenshots of one page WAIT2 ms apart until the page is
    still: `node two_shots.mjs URL A.png B.png WAIT_MS WAIT2_MS SETTLE_MS`."""
    src = (ROOT / "tests" / "browser" / "screenshot.mjs").read_text()
    src = src.replace("const [url, out, waitMs] = process.argv.slice(2);",
                      "const [url, out, out2, waitMs, wait2Ms, settleMs] = process.argv.slice(2);")
    # a frame of the viewer on a software renderer and shared cores can take 10-30 s: more than
    # playwright's default 30 s screenshot timeout,
    # and the viewer may take minutes to take in the recording there: shots WAIT2 ms apart until
    # two in a row are the same picture (or SETTLE ms have passed), the last two kept
    src = src.replace("await page.screenshot({ path: out });",
                      "const fs = await import('fs');\n"
                      "let prev = await page.screenshot({ path: out, timeout: 90000 });\n"
                      "const until = Date.now() + Number(settleMs);\nlet shots = 1;\n"
                      "for (;;) {\n  await page.waitForTimeout(Number(wait2Ms));\n"
                      "  const cur = await page.screenshot({ path: out2, timeout: 90000 }); shots++;\n"
                      "  if (cur.equals(prev) || Date.now() > until) break;\n"
                      "  fs.writeFileSync(out, cur); prev = cur;\n}\nconsole.log(JSON.stringify({ shots }));")
    assert "out2" in src and "wait2Ms" in src, "tests/browser/screenshot.mjs changed: update two_shots_script"
    path.write_text(src)
    return path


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


def test_web_viewer_renders_the_run_blueprint(tmp_path):
    from rerun.blueprint.components import PlayState
    sched = tmp_path / "s.toml"
    # long enough that a viewer playing from t = 0 at 1x would still be moving when shot
    sched.write_text('name = "view"\n[[segment]]\nkind = "ramp"\nto_rad_s = 12\nduration_s = 2\n'
                     '[[segment]]\nkind = "hold"\nspeed_rad_s = 12\nduration_s = 58\n')
    subprocess.run([sys.executable, "-m", "rigd.cli", "run", str(sched), "--sim", "--runs-dir",
                    str(tmp_path / "runs")], check=True, capture_output=True)
    run_dir = next((tmp_path / "runs").iterdir())
    panel = time_panel(run_dir / "run.rrd")
    assert panel["TimePanelBlueprint:play_state"] == [PlayState.Paused.value]
    (selection,) = panel["TimePanelBlueprint:time_selection"]
    assert selection["min"] == 0 and abs(selection["max"] / 1e9 - 60.0) < 0.05     # the whole run
    viewer = subprocess.Popen([sys.executable, "-m", "rigd.cli", "view", str(run_dir), "--web",
                               "--web-port", "9391"], stderr=subprocess.PIPE, text=True)
    try:
        url = viewer.stderr.readline().split("rigd view: ", 1)[1].strip()
        assert url.startswith("http://127.0.0.1:9391/")
        time.sleep(2)
        shot, later = tmp_path / "viewer.png", tmp_path / "viewer_later.png"
        r = subprocess.run(["node", str(two_shots_script(tmp_path / "two_shots.mjs")), url, str(shot), str(later),
                            "25000", "4000", "240000"], capture_output=True, text=True, timeout=420,
                           env={**os.environ, "PLAYWRIGHT_CORE_DIR": str(PW)})
        assert r.returncode == 0, r.stdout + r.stderr
        assert '"errors":[]' in r.stdout, r.stdout
        assert saturated_hues(shot) >= 4, "the views did not render (welcome, loading or crash page?)"
        # paused: 4 s on, the same picture (playing, the cursor line of each of the six plots
        # and the 3D tether move: thousands of pixels)
        a = np.asarray(Image.open(shot).convert("L"), dtype=int)
        b = np.asarray(Image.open(later).convert("L"), dtype=int)
        moved = int((np.abs(a - b) > 24).sum())
        print(f"pixels changed in 4 s: {moved}")
        assert moved < 600, f"the viewer is playing, not paused: {moved} pixels changed in 4 s"
    finally:
        viewer.terminate()
        viewer.wait(10)
