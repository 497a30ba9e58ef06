"""The 12.777 rad/s question (issue 17): the experiment saw a steady narrow whirl where the
physical preset's is unstable. One case per finding, on the preset at 10 links (its growth
rates are within 0.002 1/s of 20 links' here), through `rigd twin stability`, with the
figures measured; and the eigenvalue checked against the time domain."""
import json
import subprocess
import sys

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
                              "drag.law=white drag.cd=1.0", "drogue.law=schiller-naumann drogue.cd=1.0",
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
    out, start = [], 0.0
    motion = ConstantSpeed(OMEGA, 0.0)
    for end in windows_s:
        vals = []
        s.twin.follow(motion, end, on_chunk=lambda tw: vals.append(tw.observe().tip_radius_m))
        out.append(max(vals) - min(vals))
        start = end
    return out


def test_the_growth_rate_is_what_the_time_domain_shows():
    """The nudged equilibrium's swing grows at twice the leading eigenvalue's real part (the
    tip radius is second order in that mode: measured 0.19-0.20 1/s against 2 x 0.0958)."""
    cfg = load_twin_config(PRESET, overrides=["tether.links=10"])
    s, x = narrow_equilibrium(cfg)
    sigma = s.growth_rate(x, OMEGA)
    swing = tip_swing(s, x, 1e-4)
    rate = np.log(swing[2] / swing[1]) / 5.0
    assert rate == pytest.approx(2 * sigma, rel=0.1), (rate, sigma)


def test_with_bending_stiffness_the_swing_decays_at_a_small_step_and_grows_at_1_ms():
    """EI 1e-5 N m^2: the solver finds the equilibrium stable; the time domain agrees at
    0.25 ms (and RK4 at 0.5 ms), while the default 1 ms step makes the same nudge grow: an
    artefact of the step, and the swing the README's earlier 90 s spin-up saw."""
    swings = {}
    for dt in (1e-3, 2.5e-4):
        cfg = load_twin_config(PRESET, overrides=["tether.links=10", "tether.bending_stiffness=1e-5",
                                                  "tether.bending_damping=1e-7", f"physics.timestep={dt}"])
        s, x = narrow_equilibrium(cfg)
        assert s.growth_rate(x, OMEGA) < -0.1
        swings[dt] = tip_swing(s, x, 1e-4, windows_s=(5.0, 10.0))
    assert swings[2.5e-4][1] < 0.7 * swings[2.5e-4][0]          # measured 0.56
    assert swings[1e-3][1] > 1.05 * swings[1e-3][0]             # measured ~1.1 per 5 s
