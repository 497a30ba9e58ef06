"""The 12.777 rad/s question (issue 17): the experiment saw a steady narrow whirl where the
physical preset's is unstable. One case per finding, on the preset at 10 links (as
configured its growth rate is within 0.002 1/s of 20 links'; the candidates' within 0.04),
through `rigd twin stability`, with the figures measured; and the eigenvalue checked
against MuJoCo's integrator and the time domain."""
import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from rigd.twin.branch import SteadySolver, refine_at, trace_branch
from rigd.twin.motion import ConstantSpeed
from rigd.twin.presets import load_twin_config

PRESET = "russell-anderson-1977-physical"
OMEGA = 12.777
LINK = 0.65405 / 10                       # m
C_JOINT = 4e-6 / LINK                     # N m s/rad: bending damping 4e-6 N m^2 s per joint


def stability(*candidates: str) -> list[dict]:
    args = [sys.executable, "-m", "rigd.cli", "twin", "stability", "--preset", PRESET, "--set", "tether.links=10",
            "--omega", str(OMEGA), "--json"]
    for c in candidates:
        args += ["--candidate", c]
    p = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


@pytest.fixture(scope="module")
def rows():
    first = "[" + ",".join([repr(C_JOINT)] + ["0"] * 9) + "]"
    interior = "[" + ",".join(["0"] + [repr(C_JOINT)] * 9) + "]"
    return dict(zip(["as is", "first joint", "interior joints", "bending damping", "white", "schiller-naumann",
                     "EI"],
                    stability(f"joint.damping={first}", f"joint.damping={interior}", "tether.bending_damping=4e-6",
                              "drag.law=white", "drogue.law=schiller-naumann",
                              "tether.bending_stiffness=1e-5")))


def test_as_configured_the_narrow_whirl_is_unstable(rows):
    r = rows["as is"]
    assert not r["stable"] and r["growth_rate_1_s"] == pytest.approx(0.0958, abs=0.002)
    assert r["mode_period_s"] == pytest.approx(0.741, abs=0.005)           # the oscillation the time domain shows
    assert r["tip_radius_m"] / 0.0254 == pytest.approx(3.416, abs=0.005)   # published 2.83 in


def test_damping_at_the_arm_destabilises_and_the_lines_own_stabilises(rows):
    """The joint puzzle: the same damper per joint raises the growth rate at the first joint
    (it resists motion relative to the turning arm) and lowers it between links (relative
    bending, the same in any frame); neither moves the equilibrium."""
    assert rows["first joint"]["growth_rate_1_s"] == pytest.approx(0.293, abs=0.005)
    assert rows["interior joints"]["growth_rate_1_s"] == pytest.approx(-0.151, abs=0.005)
    assert rows["bending damping"]["growth_rate_1_s"] == pytest.approx(rows["interior joints"]["growth_rate_1_s"],
                                                                      abs=1e-9)
    for k in ("first joint", "interior joints"):
        assert rows[k]["tip_radius_m"] == pytest.approx(rows["as is"]["tip_radius_m"], rel=1e-9)


def test_reynolds_laws_move_the_radius_not_the_stability(rows):
    assert rows["white"]["growth_rate_1_s"] == pytest.approx(0.111, abs=0.003) and not rows["white"]["stable"]
    assert rows["white"]["tip_radius_m"] / 0.0254 == pytest.approx(3.297, abs=0.005)
    assert rows["schiller-naumann"]["growth_rate_1_s"] == pytest.approx(0.081, abs=0.003)
    assert rows["EI"]["stable"] and rows["EI"]["growth_rate_1_s"] == pytest.approx(-0.130, abs=0.005)


def narrow_equilibrium(cfg):
    s, raw = SteadySolver(cfg), []
    trace_branch(cfg, 0, 1.6 * OMEGA + 0.1, solver=s, raw=raw, stability=False)
    ys = refine_at(s, raw, OMEGA, first_only=False)
    y = min(ys, key=lambda y: s.observe(y[:-1], OMEGA).tip_radius_m)
    return s, y[:-1]


def tip_swing(s, x, nudge: float, windows_s=(5.0, 10.0, 15.0)) -> list[float]:
    """From the equilibrium nudged, held at the speed in the time domain: the tip radius's
    peak-to-peak over each 5 s window ending at `windows_s`."""
    s._set(x + nudge * np.random.default_rng(0).normal(size=s.n), OMEGA)
    s.twin.data.time = 0.0
    out = []
    motion = ConstantSpeed(OMEGA, 0.0)
    for end in windows_s:
        vals = []
        s.twin.follow(motion, end, on_chunk=lambda tw: vals.append(tw.observe().tip_radius_m))
        out.append(max(vals) - min(vals))
    return out


def one_step_rate(s, x) -> float:
    """The growth rate of MuJoCo's own one-step map about the equilibrium: log|mu| / dt of
    its leading eigenvalue (the arm is free there, with its large inertia: a neutral mode)."""
    m, d = s.m, s.d
    s._set(x, OMEGA)
    a = np.zeros((2 * m.nv + m.na, 2 * m.nv + m.na))
    mujoco.mjd_transitionFD(m, d, 1e-6, True, a, None, None, None)
    return float(np.max(np.log(np.abs(np.linalg.eigvals(a))))) / m.opt.timestep


def test_the_growth_rate_is_the_integrators_at_zero_step():
    """The eigenvalue is of the continuous dynamics; the integrator adds its own error, which
    shrinks with the step: at 1 ms the one-step map grows at about twice sigma (0.194 against
    0.096 1/s), at 0.25 ms 0.121, and the two extrapolated to a zero step land on sigma
    (measured within 1 %)."""
    rates, sigma = {}, None
    for dt in (1e-3, 2.5e-4):
        s, x = narrow_equilibrium(load_twin_config(PRESET, overrides=["tether.links=10", f"physics.timestep={dt}"]))
        sigma = s.growth_rate(x, OMEGA)
        rates[dt] = one_step_rate(s, x)
    at_zero = rates[2.5e-4] - (rates[1e-3] - rates[2.5e-4]) * 2.5e-4 / 7.5e-4
    print(f"sigma {sigma:.4f}, one-step map {rates}, extrapolated {at_zero:.4f} 1/s")
    assert rates[1e-3] > rates[2.5e-4] > sigma > 0
    assert at_zero == pytest.approx(sigma, rel=0.03)


def test_the_time_domain_grows_at_its_one_step_maps_rate():
    """From the nudged equilibrium at the default 1 ms, the tip radius's swing grows as the
    integrator's linearization says (0.19 1/s measured, both)."""
    s, x = narrow_equilibrium(load_twin_config(PRESET, overrides=["tether.links=10"]))
    expected = one_step_rate(s, x)
    swing = tip_swing(s, x, 1e-4)
    rate = np.log(swing[2] / swing[1]) / 5.0
    assert rate == pytest.approx(expected, rel=0.08), (rate, expected)


def test_with_bending_stiffness_the_swing_decays_at_a_small_step_and_grows_at_1_ms():
    """EI 1e-5 N m^2: the solver finds the equilibrium stable; the time domain agrees at
    0.25 ms (and RK4 at 0.5 ms), while the default 1 ms step, whose error feeds this mode
    about 0.1 1/s (the case above), makes the same nudge grow: the swing the README's earlier
    90 s spin-up saw."""
    swings = {}
    for dt in (1e-3, 2.5e-4):
        cfg = load_twin_config(PRESET, overrides=["tether.links=10", "tether.bending_stiffness=1e-5",
                                                  "tether.bending_damping=1e-7", f"physics.timestep={dt}"])
        s, x = narrow_equilibrium(cfg)
        assert s.growth_rate(x, OMEGA) < -0.1
        swings[dt] = tip_swing(s, x, 1e-4, windows_s=(5.0, 10.0))
    assert swings[2.5e-4][1] < 0.7 * swings[2.5e-4][0]          # measured 0.56
    assert swings[1e-3][1] > 1.05 * swings[1e-3][0]             # measured ~1.1 per 5 s


def test_candidates_split_at_keys_and_errors_name_the_candidate():
    from rigd.twin.stability import split_candidate
    assert split_candidate(" environment.wind=[1, 0, 0]  drag.ct=0.1 ") == ["environment.wind=[1, 0, 0]", "drag.ct=0.1"]
    p = subprocess.run([sys.executable, "-m", "rigd.cli", "twin", "stability", "--preset", PRESET, "--omega", "12",
                        "--candidate", "drag.cdd=1"], capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "Traceback" not in p.stderr
    assert p.stderr.count("\n") == 1 and "--candidate drag.cdd=1: unknown key 'drag.cdd'" in p.stderr, p.stderr


def rigd_twin(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "rigd.cli", "twin", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_a_twin_that_blows_up_in_its_first_chunk_is_a_one_line_error_not_a_hang():
    # MuJoCo resets its clock to 0 on a blow-up: from t = 0 the old check never saw it
    p = rigd_twin("run", "--preset", "russell-anderson-1977", "--set", "tether.links=5", "--set", "drag.cd=1e11",
                  "--profile", "ramp:0=0,0.1=5", "--duration", "0.05", timeout=30)
    assert p.returncode != 0 and "diverged" in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_overrides_apply_in_any_order_and_several_problems_are_one_line():
    p = rigd_twin("config", "--preset", "russell-anderson-1977", "--set", "drag.law=white",
                  "--set", "drag.model=crossflow", "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["drag"]["law"] == "white"
    p = rigd_twin("config", "--preset", "spiderwire-58in", "--set", "drogue.law=schiller-naumann")
    assert p.returncode != 0 and p.stderr.count("\n") == 1
    assert "drogue.mass" in p.stderr and "drogue.diameter" in p.stderr, p.stderr


def test_a_horizontal_wind_has_no_steady_whirl_and_a_fit_of_an_idle_parameter_is_refused(tmp_path):
    p = rigd_twin("stability", "--preset", PRESET, "--set", "tether.links=5", "--omega", "5",
                  "--candidate", "environment.wind=[1, 0, 0]")
    assert p.returncode != 0 and "horizontal wind" in p.stderr and p.stderr.count("\n") == 1, p.stderr
    data = tmp_path / "d.csv"
    data.write_text("omega_rad_s,tip_radius_m\n3,0.45\n5,0.52\n")
    p = rigd_twin("fit", "--preset", PRESET, "--set", "tether.links=5", "--set", "drag.law=white",
                  "--data", str(data), "--param", "drag.cd", "--json", timeout=120)
    assert p.returncode != 0 and "--param drag.cd: the model's curves do not depend on it" in p.stderr, p.stderr
    p = rigd_twin("branch", "--preset", PRESET, "--omega", "0:10", "--ds", "100")
    assert p.returncode == 2 and "at most 2" in p.stderr


def test_a_blow_up_in_the_very_first_step_is_caught():
    from rigd.twin.engine import Twin
    from rigd.twin.errors import TwinUnstable
    twin = Twin(load_twin_config("russell-anderson-1977", overrides=["tether.links=5"]))
    twin.data.qvel[1:] = 1e6                         # MuJoCo resets on step 1: the clock ends at one dt
    with pytest.raises(TwinUnstable, match="diverged"):
        twin._chunk(0.0, 5.0, 5.0, 1)


def test_a_replaced_table_is_not_silently_rebuilt_and_a_bad_set_is_named():
    from rigd.config import ConfigError
    with pytest.raises(ConfigError, match="'drag' was set to 5, not a table"):
        load_twin_config(PRESET, overrides=["drag=5", "drag.cd=1.2"])
    with pytest.raises(ConfigError, match="'drag' is a table that must be there"):
        load_twin_config(PRESET, overrides=["drag=none"])
    assert load_twin_config(PRESET, overrides=["drogue=none"]).drogue is None     # optional: may go
    with pytest.raises(ConfigError) as err:
        load_twin_config(PRESET, overrides=["tether.links=10", "drag.ct=0.1", "physics.timestep=-1"])
    assert str(err.value).startswith("--set physics.timestep=-1: physics.timestep:"), err.value


def test_inside_the_jump_both_branches_count_three_whirls_and_window_times_are_not_speeds():
    from rigd.twin.cli import _omega_range, _range
    from rigd.twin.stability import steady_stability
    cfg = load_twin_config(PRESET, overrides=["tether.links=5"])
    first, narrow = (steady_stability(cfg, 8.0, b) for b in ("first", "narrow"))
    assert first.solutions == narrow.solutions == 3 and narrow.tip_radius_m < 0.5 * first.tip_radius_m
    assert _range("250:260") == (250.0, 260.0)       # --window-s is in seconds
    with pytest.raises(Exception, match="above 200"):
        _omega_range("0:250")


def test_a_fit_that_cannot_start_names_why(tmp_path):
    data = tmp_path / "d.csv"
    data.write_text("omega_rad_s,tip_radius_m\n3,0.45\n5,0.52\n")
    p = rigd_twin("fit", "--preset", PRESET, "--set", "tether.links=5", "--set", "environment.wind=[1,0,0]",
                  "--data", str(data), "--param", "drag.cd")
    assert p.returncode != 0 and "horizontal wind" in p.stderr and "Traceback" not in p.stderr, p.stderr
