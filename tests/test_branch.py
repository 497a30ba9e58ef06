"""The steady whirl solved directly: the benchmark's S-curve with its unstable middle branch
and folds, agreement with the time-domain steady states, and drag fitting."""
import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from rigd.twin.branch import SteadySolver, refine_at, trace_branch
from rigd.twin.fit import fit, model_curves, read_data
from rigd.twin.presets import load_twin_config
from rigd.twin.steady import SteadySettings, steady_point

INCH = 0.0254


@pytest.fixture(scope="module")
def branch(benchmark_cfg):
    solver = SteadySolver(benchmark_cfg)
    ys: list = []
    points, folds = trace_branch(benchmark_cfg, 0.0, 15.0, solver=solver, raw=ys)
    return points, folds, solver, ys


def test_s_curve_has_two_folds_and_an_unstable_middle_branch(branch):
    points, folds, _, _ = branch
    assert len(points) >= 100 and points[-1].omega_rad_s > 14.5
    assert len(folds) == 2
    up, down = folds                                  # the jump down, then the jump back up
    assert 5.808 < down["omega_rad_s"] < up["omega_rad_s"] < 7.163
    assert up["tip_radius_m"] > down["tip_radius_m"]
    om = [p.omega_rad_s for p in points]
    i_up = int(np.argmin(np.abs(np.array(om) - up["omega_rad_s"])))
    i_down = i_up + 1 + int(np.argmin(np.abs(np.array(om[i_up + 1:]) - down["omega_rad_s"])))
    middle = points[i_up + 2:i_down - 1]
    assert middle and all(not p.stable for p in middle)
    assert all(p.stable for p in points[:i_up - 1])
    # the narrow branch is stable over the published range (it loses stability near 14.8 rad/s)
    assert all(p.stable for p in points[i_down + 2:] if p.omega_rad_s <= 12.8)


@pytest.mark.parametrize("omega", [2.904, 4.646, 5.808, 8.711, 10.066])
def test_stable_points_agree_with_time_domain_within_half_a_percent(branch, benchmark_cfg, omega):
    _, _, solver, ys = branch
    y = refine_at(solver, ys, omega)[0]                # the first met sweeping up from rest
    direct = solver.observe(y[:-1], omega)
    timed = steady_point(benchmark_cfg, omega)         # ball joints, time integration
    assert timed.settled
    assert direct.tip_radius_m == pytest.approx(timed.tip_radius_m, rel=0.005)
    assert direct.verticality_m == pytest.approx(timed.verticality_m, rel=0.005)


def test_sweeps_up_and_down_land_on_the_predicted_branches(branch, benchmark_cfg):
    _, _, solver, ys = branch
    upper, middle, lower = (solver.observe(y[:-1], 7.0).tip_radius_m for y in refine_at(solver, ys, 7.0, first_only=False))
    up = steady_point(benchmark_cfg, 7.0, SteadySettings(approach="up"))
    down = steady_point(benchmark_cfg, 7.0, SteadySettings(approach="down", from_omega=9.0))
    assert up.tip_radius_m == pytest.approx(upper, rel=0.005)
    assert down.tip_radius_m == pytest.approx(lower, rel=0.005)
    assert lower < middle < upper


def test_branch_cli_contract():
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "twin", "branch", "--preset", "russell-anderson-1977",
                        "--omega", "0:15", "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out["points"][0]) == {"omega_rad_s", "tip_radius_m", "verticality_m", "stable"}
    assert [set(f) for f in out["folds"]] == [{"omega_rad_s", "tip_radius_m", "verticality_m"}] * 2


def test_fit_recovers_the_drag_coefficient_it_was_made_with(tmp_path):
    """Synthetic verticality of the 58 in line at 14 speeds with cd = 0.37 and 2 mm of noise:
    the jump then lies inside the data (between 14 and 16 rad/s) and the fit starts from the
    preset's 0.25, on its far side."""
    truth_cfg = load_twin_config("spiderwire-58in", overrides=["drag.cd=0.37"])
    w = np.arange(12.0, 26.0)
    vert = model_curves(truth_cfg, w)["verticality_m"]
    rng = np.random.default_rng(1)
    data = tmp_path / "vert.csv"
    with open(data, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(["omega_rad_s", "verticality_m"])
        for a, b in zip(w, vert + rng.normal(0, 0.002, len(w))):
            out.writerow([a, b])
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "twin", "fit", "--preset", "spiderwire-58in",
                        "--data", str(data), "--param", "drag.cd", "--json"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    cd = res["params"]["drag.cd"]
    print(f"\ncd {cd['estimate']:.6f} {cd['ci95']} in {res['evaluations']} evaluations")
    assert cd["start"] == 0.25 and cd["estimate"] == pytest.approx(0.37, rel=0.005)    # measured 0.3694
    # a linearized interval: finite and around the estimate (it is too narrow here, because
    # the 16 rad/s point sits at the jump where verticality is steep in cd: see README)
    assert cd["ci95"][0] < cd["estimate"] < cd["ci95"][1]
    assert res["points"] == 14 and res["rms_residual_m"] < 0.006


def test_fit_data_errors_are_named(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("speed,height\n1,2\n")
    from rigd.config import ConfigError
    with pytest.raises(ConfigError, match="bad.csv: needs a column omega_rad_s"):
        read_data(bad)
    good = tmp_path / "g.csv"
    good.write_text("omega_rad_s,verticality_m\n12,0.7\n13,0.6\n")
    with pytest.raises(ConfigError, match="--param drag.cdd: unknown key"):
        fit(load_twin_config("spiderwire-58in"), read_data(good), ["drag.cdd"])


def test_fit_data_from_a_run_folder_of_the_live_service(tmp_path):
    """A script marks the verticality it read off the scale at each held speed; the fit takes
    (mean measured speed, marked value) pairs from the run folder: here exactly the values
    marked, at the speeds held (fitting such pairs is the case above)."""
    from rigd.control.loop import ControlLoop, LoopSettings
    from rigd.control.model import MotorModel
    from rigd.record.run_folder import RunFolder
    from rigd.schedule.model import Hold, Settle
    from rigd.service.recorded import RecordedRun
    from rigd.service.runner import SimSession
    from rigd.sim_command import make_device
    from sim.plant import MotorParams
    truth = load_twin_config("spiderwire-58in", overrides=["drag.cd=0.35"])
    speeds = [12.0, 14.0, 20.0, 24.0]
    vert = model_curves(truth, np.array(speeds))["verticality_m"]
    device, _ = make_device(False)
    session = SimSession(device)
    rec = RecordedRun(RunFolder(tmp_path, "marked", {}))
    loop = ControlLoop(session, LoopSettings(model=MotorModel.from_plant_params(MotorParams())),
                       on_sample=rec.on_sample, on_event=rec.on_event)
    loop.start()
    for i, (w, v) in enumerate(zip(speeds, vert)):
        loop.run_segment(2 * i, str(i), Settle(kind="settle", speed_rad_s=w, tolerance_frac=0.005, min_s=1,
                                               timeout_s=30))
        loop.run_segment(2 * i + 1, str(i), Hold(kind="hold", speed_rad_s=w, duration_s=3))
        loop.event(f"mark: verticality_m={v:.5f}")
    loop.stop()
    rec.close("completed")
    data = read_data(rec.folder.path)
    np.testing.assert_allclose(data["omega_rad_s"], speeds, rtol=1e-3)
    np.testing.assert_allclose(data["verticality_m"], vert, atol=1e-5)


def test_the_residuals_light_forward_pass_gives_mj_forwards_forces_to_the_bit():
    """The residual skips the mass matrix; the forces it reads must be the full pass's."""
    import mujoco
    from rigd.twin.branch import SteadySolver
    cfg = load_twin_config("russell-anderson-1977-physical", overrides=[
        "tether.links=6", "drag.law=white", "drogue.law=schiller-naumann", "drag.ct=0.02",
        "tether.bending_damping=1e-5", "joint.damping=1e-5", "environment.wind=[0,0,0.3]"])
    s = SteadySolver(cfg)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, v = rng.normal(0, 0.3, s.n), rng.normal(0, 0.5, s.n)
        s._set(x, 9.0, v, forces_only=True)
        light = s.d.qfrc_smooth.copy()
        s._set(x, 9.0, v)
        assert np.abs(light).max() > 0
        np.testing.assert_array_equal(light, s.d.qfrc_smooth)
    mujoco.mj_forward(s.m, s.d)


def test_a_trace_of_the_rigs_line_can_start_high_in_its_range():
    """`rigd twin branch --preset spiderwire-58in --omega 15:20` failed ("no steady whirl
    found near 11.379 rad/s"): the walk up from rest to the start speed took 29 even steps,
    too long near 11 rad/s on this line. It now walks again in shorter steps where one fails,
    and lands on the same whirl as a trace from rest."""
    cfg = load_twin_config("spiderwire-58in")
    points, folds = trace_branch(cfg, 15.0, 16.0, stability=False)
    assert folds == [] and points[0].omega_rad_s == 15.0 and points[-1].omega_rad_s == pytest.approx(16.0)
    ref = model_curves(cfg, np.array([15.0]))
    assert points[0].tip_radius_m == pytest.approx(ref["tip_radius_m"][0], rel=1e-6)
    assert points[0].verticality_m == pytest.approx(ref["verticality_m"][0], rel=1e-6)
