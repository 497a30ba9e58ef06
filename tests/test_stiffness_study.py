"""The thesis's bushing study (section 4.2.1) on the benchmark, with the branch solver: the
jump moves to higher speed as joint stiffness rises, and (the model's answer to "does it
vanish?") it does not vanish at any stiffness. Past the thesis's range both folds grow as
sqrt(stiffness) at a fixed ratio: at high speed gravity no longer matters, and centrifugal
load and drag both scale as omega^2, so the equilibria depend on stiffness/omega^2 alone."""
import json
import subprocess
import sys

import numpy as np
import pytest

from rigd.twin.study import THESIS_SERIES, fold_speeds, stiffness_study

SERIES_5 = 5.73e-5          # N m/rad: the thesis's series 5, 1e-3 N mm/deg


@pytest.fixture(scope="module")
def thesis_ends(benchmark_cfg):
    return stiffness_study(benchmark_cfg, [0.0, SERIES_5])


def test_series_values_are_the_thesis_range_in_si():
    assert THESIS_SERIES[0] == pytest.approx(5.7296e-9, rel=1e-4)
    assert THESIS_SERIES[-1] == pytest.approx(SERIES_5, rel=1e-3)


def test_the_jump_moves_up_with_stiffness(thesis_ends):
    soft, stiff = thesis_ends
    for r in thesis_ends:
        assert r.jump and r.folds == 2 and r.middle_unstable
        assert r.upper.tip_radius_m > r.lower.tip_radius_m
    # measured: 7.133 / 6.818 rad/s at zero stiffness, 7.745 / 7.252 at series 5
    assert soft.upper.omega_rad_s == pytest.approx(7.133, abs=0.01)
    assert soft.lower.omega_rad_s == pytest.approx(6.818, abs=0.01)
    assert stiff.upper.omega_rad_s == pytest.approx(7.745, abs=0.01)
    assert stiff.lower.omega_rad_s == pytest.approx(7.252, abs=0.01)
    assert stiff.upper.omega_rad_s - soft.upper.omega_rad_s == pytest.approx(0.612, abs=0.02)
    # and the hysteresis widens rather than closes
    assert (stiff.upper.omega_rad_s - stiff.lower.omega_rad_s) > (soft.upper.omega_rad_s - soft.lower.omega_rad_s)


def test_fold_speeds_do_not_depend_on_the_continuation_step(benchmark_cfg, thesis_ends):
    coarse = fold_speeds(benchmark_cfg, SERIES_5, ds=0.3, stability=False)
    assert coarse.upper.omega_rad_s == pytest.approx(thesis_ends[1].upper.omega_rad_s, abs=0.005)
    assert coarse.lower.omega_rad_s == pytest.approx(thesis_ends[1].lower.omega_rad_s, abs=0.005)


def test_the_jump_does_not_vanish_up_to_an_absurd_stiffness(benchmark_cfg):
    """1 N m/rad at every joint: ~17,000x the thesis's top value, ~270x the EI/l of a solid
    steel wire of the tether's diameter. The folds remain (at 378 and 261 rad/s), and from
    0.1 N m/rad on they scale as sqrt(stiffness) with a fixed ratio: no cusp ahead."""
    mid, top = (fold_speeds(benchmark_cfg, k, stability=False) for k in (0.1, 1.0))
    for r in (mid, top):
        assert r.folds == 2 and r.lower is not None
        assert r.upper.tip_radius_m == pytest.approx(0.451, abs=0.002)
        assert r.lower.tip_radius_m == pytest.approx(0.207, abs=0.002)
    assert top.upper.omega_rad_s == pytest.approx(378.5, abs=1.0)
    assert top.lower.omega_rad_s == pytest.approx(261.1, abs=1.0)
    assert top.upper.omega_rad_s / top.lower.omega_rad_s == pytest.approx(1.450, abs=0.005)
    assert top.upper.omega_rad_s / mid.upper.omega_rad_s == pytest.approx(np.sqrt(10), rel=0.005)
    assert top.lower.omega_rad_s / mid.lower.omega_rad_s == pytest.approx(np.sqrt(10), rel=0.005)


def test_stiffness_study_cli(tmp_path):
    png = tmp_path / "study.png"
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "twin", "stiffness-study", "--preset",
                        "russell-anderson-1977", "--stiffness", "0,5.73e-5", "--no-stability", "--json",
                        "--png", str(png), "--branches"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert [o["stiffness_Nm_per_rad"] for o in out] == [0.0, 5.73e-5]
    assert all(o["jump"] and set(o["upper_fold"]) == {"omega_rad_s", "tip_radius_m"} for o in out)
    assert out[1]["upper_fold"]["omega_rad_s"] > out[0]["upper_fold"]["omega_rad_s"]
    assert png.stat().st_size > 10_000
    table = subprocess.run([sys.executable, "-m", "rigd.cli", "twin", "stiffness-study", "--preset",
                            "russell-anderson-1977", "--stiffness", "5.73e-5", "--no-stability"],
                           capture_output=True, text=True, timeout=120)
    assert table.returncode == 0 and "7.745" in table.stdout and "upper fold" in table.stdout


@pytest.mark.parametrize("args, message", [
    (["--stiffness", "0,-1"], "--stiffness 0,-1: values must be finite and >= 0"),
    (["--stiffness", "a,b"], "--stiffness a,b: expected numbers"),
    (["--stiffness", "0", "--branches"], "--branches: only with --png"),
])
def test_stiffness_study_cli_errors_are_one_line(args, message):
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "twin", "stiffness-study", "--preset",
                        "russell-anderson-1977", *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and message in r.stderr
