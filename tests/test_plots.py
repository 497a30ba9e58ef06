"""The thesis's pictures of a run (issue 15): a run in virtual time on the benchmark twin
held before the jump (5 rad/s, the wide branch) and past it (8.7 rad/s, the narrow branch
with a node). The pictures' data is checked, not only that files appear."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

SCHEDULE = """name = "jump"
[[segment]]
kind = "ramp"
to_rad_s = 5.0
duration_s = 3
[[segment]]
kind = "hold"
speed_rad_s = 5.0
duration_s = 10
[[segment]]
kind = "ramp"
to_rad_s = 8.7
duration_s = 3
[[segment]]
kind = "hold"
speed_rad_s = 8.7
duration_s = 10
[[segment]]
kind = "ramp"
to_rad_s = 12
duration_s = 2
[[segment]]
kind = "hold"
speed_rad_s = 12
duration_s = 6
"""


def rigd(*args, check=True):
    p = subprocess.run([sys.executable, "-m", "rigd.cli", *args], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "RIGD_PROGRESS": "0"})
    if check:
        assert p.returncode == 0, p.stderr
    return p


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("jump")
    (d / "jump.toml").write_text(SCHEDULE)
    rigd("run", str(d / "jump.toml"), "--sim", "--twin-preset", "russell-anderson-1977", "--runs-dir", str(d / "runs"))
    return next((d / "runs").iterdir())


def picture(run_dir, kind, tmp_path, *window):
    out = tmp_path / f"{kind}.png"
    data = json.loads(rigd("plot", kind, str(run_dir), *window, "-o", str(out), "--json").stdout)
    img = np.asarray(Image.open(out).convert("L"))
    assert img.shape[0] > 300 and (img < 128).mean() > 0.005, "a blank picture"
    return data


def test_the_superposition_past_the_jump_has_the_node_and_before_it_none(run_dir, tmp_path):
    before = picture(run_dir, "superposition", tmp_path, "--speed", "5")
    after = picture(run_dir, "superposition", tmp_path, "--speed", "8.7")
    # each over its hold's settled half: 5 s of shapes, logged at up to 25 Hz (110 here)
    assert before["shapes"] >= 100 and after["shapes"] >= 100
    assert before["node"] is None
    from rigd.plots.run_data import RunData
    t, r = RunData.load(run_dir).series("/twin/node_radius_m")
    for d in (after, picture(run_dir, "superposition", tmp_path, "--speed", "12")):
        node = d["node"]
        assert node is not None, d
        twin = r[(t >= d["from_s"]) & (t <= d["to_s"])]
        # the envelope is the largest radius each point of the line reaches over the window,
        # so its waist is at least the twin's node radius and, for a steady whirl, near it
        # (measured: 5.38 mm against the twin's 5.33 mm at 8.7 rad/s; 1.4 mm against 0.07 at 12)
        assert twin.max() - 1e-6 <= node["radius_m"] <= twin.max() + 0.0015, (node, twin.max())
        assert 0.45 < node["arc_m"] < 0.6, node                     # along the 0.654 m line
    # a window by time gives the same picture as the hold's settled half
    again = picture(run_dir, "superposition", tmp_path, "--from-s", str(after["from_s"]), "--to-s", str(after["to_s"]))
    assert again["shapes"] == after["shapes"] and again["node"] == pytest.approx(after["node"])


def test_the_tip_path_radius_is_the_twins_tip_radius(run_dir, tmp_path):
    for speed, expect in (("5", 0.505), ("8.7", 0.1125)):
        d = picture(run_dir, "tip-path", tmp_path, "--speed", speed)
        # shapes at 25 Hz against the scalar at every twin sample: 2.3e-6 m apart on a settled
        # hold, 5.8e-6 m on this 10 s one past the jump (the line still drifts as it settles)
        assert d["path_radius_m"] == pytest.approx(d["twin_tip_radius_m"], abs=1.2e-5)
        assert d["path_radius_m"] == pytest.approx(expect, rel=0.01)       # the branch it is on
        # a near-steady circle: the narrow branch still settles 8 s after the jump (1.06 cm)
        assert d["path_radius_spread_m"] < 0.015


def test_every_hold_segment_is_on_the_curves_over_the_branch_and_table_a1(run_dir, tmp_path):
    out = tmp_path / "curves.png"
    d = json.loads(rigd("plot", "curves", str(run_dir), "-o", str(out), "--json").stdout)
    meta = json.loads((run_dir / "run.json").read_text())
    holds = [s for s in meta["segments"] if s["kind"] == "hold"]
    assert [h["segment"] for h in d["holds"]] == [s["segment"] for s in holds]
    for point, seg in zip(d["holds"], holds):
        assert point["speed_rad_s"] == pytest.approx(seg["setpoint_rad_s"], abs=0.01)
    wide, narrow, fast = d["holds"]
    assert wide["twin_tip_radius_m"] > 0.45 > 0.15 > narrow["twin_tip_radius_m"]
    # the benchmark twin's branch folds twice around the jump (5.8 .. 7.2 rad/s)
    assert len(d["folds"]) == 2 and all(5.8 < f["omega_rad_s"] < 7.3 for f in d["folds"])
    assert len(d["reference"]) == 13                               # Table A.1, both columns
    assert Image.open(out).size[0] > 800


def test_the_live_curves_view_has_the_same_hold_points(run_dir):
    from rigd.plots.curves import hold_points
    from rigd.plots.run_data import RunData
    from rerun.chunk import RrdReader
    last = {}
    for chunk in RrdReader(str(run_dir / "run.rrd")).stream():
        if str(chunk.entity_path) in ("/curves/tip_radius_m", "/curves/verticality_m"):
            batch = chunk.to_record_batch()
            last[str(chunk.entity_path)] = batch.column("Points2D:positions").to_pylist()[-1]
    points = hold_points(RunData.load(run_dir))
    for q in ("tip_radius_m", "verticality_m"):
        live = np.asarray(last[f"/curves/{q}"])              # x: 10 per rad/s, y: -cm
        assert len(live) == len(points) == 3
        assert live[:, 0] / 10 == pytest.approx([p["speed_rad_s"] for p in points], abs=0.01)
        assert -live[:, 1] / 100 == pytest.approx([p[f"twin_{q}"] for p in points], abs=2e-4)


def test_export_segments_has_one_row_per_segment_with_run_json_figures(run_dir):
    import csv
    text = rigd("export", str(run_dir), "--segments", "-").stdout
    rows = list(csv.DictReader(text.splitlines()))
    meta = json.loads((run_dir / "run.json").read_text())
    assert [r["kind"] for r in rows] == [s["kind"] for s in meta["segments"]] == ["ramp", "hold"] * 3
    for r, s in zip(rows, meta["segments"]):
        if s["rms_error_rad_s"] is not None:
            assert float(r["rms_error_rad_s"]) == pytest.approx(s["rms_error_rad_s"], rel=1e-8)
    assert float(rows[3]["twin_tip_radius_m"]) == pytest.approx(0.1125, rel=0.01) and rows[2]["twin_tip_radius_m"] == ""


def test_twin_run_draws_the_superposition_of_its_last_seconds(tmp_path):
    out = tmp_path / "sup.png"
    d = json.loads(rigd("twin", "run", "--preset", "russell-anderson-1977", "--omega", "8.711", "--duration", "14",
                        "--superposition", str(out), "--json").stdout)
    assert d["window_s"] == [12.0, 14.0] and d["shapes"] == 201 and out.stat().st_size > 20_000
    assert d["node"] is not None and d["node"]["radius_m"] < 0.025


@pytest.mark.parametrize("args, says", [
    (["superposition", "{nowhere}"], "not a run folder"),
    (["superposition", "{run}", "--speed", "7"], "no hold segment at 7 rad/s (holds at: 5, 8.7, 12 rad/s)"),
    (["superposition", "{run}", "--segment", "3"], "--segment 3: no hold segment by that name (holds: 2, 4, 6)"),
    (["superposition", "{run}", "--speed", "nan"], "--speed nan: not a number"),
    (["superposition", "{run}", "--from-s", "40", "--to-s", "50"], "no tether shapes in 40 s to 50 s"),
    (["tip-path", "{run}", "--from-s", "5", "--to-s", "2"], "the window needs from < to"),
    (["superposition", "{run}", "--speed", "5", "--from-s", "1"], "either --speed/--segment or --from-s/--to-s"),
])
def test_bad_windows_get_one_line_and_exit_2(run_dir, tmp_path, args, says):
    args = [a.format(run=run_dir, nowhere=tmp_path / "nowhere") for a in args]
    p = rigd("plot", *args, check=False)
    assert p.returncode == 2 and says in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not list(Path(run_dir).glob("*.png"))                        # nothing written


def test_the_run_blueprint_has_superposition_views_on_the_last_two_seconds(tmp_path):
    from rerun.chunk import RrdReader
    from rigd.record.blueprint import run_blueprint
    path = tmp_path / "b.rbl"
    run_blueprint().save("rigd", str(path))
    reader = RrdReader(str(path))
    ranges = [c.to_record_batch().column("VisibleTimeRanges:ranges").to_pylist()[-1]
              for b in reader.blueprints() for c in reader.stream(store=b)
              if "VisibleTimeRanges:ranges" in c.to_record_batch().schema.names]
    # the two superposition views on the last 2 s; every other view (the time series) on the
    # whole recording (open bounds), so the plots show the whole run
    last_two = [r for r in ranges if r == [{"timeline": "time", "range": {"start": -2_000_000_000, "end": 0}}]]
    whole = [r for r in ranges if r == [{"timeline": "time", "range": {"start": None, "end": None}}]]
    assert len(last_two) == 2 and len(whole) == len(ranges) - 2 and whole, ranges


def in_process(capsys, *args) -> tuple[int, str]:
    from rigd.cli import main
    code = main(list(args))
    return code, capsys.readouterr().err


def test_the_run_folders_own_files_and_bad_outputs_are_refused_and_nothing_is_written(run_dir, tmp_path, capsys):
    before = {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir()}
    cases = [
        (["plot", "superposition", str(run_dir), "--speed", "5", "-o", str(run_dir / "run.json")], "must end in .png"),
        (["plot", "tip-path", str(run_dir), "--speed", "5", "-o", str(tmp_path / "x.txt")], "must end in .png"),
        (["plot", "tip-path", str(run_dir), "--speed", "5", "-o", str(tmp_path)], "is a folder"),
        (["plot", "curves", str(run_dir), "-o", str(tmp_path / "no" / "c.png")], "does not exist"),
        (["report", str(run_dir), "-o", str(run_dir / "run.json")], "must end in .html"),
        (["export", str(run_dir), "--segments", str(run_dir / "run.json")], "the run folder's own run.json"),
        (["export", str(run_dir), "--csv", str(run_dir / "link.tlog")], "the run folder's own link.tlog"),
        (["export", str(run_dir), "--csv", "-", "--segments", "-"], "the same as --csv"),
        (["plot", "superposition", str(run_dir), "--speed", "5", "--segment", "2"], "either --speed or --segment"),
    ]
    for args, says in cases:
        code, err = in_process(capsys, *args)
        assert code == 2 and says in err and len(err.strip().splitlines()) == 1, (args, err)
    assert {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir()} == before
    assert not list(tmp_path.iterdir())


def test_twin_run_refuses_a_bad_speed_or_picture_before_any_work(tmp_path, capsys):
    csv_path = tmp_path / "x.csv"
    for args, says in ((["--omega", "nan"], "--omega nan"), (["--omega", "inf"], "--omega inf"),
                       (["--omega", "5", "--tip-path", str(tmp_path / "t.txt")], "--tip-path"),
                       (["--omega", "5", "--window-s", "0:1"], "--window-s: only with")):
        code, err = in_process(capsys, "twin", "run", "--preset", "russell-anderson-1977", "--duration", "1",
                               "--csv", str(csv_path), *args)
        assert code == 2 and says in err, (args, err)
        assert not csv_path.exists()                          # nothing half-written


def test_a_damaged_recording_is_one_line_naming_it(run_dir, tmp_path, capsys):
    import shutil
    bad = tmp_path / "bad"
    shutil.copytree(run_dir, bad)
    with open(bad / "run.rrd", "r+b") as fh:
        fh.truncate(4000)
    for args in (["plot", "curves", str(bad)], ["export", str(bad), "--segments", "-"]):
        code, err = in_process(capsys, *args)
        assert code == 2 and "run.rrd" in err and "cannot be read" in err and len(err.strip().splitlines()) == 1, err


def test_a_hold_cut_short_is_labelled_so_and_left_off_the_curves(run_dir):
    from rigd.plots.curves import hold_points
    from rigd.plots.run_data import RunData
    from rigd.schedule.events import SEGMENT_DONE
    run = RunData.load(run_dir)
    scalars, events, shapes = run._channels
    # the last hold's end never came (the run was stopped in it): no done event, and run.json
    # has no figures for it
    last = max(k for k, (_, text) in enumerate(events) if SEGMENT_DONE.match(text))
    run.__dict__["_channels"] = (scalars, events[:last] + events[last + 1:], shapes)
    run.meta = {**run.meta, "status": "interrupted", "segments": run.meta["segments"][:-1]}
    run.__dict__.pop("windows", None)
    cut = run.holds()[-1]
    assert cut.cut and "cut short at" in cut.label
    assert [p["segment"] for p in hold_points(run)] == [w.segment for w in run.holds()[:-1]]
