"""`rigd view RUN_DIR --web` in a real browser: Debian's Chromium, headless, driven by
playwright-core (.ci/run installs both) through tests/browser/viewer.mjs, one command and
one answer at a time. The screenshots must show the blueprint's views drawn (plot lines in
several colours), not the viewer's welcome, loading or crash page; the time cursor away from
t = 0, at the newest data (issue 23 item 7: the web viewer opened paused at t = 0 with an
empty 3D view); and the 3D view's tether drawn there, whirled out by the holds.

On a software renderer sharing two cores the web viewer takes a file in slowly (here about
2 s of a run's recording a minute), so the test does not wait for the whole run: with the
recording following its data, the cursor rides the newest data as it comes in, and each
check holds as soon as the data past the first ramp is in. The picture is judged from
pixels in the layout's regions (rigd/record/blueprint.py: the left half's speed plot on top,
the right half's 3D tether on top) at the fixed 1400 x 900 viewport; the egui canvas has no
DOM to read, and the viewer's URL carries no time for a gRPC source."""
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from browser_support import HAVE, NodeScript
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


def test_the_recording_opens_following(tmp_path):
    from rerun.blueprint.components import PlayState
    panel = time_panel(recorded_run(tmp_path, 4) / "run.rrd")
    assert panel["TimePanelBlueprint:play_state"] == [PlayState.Following.value]


VIEWPORT = (1400, 900)
SPEED_PLOT = (0.08, 0.27, 0.0, 0.5)      # (top, bottom, left, right), fractions of the page
TETHER_3D = (0.08, 0.40, 0.51, 1.0)     # above the tip-radius plot, whatever the time panel's height


def _region(png: Path, box):
    im = Image.open(png)
    w, h = im.size
    top, bottom, left, right = box
    return im.crop((int(left * w), int(top * h), int(right * w), int(bottom * h)))


def cursor_at(png: Path) -> float | None:
    """Where the speed plot's time cursor is, 0 at its left edge to 1 at its right (None: not
    seen): the one near-black line across the plot's whole height."""
    a = np.asarray(_region(png, SPEED_PLOT).convert("RGB")).astype(int)
    frac = (a.max(axis=2) < 90).mean(axis=0)
    cols = np.nonzero(frac > 0.7)[0]
    return float(cols.mean() / (a.shape[1] - 1)) if len(cols) else None


def tether_drawn(png: Path) -> tuple[int, float]:
    """The 3D view's tether: its strongly coloured pixels (the scale's orange left out: it is
    static, drawn at any time) and their horizontal spread as a fraction of the view's width
    (a line hanging from the arm at the start: a few pixels wide; whirled out by a hold: a
    tenth of the view or more)."""
    hsv = np.asarray(_region(png, TETHER_3D).convert("HSV")).astype(int)
    hue = hsv[..., 0] * 360 // 256
    line = (hsv[..., 1] > 60) & (hsv[..., 2] > 60) & ~((hue > 15) & (hue < 50))
    xs = np.nonzero(line.any(axis=0))[0]
    return int(line.sum()), (float((xs.max() - xs.min()) / hsv.shape[1]) if len(xs) else 0.0)


class Viewer(NodeScript):
    """tests/browser/viewer.mjs, each answer waited for with a bound."""

    def __init__(self, url: str):
        super().__init__("viewer.mjs", url)


def two_hold_run(tmp_path) -> Path:
    """Two holds (12 and 15 rad/s) with the default twin, as fast as the simulation goes."""
    sched = tmp_path / "two.toml"
    sched.write_text('name = "view"\n'
                     '[[segment]]\nkind = "ramp"\nto_rad_s = 12\nduration_s = 1\n'
                     '[[segment]]\nkind = "hold"\nspeed_rad_s = 12\nduration_s = 1.5\n'
                     '[[segment]]\nkind = "ramp"\nto_rad_s = 15\nduration_s = 0.5\n'
                     '[[segment]]\nkind = "hold"\nspeed_rad_s = 15\nduration_s = 1.5\n')
    subprocess.run([sys.executable, "-m", "rigd.cli", "run", str(sched), "--sim", "--speedup", "max",
                    "--runs-dir", str(tmp_path / "runs")], check=True, capture_output=True)
    return next((tmp_path / "runs").iterdir())


def check_web_viewer(run_dir: Path, shots: Path, port: int = 9391, deadline_s: float = 420.0) -> dict:
    """Open RUN_DIR in `rigd view --web` in Chromium and take screenshots, one after the
    other, until one shows the views drawn, the cursor at the newest data and the tether
    whirled out; fail at once on page errors or on three drawn shots in a row with the cursor
    at the plot's start (a paused cursor never moves), else at the deadline."""
    shots.mkdir(exist_ok=True)
    viewer = subprocess.Popen([sys.executable, "-m", "rigd.cli", "view", str(run_dir), "--web",
                               "--web-port", str(port)], stderr=subprocess.PIPE, text=True)
    page = None
    try:
        url = viewer.stderr.readline().split("rigd view: ", 1)[1].strip()
        assert url.startswith(f"http://127.0.0.1:{port}/")
        page = Viewer(url)
        assert page.ask(None, 120).get("ready"), "the viewer's page did not load"
        end = time.monotonic() + deadline_s
        at_start, k, state = 0, 0, {}
        while time.monotonic() < end:
            shot = page.ask({"shot": str(shots / f"viewer-{k}.png")}, 150)
            assert "error" not in shot and shot["errors"] == [], shot
            png = Path(shot["shot"])
            pixels, spread = tether_drawn(png)
            state = {"shot": str(png), "hues": saturated_hues(png), "cursor": cursor_at(png),
                     "tether_px": pixels, "tether_spread": spread}
            drawn = state["hues"] >= 4
            if drawn and state["cursor"] is not None and state["cursor"] < 0.25:
                at_start += 1
                assert at_start < 3, f"the time cursor stays at the start of the run: {state}"
            else:
                at_start = 0
            if drawn and (state["cursor"] or 0) > 0.9 and pixels >= 30 and spread >= 0.08:
                return state
            k += 1
        raise AssertionError(f"the viewer did not show the run's newest data by the deadline: {state}")
    finally:
        if page is not None:
            page.close()
        viewer.terminate()
        viewer.wait(10)


def test_web_viewer_opens_on_the_newest_data_with_the_tether_drawn(tmp_path):
    state = check_web_viewer(two_hold_run(tmp_path), tmp_path / "shots")
    assert state["hues"] >= 4 and state["cursor"] > 0.9 and state["tether_spread"] >= 0.08
