"""Issue 25 on the virtual rig, in virtual time (--speedup max): shape segments run as planned,
and what they did is in run.json, the final lines and the report. The twin's branch is the
judge of the branch ended on; the true line (--sim-tether) differs from the twin."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from fil_support import ROOT

BENCH = "russell-anderson-1977"
TRUE_CD = 0.30                     # the virtual rig's line; the twin's preset has 0.25


def _rigd(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "rigd.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def _run(tmp_path, text, *more):
    f = tmp_path / "s.toml"
    f.write_text(text)
    p = _rigd("run", f, "--sim", "--speedup", "max", "--runs-dir", tmp_path / "runs", *more)
    assert p.returncode == 0, p.stderr
    return p


def _shape_holds(segments):
    """The shape segments' holds: their `shape` has the results (the other primitives' only a role)."""
    return [s for s in segments if s.get("shape") and "role" not in s["shape"]]


V60 = """name = "hold 60 cm"
max_speed_rad_s = 25
[[segment]]
kind = "shape"
verticality = "60 cm"
duration_s = 10
rate = 4
"""


def test_without_a_camera_60_cm_is_held_by_feedforward_within_the_twins_error(tmp_path):
    """The rig's line with cd 0.30 against the twin's 0.25, no camera: the speed is the twin's
    inversion (13.288 rad/s), the twin hangs at 60 cm, and the true line at the speed the rig
    held hangs within the twin's error of it (its own steady whirl there: measured 60.8 cm,
    +1.4 %); the run says feedforward only, in its events and its lines."""
    from rigd.twin.invert import BranchMap
    from rigd.twin.presets import load_twin_config
    p = _run(tmp_path, V60, "--sim-tether", f"drag.cd={TRUE_CD}", "--json")
    out = json.loads(p.stdout)
    hold, = _shape_holds(out["segments"])
    r = hold["shape"]
    assert r["control"] == "feedforward only" and r["branch"] == "single" and r["ended_on_branch"] == "single"
    assert r["speed_rad_s"] == pytest.approx(13.29, abs=0.05) and hold["setpoint_rad_s"] == r["speed_rad_s"]
    assert hold["true_mean_rad_s"] == pytest.approx(r["speed_rad_s"], rel=2e-3)
    assert r["twin_verticality_m"] == pytest.approx(0.60, rel=0.005)      # measured 0.6000
    assert r["reached_s"] is not None and r["reached_s"] < 10.0
    # the true line (the virtual rig's MuJoCo tether, cd 0.30) at the speed held: its steady whirl
    true = BranchMap(load_twin_config("spiderwire-58in", overrides=[f"drag.cd={TRUE_CD}"]), 14.0)
    s, = true.invert("speed", hold["true_mean_rad_s"])
    twin_error = s.verticality_m - 0.60
    print(f"\nheld {hold['true_mean_rad_s']:.4f} rad/s: true line {s.verticality_m:.4f} m ({twin_error / 0.6:+.2%})")
    assert 0.005 < twin_error / 0.60 < 0.03             # more drag hangs lower: +1.4 % measured
    from rigd.plots.run_data import RunData
    from rigd.record.shape_results import result_lines
    folder = next((tmp_path / "runs").iterdir())
    run = RunData.load(folder)
    assert _shape_holds(run.meta["segments"])[0]["shape"]["twin_verticality_m"] == \
        pytest.approx(r["twin_verticality_m"])
    said = [text for _, text in run.events if text.startswith("shape segment 1:")]
    assert said and "feedforward only" in said[0], run.events
    line, = result_lines(run.meta["segments"])        # what rigd run prints after its table
    assert "measured: no camera measured it" in line and line.endswith("feedforward only"), line
    assert "ended on the single branch" in line and "twin 0.6000 m" in line, line


def test_with_a_rendered_camera_the_outer_loop_brings_60_cm_to_the_cameras_accuracy(tmp_path):
    """The same line, a rendered side camera (5 frames/s): the outer loop moves the speed off
    the twin's inversion until the camera sees 60 cm, within 2 % (the issue's bar; measured
    +0.19 %, the rendered truth +0.16 %, where feedforward alone left +1.4 %), never past the
    speed limit, and the run says it was closed on the cameras' shape."""
    pytest.importorskip("cv2")
    from rigd.plots.run_data import RunData
    _run(tmp_path, V60.replace("duration_s = 10", "duration_s = 24"), "--sim-tether", f"drag.cd={TRUE_CD}",
         "--camera", "side=render:side,fps=5")
    folder = next((tmp_path / "runs").iterdir())
    run = RunData.load(folder)
    hold, = _shape_holds(run.meta["segments"])
    r, cam = hold["shape"], hold["camera"]
    print(f"\nmeasured {hold['measured_verticality_m']:.5f} m, truth {cam['truth_verticality_m']:.5f} m, twin "
          f"{r['twin_verticality_m']:.5f} m, speed {r['speed_rad_s_twin']:.4f} -> {r['speed_rad_s']:.4f} rad/s; "
          f"{r['control']}")
    assert hold["measured_verticality_m"] == pytest.approx(0.60, rel=0.02)
    assert hold["measured_verticality_m"] == pytest.approx(0.60, rel=0.004)          # measured +0.19 %
    assert cam["truth_verticality_m"] == pytest.approx(0.60, rel=0.004)              # the line itself: +0.16 %
    first = r["outer_loop"]["corrections"][0]
    assert first["measured_m"] == pytest.approx(0.6084, abs=0.002)     # what feedforward alone gave
    assert r["speed_rad_s"] > r["speed_rad_s_twin"] + 0.05 and r["speed_rad_s"] <= 25.0    # more drag: faster
    assert r["control"].startswith("closed on the cameras' shape") and r["reached_by"] == "cameras"
    from rigd.plots.curves import hold_points
    point, = hold_points(run)                         # the curves plot: asked against achieved
    assert point["asked_verticality_m"] == 0.60 and point["measured_verticality_m"] == hold["measured_verticality_m"]
    said = [text for _, text in run.events if text.startswith("shape segment 1:")]
    assert "closed on the cameras' shape" in said[0] and any("setpoint 13.2883 ->" in x for x in said), said


def test_the_outer_loop_stops_at_the_speed_limit_and_says_so(tmp_path):
    """A limit of 13.35 rad/s: the twin's 13.288 is within it, the true line's 60 cm (13.42)
    is not. The loop goes to the limit and no further, and the event and the result say so."""
    pytest.importorskip("cv2")
    from rigd.plots.run_data import RunData
    from rigd.record.shape_results import result_lines
    text = V60.replace("max_speed_rad_s = 25", "max_speed_rad_s = 13.35").replace("duration_s = 10", "duration_s = 14")
    _run(tmp_path, text, "--sim-tether", f"drag.cd={TRUE_CD}", "--camera", "side=render:side,fps=5")
    run = RunData.load(next((tmp_path / "runs").iterdir()))
    hold, = _shape_holds(run.meta["segments"])
    r = hold["shape"]
    assert r["speed_rad_s"] == pytest.approx(13.35) and r["limited_by"] == "speed limit"
    assert max(s["setpoint_rad_s"] for s in run.meta["segments"]) <= 13.35
    assert max(run.series("/rig/setpoint_rad_s")[1]) <= 13.35 + 1e-9
    said = [text for _, text in run.events if "beyond the speed limit" in text]
    assert len(said) == 1 and "held at 13.3500 rad/s, short of it" in said[0], run.events
    line, = result_lines(run.meta["segments"])
    assert "stopped short at the speed limit" in line, line


NARROW_WIDE = f"""name = "narrow then wide at 7"
max_speed_rad_s = 25
[[segment]]
kind = "shape"
speed = 7.0
branch = "narrow"
duration_s = 8
[[segment]]
kind = "shape"
speed = 7.0
branch = "wide"
duration_s = 8
"""


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("shape-bench")
    p = _run(tmp, NARROW_WIDE, "--twin-preset", BENCH, "--json")
    folder = next((tmp / "runs").iterdir())
    return json.loads(p.stdout), folder


def test_inside_the_band_the_narrow_whirl_is_reached_from_above_and_the_wide_from_below(bench_run):
    """At 7.0 rad/s, between the folds (6.82, 7.13): the narrow whirl (21.1 cm) past the upper
    fold and back down, then the wide one (44.6 cm) at the same speed by going below the lower
    fold first; the twin ends on each, and holds it within 1 % (measured +0.00 % and +0.20 %)."""
    out, _ = bench_run
    segs = out["segments"]
    assert [s["segment"] for s in segs] == ["1.1", "1.2", "1.3", "1.4", "2.1", "2.2", "2.3", "2.4"]
    above, below = segs[1], segs[5]               # the dwells: where the line jumps
    assert above["kind"] == "hold" and above["true_mean_rad_s"] > 7.131 * 1.05
    assert below["kind"] == "hold" and below["true_mean_rad_s"] < 6.820 * 0.95
    narrow, wide = _shape_holds(segs)
    for r, branch, tip in ((narrow["shape"], "narrow", 0.2108), (wide["shape"], "wide", 0.4457)):
        print(f"\n{branch}: twin {r['twin_tip_radius_m']:.4f} m against {r['expected_tip_radius_m']:.4f} "
              f"({r['twin_tip_radius_m'] / r['expected_tip_radius_m'] - 1:+.2%}), reached after {r['reached_s']} s")
        assert r["branch"] == branch and r["ended_on_branch"] == branch and r["in_band"]
        assert r["expected_tip_radius_m"] == pytest.approx(tip, abs=5e-4)
        assert r["twin_tip_radius_m"] == pytest.approx(r["expected_tip_radius_m"], rel=0.01)
        assert r["reached_s"] is not None
    assert narrow["true_mean_rad_s"] == pytest.approx(7.0, rel=1e-3) == wide["true_mean_rad_s"]
    # nothing above the path's top (the upper fold's 8 %), nothing past the limit
    assert max(s["setpoint_rad_s"] for s in segs) == pytest.approx(7.131 * 1.08, abs=0.01)


def test_the_report_carries_asked_against_achieved(bench_run, tmp_path):
    import re
    from rigd.cli import main
    _, folder = bench_run
    assert main(["report", str(folder), "-o", str(tmp_path / "r.html"), "--no-branch"]) == 0
    html = (tmp_path / "r.html").read_text()
    rows = re.findall(r'<tr class="shape">(.*?)</tr>', html)
    assert len(rows) == 2
    cells = [re.findall(r'class="([a-z_]+)[^"]*" data-value="([^"]*)"', r) for r in rows]
    got = [{k: json.loads(v.replace("&quot;", '"')) for k, v in c} for c in cells]
    assert [g["ended_on_branch"] for g in got] == ["narrow", "wide"]
    assert [g["asked"] for g in got] == ["speed 7 rad/s"] * 2
    assert got[0]["twin_tip_radius_m"] == pytest.approx(0.2108, rel=0.01)
    assert [g["control"] for g in got] == ["the asked speed (a speed on a branch: no shape to correct)"] * 2
    assert "hold the shape speed 7 rad/s on the narrow branch for 8 s" in html


@pytest.mark.parametrize("example, preset, words", [
    ("shape-benchmark.toml", BENCH, ["verticality 0.6 m -> 2.9463 rad/s on the wide branch",
                                     "speed 7 rad/s -> 7.0000 rad/s on the narrow (asked) branch",
                                     "2.946 -> 7.702 -> 7.000, held 60 s"]),
    ("shape-spiderwire.toml", "spiderwire-58in", ["verticality 0.6 m -> 13.288"]),
])
def test_the_examples_dry_run(example, preset, words, capsys):
    from rigd.cli import main
    assert main(["run", str(ROOT / "examples" / example), "--sim", "--dry-run", "--twin-preset", preset]) == 0
    out = capsys.readouterr().out
    for w in words:
        assert w in out, out


def test_a_shape_hold_cut_short_says_so_in_its_line(tmp_path):
    """A trip (here the run's max_time_s) in a shape hold: the segment has no result, and
    the lines said nothing of it; now one says it was cut and where a resume starts it."""
    f = tmp_path / "s.toml"
    f.write_text('name = "cut"\nmax_speed_rad_s = 12\n[abort]\nmax_time_s = 3\n[[segment]]\nkind = "shape"\n'
                 'speed = 2.0\nduration_s = 10\nrate = 4\n')
    p = _rigd("run", f, "--sim", "--speedup", "max", "--twin-preset", BENCH, "--runs-dir", tmp_path / "runs")
    assert p.returncode != 0
    assert "shape segment 1: asked speed 2 rad/s: CUT in its hold, at 1.2: no result; a resume starts it again " \
           "from 1.1" in p.stdout, p.stdout


def test_just_past_the_fold_under_a_low_limit_the_line_still_lands_on_the_narrow_branch(tmp_path):
    """Review 25b: a hold at 7.16 (just past the upper fold, the line still wide) then narrow
    7.0 went straight down and ended on the wide branch; and a limit of 7.5 (under the path's
    7.70) refused every narrow target. Now the path goes to the limit (5.2 % past the fold),
    dwells there 9.9 s and comes back; the twin ends on the narrow whirl (measured: 0.2108 m)."""
    p = _run(tmp_path, 'name = "s72"\nmax_speed_rad_s = 7.5\n[[segment]]\nkind = "hold"\nspeed_rad_s = 7.16\n'
                       'duration_s = 1\n[[segment]]\nkind = "shape"\nspeed = 7.0\nbranch = "narrow"\n'
                       'duration_s = 8\n', "--twin-preset", BENCH, "--json")
    segs = json.loads(p.stdout)["segments"]
    dwell = segs[2]
    assert dwell["segment"] == "2.2" and dwell["kind"] == "hold" and dwell["true_mean_rad_s"] == \
        pytest.approx(7.5, abs=0.01) and dwell["duration_s"] == pytest.approx(9.9, abs=0.1)
    hold, = _shape_holds(segs)
    r = hold["shape"]
    assert r["ended_on_branch"] == "narrow" and r["twin_tip_radius_m"] == pytest.approx(0.2108, rel=0.01), r
    assert max(s["setpoint_rad_s"] for s in segs) <= 7.5 + 1e-9
