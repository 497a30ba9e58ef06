"""Issue 24 item 2: the rig's live twin runs the setting chosen by accuracy. The preset's own
setting (36 links, 1 ms, hinge2/implicitfast) must stay within 0.2 % of the converged line
in tip radius and verticality at the ends of its speed range, in the time domain as the live
twin steps it; the 29 links it had before are outside, so the choice is not habit."""
from __future__ import annotations

import numpy as np
import pytest

from rigd.twin.engine import Twin
from rigd.twin.fit import model_curves
from rigd.twin.motion import ConstantSpeed
from rigd.twin.presets import load_twin_config

PRESET = "spiderwire-58in"
SPEEDS = np.array([10.0, 25.0])          # the rig's range; the error grows with speed
TOL = 2e-3


@pytest.fixture(scope="module")
def converged():
    """Richardson (order 2: tests/test_convergence.py) of the branch solver at 58 and 116 links."""
    c58, c116 = (model_curves(load_twin_config(PRESET, overrides=[f"tether.links={n}"]), SPEEDS)
                 for n in (58, 116))
    return {k: np.asarray(c116[k]) + (np.asarray(c116[k]) - np.asarray(c58[k])) / 3
            for k in ("tip_radius_m", "verticality_m")}


def time_domain(cfg, omega: float) -> tuple[float, float]:
    """Mean tip radius and verticality over one revolution of steady whirl, stepped as the twin runs."""
    twin = Twin(cfg)
    motion = ConstantSpeed(omega, 3.0)
    twin.follow(motion, 12.0)
    obs = []
    twin.follow(motion, 12.0 + 2 * np.pi / omega, on_chunk=lambda t: obs.append(
        (t.observe().tip_radius_m, t.observe().verticality_m)))
    r, v = np.asarray(obs).mean(axis=0)
    return float(r), float(v)


def test_the_live_setting_is_within_0_2_percent_of_the_converged_line(converged):
    cfg = load_twin_config(PRESET)
    assert (cfg.tether.links, cfg.physics.timestep, cfg.joint.kind, cfg.physics.integrator) == \
        (36, 1e-3, "hinge2", "implicitfast")
    for i, w in enumerate(SPEEDS):
        r, v = time_domain(cfg, w)
        er, ev = r / converged["tip_radius_m"][i] - 1, v / converged["verticality_m"][i] - 1
        print(f"{w:g} rad/s: tip radius {100 * er:+.3f} %, verticality {100 * ev:+.3f} %")
        assert abs(er) < TOL and abs(ev) < TOL            # measured +0.064/+0.052 % at 10, +0.180/+0.146 % at 25
    assert abs(er) > 1.5e-3                               # the 25 rad/s error is real, not a copied reference


def test_the_old_29_links_miss_it_at_the_top_of_the_range(converged):
    """The branch solver's steady whirl at 29 links (the time domain agrees with it to 0.01 %:
    bench/bench_live_setting.py)."""
    old = model_curves(load_twin_config(PRESET, overrides=["tether.links=29"]), SPEEDS[1:])
    err = old["tip_radius_m"][0] / converged["tip_radius_m"][1] - 1
    assert TOL < err < 3.2e-3                             # measured +0.274 % (the chords run wide)


def test_the_accurate_setting_is_the_fine_reference_and_nearer_the_converged_line(converged):
    """`--accurate`: the preset's [accurate] table (116 links at 0.5 ms) over its live setting,
    nothing else changed; its steady whirl within 0.03 % of the converged line at both ends
    of the range (measured 0.018 / 0.014 % at 25 rad/s; the branch solver: the time domain
    agrees with it to 0.01 %)."""
    live, fine = load_twin_config(PRESET).model_dump(), load_twin_config(PRESET, accurate=True).model_dump()
    assert (fine["tether"]["links"], fine["physics"]["timestep"]) == (116, 5e-4)
    fine["tether"]["links"], fine["physics"]["timestep"] = live["tether"]["links"], live["physics"]["timestep"]
    assert fine == live
    curves = model_curves(load_twin_config(PRESET, accurate=True), SPEEDS)
    for key in ("tip_radius_m", "verticality_m"):
        err = np.abs(np.asarray(curves[key]) / converged[key] - 1)
        print(key, err)
        assert err.max() < 3e-4
