"""Issue 25: a shape asked, the speed that gives it (rigd.twin.invert, `rigd twin invert`),
and shape segments refused or planned at load (`rigd run --dry-run`): no motor moves here."""
from __future__ import annotations

import json
import subprocess

import pytest


BENCH = "russell-anderson-1977"


@pytest.fixture
def rigd_here(capsys):
    """rigd's main in this process (no interpreter start per call), as a CompletedProcess."""
    from rigd.cli import main

    def call(*args):
        rc = main([str(a) for a in args])
        out = capsys.readouterr()
        return subprocess.CompletedProcess(args, rc, out.out, out.err)
    return call


@pytest.fixture(scope="module")
def bench_map():
    from rigd.twin.invert import BranchMap, ceiling_for
    from rigd.twin.presets import load_twin_config
    return BranchMap(load_twin_config(BENCH), ceiling_for(30.0))


def test_the_inverted_speed_gives_the_asked_shape_on_the_branch_solver(bench_map):
    """Each solution is an equilibrium of the branch solver with the asked value (to 1e-6 m),
    and the band is the folds' (7.13 and 6.82 rad/s, README)."""
    from rigd.twin.branch import SteadySolver, refine_at, trace_branch
    lower, upper = bench_map.band
    assert upper == pytest.approx(7.1307, abs=2e-3) and lower == pytest.approx(6.8196, abs=2e-3)
    sols = bench_map.invert("tip_radius", 0.43)
    # the wide branch rises to 0.507 m and falls back: 0.43 m twice on it, and nowhere else
    assert [s.branch for s in sols] == ["wide", "wide"]
    assert [s.in_band for s in sols] == [False, True]
    for s in sols:
        assert s.tip_radius_m == pytest.approx(0.43, abs=1e-6) and s.stable
    # independently: the branch solver's own equilibria at the speed found
    cfg = bench_map.cfg
    solver, raw = SteadySolver(cfg), []
    trace_branch(cfg, 0.0, 8.0, solver=solver, raw=raw, stability=False)
    y = refine_at(solver, raw, sols[1].omega_rad_s)[0]
    assert solver.observe(y[:-1], y[-1]).tip_radius_m == pytest.approx(0.43, abs=1e-5)


def test_inside_the_band_the_narrow_whirl_goes_past_the_upper_fold_and_the_wide_comes_from_below(bench_map):
    from rigd.twin.invert import plan_path
    narrow, = [s for s in bench_map.invert("speed", 7.0) if s.branch == "narrow"]
    wide, = [s for s in bench_map.invert("speed", 7.0) if s.branch == "wide"]
    middle, = [s for s in bench_map.invert("speed", 7.0) if s.branch == "middle"]
    assert narrow.stable and wide.stable and not middle.stable
    assert narrow.tip_radius_m == pytest.approx(0.2109, abs=5e-4) and wide.tip_radius_m == pytest.approx(0.4457, abs=5e-4)
    lower, upper = bench_map.band
    up = plan_path(narrow, bench_map, 0.0)
    assert [w.speed_rad_s for w in up] == pytest.approx([upper * 1.08, 7.0], abs=1e-3) and up[0].dwell_s > 0
    assert [w.speed_rad_s for w in plan_path(narrow, bench_map, 8.0)] == pytest.approx([7.0])   # already past it
    assert [w.speed_rad_s for w in plan_path(wide, bench_map, 0.0)] == pytest.approx([7.0])     # from below
    down = plan_path(wide, bench_map, 8.0)                       # from the narrow side: below the band first
    assert [w.speed_rad_s for w in down] == pytest.approx([lower * 0.92, 7.0]) and down[0].dwell_s > 0


def test_twin_invert_in_words_and_json(rigd_here):
    p = rigd_here("twin", "invert", "--preset", BENCH, "--tip-radius", "21 cm")
    assert p.returncode == 0, p.stderr
    assert "narrow branch (in the band), stable" in p.stdout and "<- chosen" in p.stdout
    assert "past the upper fold (7.131 rad/s)" in p.stdout and "hysteresis band 6.820-7.131" in p.stdout
    p = rigd_here("twin", "invert", "--preset", BENCH, "--tip-radius", "8.27 in", "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["target_m"] == pytest.approx(0.210058) and len(out["solutions"]) == 1
    s = out["solutions"][0]
    assert s["branch"] == "narrow" and s["stable"] and s["in_band"] and s["path_within_limit"]
    assert [w["speed_rad_s"] for w in s["path"]][-1] == pytest.approx(out["chosen_rad_s"])


@pytest.mark.parametrize("args, words", [
    (("--preset", BENCH, "--tip-radius", "30 cm", "--branch", "narrow"),
     "tip radius 0.3 m on the narrow branch: no steady whirl gives it; the reachable tip radius of "
     "russell-anderson-1977 up to 30 rad/s: wide branch 0.229-0.507 m"),
    # the narrow branch's traced points straddle 9 cm between 10.262 rad/s (0.0905 m) and 10.378
    # (0.0895 m); at 10.0 rad/s its whirl is 0.0930 m wide: 10.32 is the speed, 10.0 was not
    (("--preset", BENCH, "--tip-radius", "9 cm", "--max-speed", "9"),
     "tip radius 0.09 m: needs 10.321 rad/s, above the speed limit 9 rad/s (refused, not clipped)"),
    (("--preset", BENCH, "--tip-radius", "60"), "--tip-radius 60: 60: give the unit"),     # as written, not 60.0
    (("--preset", BENCH, "--tip-radius", "21 cm", "--max-speed", "7.2"), "the path goes to 7.274 rad/s"),
    # the reachable range's end with the digits that tell it from the asked value (read "0.550-1.473 m")
    (("--preset", "spiderwire-58in", "--verticality", "55 cm", "--max-speed", "14.119"),
     "up to 14.119 rad/s: 0.5501-1.473 m"),
])
def test_twin_invert_refuses_in_one_line(args, words, rigd_here):
    p = rigd_here("twin", "invert", *args)
    assert p.returncode == 2 and p.stdout == ""
    assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
    assert words in p.stderr, p.stderr


SHAPE = """name = "shape"
max_speed_rad_s = {limit}
[[segment]]
kind = "shape"
{ask}
duration_s = 10
{extra}
"""


def _dry(run, tmp_path, text, *more):
    f = tmp_path / "s.toml"
    f.write_text(text)
    return run("run", f, "--sim", "--dry-run", "--twin-preset", BENCH, *more)


def test_dry_run_prints_the_planned_speed_path_and_the_expected_shape(tmp_path, rigd_here):
    p = _dry(rigd_here, tmp_path, SHAPE.format(limit=30, ask='speed = 7.0', extra='branch = "narrow"'), "--json")
    assert p.returncode == 0, p.stderr
    plan = json.loads(p.stdout)
    rows = [(r["segment"], r["kind"], round(r["to_rad_s"], 3)) for r in plan["segments"]]
    assert rows == [("1.1", "ramp", 7.702), ("1.2", "hold", 7.702), ("1.3", "ramp", 7.0), ("1.4", "hold", 7.0)]
    shape, = plan["shapes"]
    assert shape["branch"] == "narrow" and shape["in_band"] and shape["control"].startswith("the asked speed")
    assert shape["expected_tip_radius_m"] == pytest.approx(0.2109, abs=5e-4)
    p = _dry(rigd_here, tmp_path, SHAPE.format(limit=30, ask='speed = 7.0', extra='branch = "narrow"'))
    assert "shape segment 1: speed 7 rad/s -> 7.0000 rad/s on the narrow (asked) branch, inside the hysteresis " \
           "band" in p.stdout
    assert "speed path (rad/s) 0.000 -> 7.702 -> 7.000, held 10 s" in p.stdout


@pytest.mark.parametrize("limit, ask, extra, words", [
    (30, 'tip_radius = "60 cm"', "", "tip radius 0.6 m: no steady whirl gives it; the reachable tip radius"),
    (30, 'tip_radius = "36.7 cm"', 'branch = "narrow"', "on the narrow branch: no steady whirl gives it"),
    (30, 'speed = 20', 'branch = "narrow"', "is unstable (growth rate +"),
    (7.2, 'speed = 7.0', 'branch = "narrow"', "the path goes to 7.274 rad/s (past the upper fold (7.131 rad/s)"),
    (30, 'verticality = 0.5', "", "verticality: 0.5: give the unit"),
    (30, 'verticality = "50 cm"\ntip_radius = "20 cm"', "", "give verticality, tip_radius or speed, one of them"),
])
def test_a_shape_that_cannot_be_held_is_refused_at_dry_run_in_one_line(tmp_path, limit, ask, extra, words,
                                                                      rigd_here):
    p = _dry(rigd_here, tmp_path, SHAPE.format(limit=limit, ask=ask, extra=extra))
    assert p.returncode == 2 and p.stdout == "", p.stdout
    assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
    assert words in p.stderr and str(tmp_path / "s.toml") in p.stderr, p.stderr


def test_a_target_past_control_max_speed_is_refused_not_clipped(tmp_path, rigd_here):
    """The rig's own limit counts too: 9 cm of tip radius needs 10.321 rad/s on the benchmark."""
    p = _dry(rigd_here, tmp_path, SHAPE.format(limit=60, ask='tip_radius = "9 cm"', extra=""), "--set", "control.max_speed_rad_s=9")
    assert p.returncode == 2 and "above the speed limit 9 rad/s (refused, not clipped)" in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_a_shape_inside_a_repeat_or_without_a_twin_is_refused(tmp_path, rigd_here):
    f = tmp_path / "r.toml"
    f.write_text('name = "r"\n[[segment]]\nkind = "repeat"\ncount = 2\n'
                 'segment = [{ kind = "shape", verticality = "60 cm", duration_s = 5 }]\n')
    p = rigd_here("run", f, "--sim", "--dry-run")
    assert p.returncode == 2 and "a shape segment goes at the top level" in p.stderr, p.stderr
    f.write_text(SHAPE.format(limit=30, ask='verticality = "60 cm"', extra=""))
    p = rigd_here("run", f, "--sim", "--dry-run", "--twin-preset", "none")
    assert p.returncode == 2 and "give --twin-preset PRESET" in p.stderr, p.stderr


def _service(recorded):
    from rigd.control.loop import LoopSettings
    from rigd.control.model import MotorModel
    from rigd.service.daemon import RigService
    from rigd.service.runner import SimSession
    from rigd.sim_command import make_device
    from sim.plant import MotorParams
    device, _ = make_device(False)
    settings = LoopSettings(model=MotorModel.from_plant_params(MotorParams()), max_speed_rad_s=30.0)
    return RigService(SimSession(device, speedup=20.0), settings, recorded=recorded, threaded=False)


def test_a_daemon_job_resolves_its_shapes_on_the_daemons_own_twin():
    """`rigd run` without --sim or --port hands the file to the daemon, which inverts it on the
    twin it runs (not the client's --twin-preset); without a twin it refuses in one line."""
    from types import SimpleNamespace
    from rigd.service import protocol as P
    from rigd.twin.presets import load_twin_config
    text = SHAPE.format(limit=30, ask="speed = 7.0", extra='branch = "narrow"')
    twin = SimpleNamespace(cfg=load_twin_config(BENCH), load_torque=lambda: None, latest=None)
    service = _service(SimpleNamespace(twin=twin, on_event=lambda t, text: None, cameras=None))
    service.twin_preset = BENCH
    try:
        _, job = service._prepare_run(SimpleNamespace(schedule=text, from_segment=None))
    finally:
        service.session.close()
    assert [(p, s.kind, round(getattr(s, "to_rad_s", None) or s.speed_rad_s, 3)) for p, s in job.primitives] == \
        [("1.1", "ramp", 7.702), ("1.2", "hold", 7.702), ("1.3", "ramp", 7.0), ("1.4", "hold", 7.0)]
    assert job.primitives[-1][1].shape_tag["twin_preset"] == BENCH and job.watch is not None
    service = _service(None)
    try:
        with pytest.raises(P.BadRequest, match="segment 1 \\(shape\\).*rigd serve --twin-preset PRESET"):
            service._prepare_run(SimpleNamespace(schedule=text, from_segment=None))
    finally:
        service.session.close()


def test_a_daemon_job_with_shapes_resumes_its_cut_shape_segment_by_number(tmp_path, rigd_here, monkeypatch):
    """Review 25b: the daemon's CUT line promised "a resume starts it again from 1.1", and
    `--resume latest` (or --from) was then refused for a schedule with shape segments. Their
    parts are the daemon's plan, so the client names the shape segment by its number (the
    daemon starts it from its own path's first part); a run with no cut is refused in one line."""
    from rigd.schedule.model import load_schedule
    from rigd.service import serve_cli
    f = tmp_path / "s.toml"
    f.write_text(SHAPE.format(limit=30, ask='verticality = "60 cm"', extra="") +
                 '[[segment]]\nkind = "hold"\nspeed_rad_s = 2.0\nduration_s = 5\n')
    daemon = _FakeDaemon(BENCH, {})
    monkeypatch.setattr(serve_cli, "_connect", daemon)
    p = rigd_here("run", f, "--from", "1.3")
    assert p.returncode == 0 and daemon.sent["from_segment"] == "1", p.stderr
    assert "resuming from shape segment 1 again from its start on the daemon's plan" in p.stderr, p.stderr
    p = rigd_here("run", f, "--from", "2")
    assert p.returncode == 0 and daemon.sent["from_segment"] == "2", p.stderr
    cut = {"index": 3, "segment": "1.4", "kind": "hold", "of": 5,
           "shape": {"segment": "1", "asked": "verticality 0.6 m", "role": "hold", "restart_at": "1.1"}}
    job = {"job": "run", "status": "aborted", "segments_finished": 3, "cut_segment": cut,
           "schedule": {"name": "shape", "sha256": load_schedule(f).fingerprint()}}
    run = tmp_path / "runs" / "20261222-100000-session"
    run.mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"status": "stopped", "jobs": [job]}))
    p = rigd_here("run", f, "--resume", "latest", "--runs-dir", tmp_path / "runs")
    assert p.returncode == 0 and daemon.sent["from_segment"] == "1", p.stderr
    assert "segment 1.4 (hold), which it cut in 20261222-100000-session, is part of it" in p.stderr, p.stderr
    del job["cut_segment"]
    (run / "run.json").write_text(json.dumps({"status": "stopped", "jobs": [job]}))
    daemon.sent = None
    p = rigd_here("run", f, "--resume", "latest", "--runs-dir", tmp_path / "runs")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and daemon.sent is None, p.stderr
    assert "--from SEGMENT (a shape segment by its number) starts it part-way" in p.stderr, p.stderr


def test_the_daemons_page_plans_a_shape_example_on_the_daemons_twin():
    """The page's dry run (rigd.web.schedules) of examples/shape-benchmark.toml: the daemon's
    twin plans it as a job's would be; a daemon with no twin says so in one line."""
    from types import SimpleNamespace
    from rigd.twin.presets import load_twin_config
    from rigd.web.schedules import Schedules
    twin = SimpleNamespace(cfg=load_twin_config(BENCH), load_torque=lambda: None, latest=None)
    for recorded in (SimpleNamespace(twin=twin, on_event=lambda t, text: None, cameras=None), None):
        service = _service(recorded)
        service.twin_preset = BENCH
        try:
            got = Schedules(service.prepare_schedule, None).plan({"example": "shape-benchmark.toml"})
        finally:
            service.session.close()
        if recorded is not None:
            assert got["ok"], got
            assert [round(s["to_rad_s"], 3) for s in got["plan"]["segments"]][:6] == \
                [2.946, 2.946, 7.702, 7.702, 7.0, 7.0]
            assert [s["branch"] for s in got["plan"]["shapes"]] == ["wide", "narrow", "wide"]
        else:
            assert not got["ok"] and "segment 1 (shape)" in got["error"] and "rigd serve --twin-preset" in got["error"]


NARROW_AT_7 = SHAPE.format(limit=12, ask="speed = 7.0", extra='branch = "narrow"')


@pytest.mark.parametrize("start", ["1.4", "1.3", "1"])
def test_from_inside_a_shape_segment_starts_it_again_from_its_path(tmp_path, rigd_here, start):
    """--from 1.4 (the hold of the narrow whirl at 7.0) led in from rest straight to 7.0 and
    held the wide whirl: the path past the upper fold was skipped. A shape segment now starts
    from its first part whatever part is named, and --from 1 names it whole."""
    p = _dry(rigd_here, tmp_path, NARROW_AT_7, "--from", start, "--json")
    assert p.returncode == 0, p.stderr
    at = json.loads(p.stdout)["starts_at"]
    assert at["segment"] == "1.1" and at["index"] == 0, at
    assert start == "1.1" or "shape segment 1 from its start" in at["words"], at


def test_resume_of_a_cut_shape_hold_starts_the_shape_segment_again(tmp_path):
    """A run Ctrl-C'd in the hold (1.4) of the narrow whirl: --resume goes back to 1.1 (past
    the upper fold and down), not to the hold from rest."""
    from rigd.schedule.model import load_text
    from rigd.schedule.shape import resolve
    from rigd.service.resume import resume_point
    from rigd.twin.presets import load_twin_config
    sched = resolve(load_text(NARROW_AT_7, "n.toml"), load_twin_config(BENCH), 12.0, BENCH)
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({
        "schedule": sched.model_dump(), "status": "interrupted",
        "segments": [{"index": i} for i in range(3)], "cut_segment": {"index": 3, "segment": "1.4"}}))
    point = resume_point(str(run), sched)
    assert (point.segment, point.index) == ("1.1", 0)
    assert "shape segment 1 again from its start" in point.words and "(segment 1.4 (hold), which it cut in run" \
        in point.words, point.words


def test_a_narrow_target_just_past_the_upper_fold_goes_past_it_by_the_margin_first(bench_map):
    """7.16 rad/s narrow, 0.4 % past the upper fold (7.131): planned straight there, the line
    stayed wide through the hold. Now it is planned as a band target: to 7.70, dwell, back."""
    from rigd.twin.invert import plan_path
    lower, upper = bench_map.band
    narrow, = [s for s in bench_map.invert("speed", 7.16) if s.branch == "narrow"]
    assert not narrow.in_band
    path = plan_path(narrow, bench_map, 0.0)
    assert [w.speed_rad_s for w in path] == pytest.approx([upper * 1.08, 7.16], abs=1e-3) and path[0].dwell_s > 0
    far, = [s for s in bench_map.invert("speed", 8.0) if s.branch == "narrow"]      # past the margin: straight
    assert [w.speed_rad_s for w in plan_path(far, bench_map, 0.0)] == pytest.approx([8.0])
    # and from the narrow side to a wide target just below the lower fold: below by the margin first
    wide, = [s for s in bench_map.invert("speed", 6.8) if s.branch == "wide"]
    assert [w.speed_rad_s for w in plan_path(wide, bench_map, 7.0)] == pytest.approx([lower * 0.92, 6.8])
    assert [w.speed_rad_s for w in plan_path(wide, bench_map, 0.0)] == pytest.approx([6.8])


def test_refusals_name_what_is_reachable_within_the_path_limit_and_enough_digits(tmp_path, rigd_here):
    """max 7.2 (7.5 before the path could stop at the limit), narrow 47.8 cm: the reachable
    range listed the narrow branch (0.441-0.514 m), though every narrow target needs the path
    past the upper fold; the path refusal named no range nor
    the limit that would do; a limit a hair under the speed read "needs 14.124 rad/s, above
    the speed limit 14.1242 rad/s"."""
    p = _dry(rigd_here, tmp_path, SHAPE.format(limit=7.2, ask='verticality = "47.8 cm"', extra='branch = "narrow"'))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
    err = p.stderr
    assert "the path goes to 7.274 rad/s" in err and "a limit >= 7.274 rad/s would do" in err, err
    assert "the reachable verticality" in err, err
    assert "narrow branch 0." not in err and "the narrow branch needs the path past the upper fold to 7.274" in err
    f = tmp_path / "e.toml"
    f.write_text(SHAPE.format(limit=14.1201, ask='verticality = "55 cm"', extra=""))
    p = rigd_here("run", f, "--sim", "--dry-run", "--twin-preset", "spiderwire-58in")
    assert p.returncode == 2 and "needs 14.1202 rad/s, above the speed limit 14.1201 rad/s" in p.stderr, p.stderr


def test_a_start_just_past_a_fold_is_not_counted_as_jumped(bench_map):
    """Review 25b: a hold at 7.16 (0.4 % past the upper fold) then narrow 7.0 was planned
    "7.160 -> 7.000: to the target" and ended on the wide branch. Only a start at the path's
    top or past it counts as narrow, only one below the lower fold by the margin as wide."""
    from rigd.twin.invert import plan_path
    lower, upper = bench_map.band
    narrow, = [s for s in bench_map.invert("speed", 7.0) if s.branch == "narrow"]
    wide, = [s for s in bench_map.invert("speed", 6.9) if s.branch == "wide"]
    assert [w.speed_rad_s for w in plan_path(narrow, bench_map, 7.16)] == pytest.approx([7.702, 7.0])
    assert [w.speed_rad_s for w in plan_path(narrow, bench_map, 7.75)] == pytest.approx([7.0])
    assert [w.speed_rad_s for w in plan_path(wide, bench_map, lower * 0.99)] == pytest.approx([lower * 0.92, 6.9])
    assert [w.speed_rad_s for w in plan_path(wide, bench_map, lower * 0.9)] == pytest.approx([6.9])


def test_a_speed_limit_inside_the_margin_stops_the_path_there_and_dwells_longer(bench_map):
    """Review 25b: with a limit under 7.70 every narrow target was refused. Now the path goes
    to the limit where that is >= 2 % past the fold, dwelling longer (8 s at 8 %, 9.9 s at
    5.2 %), and the reachable list has the narrow branch exactly when it is accepted."""
    from rigd.twin.invert import ShapeError, check_path, plan_path
    narrow, = [s for s in bench_map.invert("speed", 7.3) if s.branch == "narrow"]
    path = plan_path(narrow, bench_map, 0.0, limit=7.5)
    assert [w.speed_rad_s for w in path] == pytest.approx([7.5, 7.3])
    assert path[0].dwell_s == pytest.approx(8.0 * (0.08 / (7.5 / bench_map.band[1] - 1)) ** 0.5)
    assert "only 5.2 % past it" in path[0].why
    narrow.path = path
    check_path(narrow, 7.5, "speed", 7.3, bench_map)             # accepted
    assert "narrow" in [r[0] for r in bench_map.reachable("speed", 7.5)]
    low, = [s for s in bench_map.invert("speed", 7.15) if s.branch == "narrow"]
    low.path = plan_path(low, bench_map, 0.0, limit=7.2)          # 1 % past: not enough
    assert max(w.speed_rad_s for w in low.path) == 7.274
    with pytest.raises(ShapeError, match="a limit >= 7.274 rad/s would do"):
        check_path(low, 7.2, "speed", 7.15, bench_map)
    assert "narrow" not in [r[0] for r in bench_map.reachable("speed", 7.2)]


def test_a_reachable_stretch_cut_by_the_limit_ends_at_the_limit(bench_map):
    """Its end is the whirl at the limit, not the last traced point below it."""
    (lab, lo, hi, w0, w1), *_ = bench_map.reachable("speed", 5.05)
    assert lab == "wide" and w1 == 5.05


class _FakeDaemon:
    """The client's side of a daemon: status names its twin, a run replies with what a shape
    job's reply carries (its hold's shape result)."""

    def __init__(self, preset, result, cut=None):
        self.preset, self.result, self.cut = preset, result, cut

    def __call__(self, args, timeout=None):
        return self

    def call(self, cmd, on_progress=None, **fields):
        if cmd == "status":
            return {"ok": True, "twin": {"preset": self.preset}}
        self.sent = fields
        if on_progress:
            on_progress({"event": "start", "of": 1})
        if self.cut:
            return {"ok": False, "status": "aborted", "error": "stopped", "segments": [],
                    "cut_segment": self.cut}
        return {"ok": True, "segments": [{"segment": "1.2", "kind": "hold", "shape": self.result}]}

    def close(self):
        pass


def test_a_daemons_shape_job_prints_its_result_and_names_the_daemons_twin(tmp_path, rigd_here, monkeypatch):
    """`rigd run FILE` to a daemon printed no shape result line and ignored --twin-preset in
    silence: now it says the daemon's twin before the run, and the result line after it; the
    dry run names the twin it planned on (text and --json)."""
    from rigd.record.shape_results import ShapeProgress
    from rigd.service import serve_cli
    p = _dry(rigd_here, tmp_path, SHAPE.format(limit=30, ask="speed = 7.0", extra='branch = "narrow"'), "--json")
    shape, = json.loads(p.stdout)["shapes"]
    assert shape["twin_preset"] == BENCH
    p = _dry(rigd_here, tmp_path, SHAPE.format(limit=30, ask="speed = 7.0", extra='branch = "narrow"'))
    assert f"  planned on the twin {BENCH} (its steady branch)" in p.stdout, p.stdout
    info = {"segment": "1", "quantity": "speed", "asked": 7.0, "asked_unit": "rad/s", "track_quantity": "tip_radius",
            "track_m": 0.2109, "tolerance_frac": 0.02, "tip_radius_by_branch_m": {"narrow": 0.2109, "wide": 0.4457},
            "branch": "narrow", "branch_asked": "narrow", "speed_rad_s": 7.0, "control": "the asked speed",
            "twin_preset": BENCH}
    monkeypatch.setattr(serve_cli, "_connect", _FakeDaemon(BENCH, ShapeProgress(info).result()))
    f = tmp_path / "s.toml"
    f.write_text(SHAPE.format(limit=30, ask="speed = 7.0", extra='branch = "narrow"'))
    p = rigd_here("run", f, "--twin-preset", "spiderwire-58in")
    assert p.returncode == 0, p.stderr
    assert f"the daemon plans the shape segments on its own twin ({BENCH}); this side's --twin-preset " \
           "spiderwire-58in is not used" in p.stderr, p.stderr
    line, = [x for x in p.stdout.splitlines() if x.startswith("shape segment 1:")]
    assert "asked speed 7 rad/s on branch narrow" in line, p.stdout
    # cut in its hold on the daemon: the reply's cut_segment carries the shape segment (engine's cut)
    cut = {"index": 3, "segment": "1.4", "kind": "hold", "of": 4,
           "shape": {"segment": "1", "asked": "speed 7 rad/s", "role": "hold", "restart_at": "1.1"}}
    monkeypatch.setattr(serve_cli, "_connect", _FakeDaemon(BENCH, None, cut))
    p = rigd_here("run", f)
    assert p.returncode == 3 and "shape segment 1: asked speed 7 rad/s: CUT in its hold, at 1.4: no result; a " \
        "resume starts it again from 1.1" in p.stdout, p.stdout + p.stderr
    # no --twin-preset given: the default is no choice, and not called "not used" (review 25b)
    assert f"on its own twin ({BENCH})" in p.stderr and "is not used" not in p.stderr, p.stderr


def test_twin_invert_refusals_speak_the_command_line_and_answer_json(rigd_here):
    """On a line without a jump --branch narrow said 'use branch = "auto"' (the schedule's
    words); a refusal with --json printed no JSON."""
    p = rigd_here("twin", "invert", "--preset", "spiderwire-58in", "--verticality", "60 cm", "--branch", "narrow",
                  "--max-speed", "20")
    assert p.returncode == 2 and p.stderr.strip().endswith("use --branch auto"), p.stderr
    p = rigd_here("twin", "invert", "--preset", BENCH, "--tip-radius", "30 cm", "--branch", "narrow", "--json")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    out = json.loads(p.stdout)
    assert out["chosen_rad_s"] is None and "on the narrow branch: no steady whirl gives it" in out["refused"]
    assert [s["branch"] for s in out["solutions"]] == ["wide", "middle"]     # none narrow


class _InterruptedDaemon(_FakeDaemon):
    """A daemon whose run the user interrupts (a real SIGINT in the client's wait); the job's
    reply, with its cut, comes after the stop."""

    def call(self, cmd, on_progress=None, **fields):
        import os
        import signal
        if cmd == "run":
            os.kill(os.getpid(), signal.SIGINT)
        if cmd == "stop":
            return {"ok": True, "text": "motor stopped (stop confirmed by the rig)"}
        return super().call(cmd, on_progress, **fields)

    def reply_within(self, timeout):
        return {"ok": False, "status": "stopped", "segments": [], "cut_segment": self.cut}


def test_ctrl_c_on_a_daemons_shape_job_prints_its_cut_line(tmp_path, rigd_here, monkeypatch):
    """Review 25b: Ctrl-C on the client stopped the job and printed no CUT line (the job's
    reply was never read); now the reply that comes after the stop gives it."""
    import signal
    from rigd.service import serve_cli
    cut = {"index": 3, "segment": "1.4", "kind": "hold", "of": 4,
           "shape": {"segment": "1", "asked": "speed 7 rad/s", "role": "hold", "restart_at": "1.1"}}
    monkeypatch.setattr(serve_cli, "_connect", _InterruptedDaemon(BENCH, None, cut))
    f = tmp_path / "s.toml"
    f.write_text(SHAPE.format(limit=30, ask="speed = 7.0", extra='branch = "narrow"'))
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        p = rigd_here("run", f)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    assert p.returncode == 130 and "interrupted by SIGINT: motor stopped" in p.stderr, p.stderr
    assert "shape segment 1: asked speed 7 rad/s: CUT in its hold, at 1.4: no result; a resume starts it again " \
        "from 1.1" in p.stdout, p.stdout
