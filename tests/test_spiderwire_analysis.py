"""Analysis on the rig's line (spiderwire-58in, 29 links, EI and bending damping): the steady
verticality's trends over the thesis's 12-25 rad/s, the branch from 0 to 30 rad/s with its
stability against the time domain, and fitting cd (and EI) to verticality.

Measured values are printed (pytest -s); tolerances sit near what is achieved.
"""
import numpy as np
import pytest

from rigd.twin.branch import SteadySolver, refine_at, trace_branch
from rigd.twin.fit import fit, model_curves
from rigd.twin.presets import load_twin_config
from rigd.twin.steady import steady_points

SPEEDS = np.append(np.arange(12.0, 25.0, 2.0), 25.0)       # 12, 14, ..., 24, 25 rad/s


def spiderwire(*overrides):
    return load_twin_config("spiderwire-58in", overrides=list(overrides))


@pytest.fixture(scope="module")
def curves():
    out = {cd: model_curves(spiderwire(f"drag.cd={cd}"), SPEEDS)["verticality_m"] for cd in (0.25, 0.5)}
    for cd, v in out.items():
        print(f"\ncd {cd}: verticality m at {SPEEDS.tolist()} rad/s: {np.round(v, 4).tolist()}")
    return out


def test_verticality_falls_with_speed_and_rises_with_cd(curves):
    """The model's trends (the line is lifted by speed and held down by drag). At cd 0.25 the
    whole range lies on the wide branch; at cd 0.5 the jump lies between 12 and 14 rad/s,
    where verticality rises once (the line folds in to the narrow branch), and falls after."""
    lo, hi = curves[0.25], curves[0.5]
    assert np.all(np.diff(lo) < 0)
    assert hi[1] > hi[0] and np.all(np.diff(hi[1:]) < 0)
    assert np.all(hi > lo)
    # measured: 0.688 / 0.374 / 0.223 m (cd 0.25) and 0.805 / 0.716 / 0.473 m (cd 0.5) at 12/18/24
    assert lo[[0, 3, 6]] == pytest.approx([0.6881, 0.3740, 0.2227], abs=0.002)
    assert hi[[0, 3, 6]] == pytest.approx([0.8046, 0.7160, 0.4734], abs=0.002)


@pytest.fixture(scope="module")
def branch():
    cfg = spiderwire("drag.cd=0.37")
    solver = SteadySolver(cfg)
    ys: list = []
    points, folds = trace_branch(cfg, 0.0, 30.0, solver=solver, raw=ys)
    return cfg, solver, ys, points, folds


def test_branch_to_30_rad_s_has_a_jump_and_a_flutter_onset(branch):
    """cd 0.37: the jump (two folds near 14-15 rad/s) with its unstable middle branch, and the
    narrow branch losing stability above 20 rad/s (measured 20.28 rad/s with the pinned tow end and
    the drag at each link's COM; 22.4 with it at the lower end;
    before it, 20.7, where the time domain at 22-25 rad/s swung 0.1-0.2 m peak to peak and
    never settled). The onset moves with the damping and the tow end: checked to 0.5 rad/s."""
    _, _, _, points, folds = branch
    om = np.array([p.omega_rad_s for p in points])
    g = np.array([p.max_growth_rate for p in points])
    print(f"\n{len(points)} points, folds {[(round(f['omega_rad_s'], 3), round(f['tip_radius_m'], 4)) for f in folds]}")
    assert np.all(np.isfinite(g)) and om[-1] > 29.8
    assert len(folds) == 2
    up, down = folds
    assert up["omega_rad_s"] == pytest.approx(15.13, abs=0.07)            # a point of the branch: ~ds
    assert down["omega_rad_s"] == pytest.approx(14.06, abs=0.07)
    i_up = int(np.argmin(np.abs(om - up["omega_rad_s"])))
    i_down = i_up + int(np.argmin(np.abs(om[i_up:] - down["omega_rad_s"])))
    assert all(p.stable for p in points[:i_up - 1])                 # rest up to the jump
    assert not any(p.stable for p in points[i_up + 2:i_down - 1])   # the middle branch
    narrow = points[i_down + 2:]
    onset = next(p.omega_rad_s for p in narrow if not p.stable)
    print(f"narrow branch unstable from {onset:.2f} rad/s; growth rate at 30 rad/s {g[-1]:.3f} 1/s")
    assert onset == pytest.approx(20.3, abs=0.5) and g[-1] > 0
    assert all(p.stable for p in narrow if p.omega_rad_s < onset)
    assert all(not p.stable for p in narrow if p.omega_rad_s > onset + 0.2)


def test_stable_branch_points_agree_with_the_time_domain(branch):
    """12 rad/s (wide branch) and 18 rad/s (narrow branch, reached by spinning up through the
    jump): measured within 0.01 mm; the time domain's own steadiness tolerance is 1.5 mm."""
    cfg, solver, ys, _, _ = branch
    timed = steady_points(cfg, [12.0, 18.0], workers=2)
    for t in timed:
        y = refine_at(solver, ys, t.omega_rad_s)[0]
        direct = solver.observe(y[:-1], t.omega_rad_s)
        print(f"\n{t.omega_rad_s} rad/s: verticality {direct.verticality_m:.5f} (branch) {t.verticality_m:.5f} "
              f"(time, {t.sim_s:.1f} s), tip radius {direct.tip_radius_m:.5f} / {t.tip_radius_m:.5f} m")
        assert t.settled
        assert t.verticality_m == pytest.approx(direct.verticality_m, abs=2e-4)
        assert t.tip_radius_m == pytest.approx(direct.tip_radius_m, abs=2e-4)


def _synthetic(**truth):
    cfg = spiderwire(*(f"{k}={v!r}" for k, v in truth.items()))
    return {"omega_rad_s": SPEEDS, "verticality_m": model_curves(cfg, SPEEDS)["verticality_m"]}


def test_fit_recovers_the_bending_stiffness():
    """EI's scale is 1e-7 N m^2 (fitted in units of its start). Doubling it moves verticality by
    2-6 mm here, so noise-free verticality identifies it. cd is held at its truth, to keep the
    file short: fitting cd and EI together (start cd 0.33, EI 1e-7) recovered both to 1e-6
    in 60 s on this machine."""
    data = _synthetic(**{"drag.cd": 0.37, "tether.bending_stiffness": 2e-7})
    res = fit(spiderwire("drag.cd=0.37"), data, ["tether.bending_stiffness"])
    ei = res["params"]["tether.bending_stiffness"]
    print(f"\nEI {ei['estimate']:.6e} in {res['evaluations']} evaluations, rms {res['rms_residual_m']:.2e} m")
    assert ei["start"] == pytest.approx(1e-7, rel=1e-6)
    assert ei["estimate"] == pytest.approx(2e-7, rel=1e-4)
    assert ei["ci95"][0] < ei["estimate"] < ei["ci95"][1]
