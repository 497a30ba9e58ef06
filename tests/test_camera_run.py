"""Cameras in runs, end to end through `rigd run`: in virtual time a rendered camera sees the
virtual rig's own MuJoCo tether (its drag set apart from the twin's), each hold is measured
against that tether's truth, and `rigd twin fit` finds the drag from the run folder; in real
time through the pty a replayed camera that ends mid-run is an event and the run, and its
speed control, go on."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from fil_support import ROOT
from test_realtime_daemon import free_port
from test_realtime_run import SETTLE_HOLD, no_traceback, rig, run_port   # noqa: F401 (the fixture)

STAIRS = """name = "camera holds"
max_speed_rad_s = 30
[[segment]]
kind = "staircase"
from = 12
to = 24
step = 6
segment = [
  { kind = "settle", tolerance_frac = 0.01, min_s = 1, timeout_s = 30 },
  { kind = "hold", duration_s = 6 },
]
"""
TRUE_CD = 0.30                     # the virtual rig's line; the twin's preset has 0.25


def _rigd(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "rigd.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def camera_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("camera-run")
    (tmp / "stairs.toml").write_text(STAIRS)
    p = _rigd("run", tmp / "stairs.toml", "--sim", "--runs-dir", tmp / "runs", "--camera",
              "side=render:side,fps=10", "--sim-tether", f"drag.cd={TRUE_CD}", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    return out, json.loads((tmp / "runs").joinpath(out["run_folder"]).joinpath("run.json").read_text())


def test_each_hold_is_measured_within_half_a_millimetre_of_the_rendered_tether(camera_run):
    out, run = camera_run
    holds = [s for s in run["segments"] if s["kind"] == "hold"]
    assert len(holds) == 3
    for s in holds:
        c = s["camera"]
        d_r = c["tip_radius_m"] - c["truth_tip_radius_m"]
        d_h = c["verticality_m"] - c["truth_verticality_m"]
        print(f"{s['setpoint_rad_s']:g} rad/s: tip radius {c['tip_radius_m'] * 1e3:.2f} mm "
              f"(truth {c['truth_tip_radius_m'] * 1e3:.2f}, +-{c['tip_radius_unc_m'] * 1e3:.2f}), verticality "
              f"{c['verticality_m'] * 1e3:.2f} (truth {c['truth_verticality_m'] * 1e3:.2f}, "
              f"+-{c['verticality_unc_m'] * 1e3:.2f}), {c['frames']} frames, {c['rms_px']:.2f} px rms")
        # measured: within 0.1-0.26 mm (the bar is 3 mm), the fit's 1-sigma 0.12-0.16 mm
        assert abs(d_r) <= 0.5e-3 and abs(d_h) <= 0.5e-3
        assert abs(d_r) <= 3 * c["tip_radius_unc_m"] + 0.1e-3 and abs(d_h) <= 3 * c["verticality_unc_m"] + 0.1e-3
        assert c["frames"] == 30 and c["rms_px"] < 0.35 and c["cameras"] == ["side"]
        assert c["tip_radius_sd_m"] < 2e-3                      # per frame, the half-plane values
    assert run["cameras"]["side"]["detected"] == run["cameras"]["side"]["frames"] > 250
    assert run["sim_tether"] == {"preset": "spiderwire-58in", "overrides": [f"drag.cd={TRUE_CD}"]}


def test_the_run_folder_has_the_cameras_time_series_and_the_recording_shows_it(camera_run):
    from rigd.record.export import read_scalars
    out, run = camera_run
    folder = ROOT / out["run_folder"] if not out["run_folder"].startswith("/") else out["run_folder"]
    import csv
    from pathlib import Path
    rows = list(csv.DictReader(open(Path(folder) / "camera.csv")))
    assert len(rows) == run["cameras"]["side"]["frames"]
    plane = [r for r in rows if r["method"] == "plane"]
    settled = [(s["camera"]["from_s"], s["camera"]["to_s"]) for s in run["segments"] if s["kind"] == "hold"]
    in_holds = [r for r in plane if any(a <= float(r["t_s"]) <= b for a, b in settled)]
    # the rest: the half-plane seen edge-on, or the speed changing (one camera cannot say)
    assert len(in_holds) >= 60                                   # measured: 70 of the 90
    err = np.array([[float(r["tip_radius_m"]) - float(r["truth_tip_radius_m"]),
                     float(r["verticality_m"]) - float(r["truth_verticality_m"])] for r in in_holds])
    print(f"per frame: tip radius error rms {np.sqrt(np.mean(err[:, 0] ** 2)) * 1e3:.2f} mm, "
          f"verticality {np.sqrt(np.mean(err[:, 1] ** 2)) * 1e3:.2f} mm over {len(err)} frames")
    # measured: 1.1 and 0.4 mm (a pixel's error grows as 1 / cos of the half-plane's angle to the view)
    rms = np.sqrt(np.mean(err ** 2, axis=0))
    assert rms[0] < 1.6e-3 and rms[1] < 0.7e-3
    scalars = read_scalars(Path(folder) / "run.rrd")
    assert len(scalars["/rig/measured/tip_radius_m"][0]) == len(plane)
    assert len(scalars["/twin/tip_radius_m"][0]) > 1000           # the twin beside it
    from rerun.chunk import RrdReader
    entities = {c.entity_path for c in RrdReader(str(Path(folder) / "run.rrd")).stream()}
    assert {"/camera/side/image", "/camera/side/image/tip", "/camera/side/image/line",
            "/rig/measured/tip"} <= entities


def test_the_fit_of_the_drag_from_the_cameras_finds_the_rigs_line(camera_run):
    out, run = camera_run
    p = _rigd("twin", "fit", "--data", out["run_folder"], "--param", "drag.cd", "--json")
    assert p.returncode == 0, p.stderr
    fit = json.loads(p.stdout)
    cd = fit["params"]["drag.cd"]
    print(f"cd fitted {cd['estimate']:.4f} (true {TRUE_CD}, started at {cd['start']}), "
          f"residual rms {fit['rms_residual_m'] * 1e3:.3f} mm over {fit['points']} points")
    assert cd["start"] == 0.25 and fit["weighted"] and fit["points"] == 6
    # measured: 0.2998 (0.07 % off; the bar is 5 %)
    assert cd["estimate"] == pytest.approx(TRUE_CD, rel=0.01)
    assert cd["ci95"][0] - 0.002 <= TRUE_CD <= cd["ci95"][1] + 0.002


def _frames(folder, n=60):
    """A plain backdrop, a line and a red bead, moving: a recorded camera to replay."""
    folder.mkdir()
    for k in range(n):
        img = np.full((480, 640, 3), 228, np.uint8)
        x = 320 + 120 * math.cos(0.3 * k)
        cv2.line(img, (330, 60), (int(x), 300), (40, 40, 40), 2, cv2.LINE_AA)
        cv2.circle(img, (int(x), 300), 5, (30, 30, 220), -1, cv2.LINE_AA)
        cv2.imwrite(str(folder / f"f{k:03d}.png"), img)


def test_a_camera_that_stops_mid_run_is_an_event_and_the_real_time_run_goes_on(rig, tmp_path):
    from rigd.camera.render import side_view
    from rigd.record.export import read_events
    _frames(tmp_path / "cam")                                     # 2 s at 30 fps, then it ends
    cal = tmp_path / "cam.toml"
    side_view(0.2286, 1.4732).calibration("c").save(cal)
    r = rig(False)
    p = run_port(tmp_path, r, SETTLE_HOLD.format(w=12, hold=5), "--camera", f"c={tmp_path / 'cam'}",
                 "--camera-cal", f"c={cal}", record=True)
    no_traceback(p)
    assert p.returncode == 0, p.stderr
    folder = next((tmp_path / "runs").iterdir())
    run = json.loads((folder / "run.json").read_text())
    assert run["status"] == "completed"
    cam = run["cameras"]["c"]
    print(f"camera c: {cam}; hold rms error {run['segments'][1]['rms_error_rad_s']:.4f} rad/s")
    # every frame taken or counted as dropped (a loaded machine's loop may fall 133 ms behind)
    assert cam["frames"] + cam["dropped"] == 60 and cam["frames"] >= 50
    # its 2 s of frames end mid-run, and the run goes on past them (on a loaded machine the
    # replay falls behind the run's clock: 6.4 s seen with two busy loops, 2-3 s quiet)
    run_s = sum(seg["duration_s"] for seg in run["segments"])
    assert "ended" in cam["error"] and 1.5 < cam["stopped_at_s"] < run_s, (cam, run_s)
    assert "rigd: camera c stopped: it ended (end of its source); the run goes on without it" in p.stderr
    events = [text for _, text in read_events(folder / "run.rrd")]
    assert "camera c stopped: it ended (end of its source); the run goes on without it" in events, events
    hold = run["segments"][1]
    assert hold["kind"] == "hold" and hold["rms_error_rad_s"] < 0.05


ONE_HOLD = """name = "one hold"
[[segment]]
kind = "settle"
speed_rad_s = 12
tolerance_frac = 0.01
min_s = 1
timeout_s = 30
[[segment]]
kind = "hold"
speed_rad_s = 12
duration_s = 6
"""


def test_the_daemons_cameras_measure_the_holds_of_its_jobs(tmp_path):
    import os
    import time
    home = tmp_path / "d"
    home.mkdir(mode=0o700)
    sock = home / "rigd.sock"
    (tmp_path / "one.toml").write_text(ONE_HOLD)
    # 2x, not 4x: paced, the daemon's rendered camera and its rig keep step even on a loaded
    # machine (4x with two busy loops beside the suite put the tip radius 0.64 mm off)
    serve = subprocess.Popen([sys.executable, "-m", "rigd.cli", "serve", "--sim", "--speedup", "2", "--socket", sock,
                              "--runs-dir", tmp_path / "runs", "--twin-preset", "none", "--serve-port", str(free_port()),
                              "--camera", "side=render:side,fps=10"], cwd=ROOT, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not sock.exists():
            assert serve.poll() is None and time.monotonic() < deadline, serve.stderr.read() if serve.poll() else ""
            time.sleep(0.1)
        p = _rigd("run", tmp_path / "one.toml", "--socket", sock, "--json", timeout=120)
        assert p.returncode == 0, p.stderr
        hold = json.loads(p.stdout)["segments"][1]
        c = hold["camera"]
        print(f"daemon: tip radius {c['tip_radius_m'] * 1e3:.2f} mm (truth {c['truth_tip_radius_m'] * 1e3:.2f}), "
              f"verticality {c['verticality_m'] * 1e3:.2f} (truth {c['truth_verticality_m'] * 1e3:.2f})")
        # measured 0.1 mm off on a quiet machine, 0.61-0.64 mm with two busy loops beside the
        # suite (the render falls behind the paced rig; not yet explained: issue 22's load work)
        assert abs(c["tip_radius_m"] - c["truth_tip_radius_m"]) < 0.75e-3
        assert abs(c["verticality_m"] - c["truth_verticality_m"]) < 0.5e-3
    finally:
        serve.send_signal(2)
        serve.wait(30)
    run = json.loads(next((tmp_path / "runs").iterdir()).joinpath("run.json").read_text())
    assert run["status"] == "completed" and run["cameras"]["side"]["frames"] >= 40
    # the daemon's run.json holds its jobs' camera holds, which twin fit reads
    assert [h["setpoint_rad_s"] for h in run["camera_holds"]] == [12.0] and run["camera_holds"][0]["camera"]["measured"]
