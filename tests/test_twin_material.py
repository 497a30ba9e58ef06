"""The line as a material (issue 12): bending stiffness EI and internal bending damping become
per-joint springs and dampers from the link length, the damping leaves steady whirl where it
is, and the stiffness moves verticality by what the README states."""
from __future__ import annotations

import numpy as np
import pytest

from rigd.twin.fit import model_curves
from rigd.twin.mjcf import build_mjcf
from rigd.twin.presets import load_twin_config
from rigd.twin.steady import SteadySettings, steady_points

PRESET = "spiderwire-58in"
SPEEDS = (12.0, 18.0, 24.0)
SETTLED = SteadySettings(tolerance=2e-4, max_time_s=60)   # 0.3 mm peak to peak on a 1.47 m line


def test_the_preset_states_the_line_in_si():
    cfg = load_twin_config(PRESET)
    assert cfg.tether.bending_stiffness == pytest.approx(1.0e-7, rel=1e-6)     # N m^2
    assert cfg.tether.bending_damping == pytest.approx(1.0e-7, rel=1e-6)       # N m^2 s
    assert cfg.tether.tow_end == "pinned"


@pytest.mark.parametrize("links", [15, 29, 58])
@pytest.mark.parametrize("tow_end,first", [("pinned", 0.0), ("clamped", 2.0)])
def test_per_joint_values_follow_the_link_length(links, tow_end, first):
    cfg = load_twin_config(PRESET, overrides=[f"tether.links={links}", "joint.stiffness=2e-6",
                                              f"tether.tow_end={tow_end}"])
    k = 1e-7 / (cfg.tether.length / links)
    assert cfg.joint_totals("stiffness") == pytest.approx([2e-6 + first * k] + [2e-6 + k] * (links - 1), rel=1e-6)
    assert cfg.joint_totals("damping") == pytest.approx([first * k] + [k] * (links - 1), rel=1e-6)
    xml = build_mjcf(cfg)
    inner = cfg.joint_totals("stiffness")[1]
    assert xml.count(f'stiffness="{inner!r}"') == 2 * (links - 1)          # hinge2: two per joint


@pytest.fixture(scope="module")
def steady():
    """Steady whirl in the time domain at 12, 18 and 24 rad/s, the preset as it is."""
    points = steady_points(load_twin_config(PRESET), list(SPEEDS), SETTLED)
    assert all(p.settled for p in points)
    return {p.omega_rad_s: p for p in points}


def test_damping_does_not_move_steady_whirl(steady):
    # The branch solver's equilibria have no damping at all (the joints do not move); zero
    # damping cannot be run in time at 1 ms (it diverged even in steady whirl, t = 18.7 s)
    undamped = model_curves(load_twin_config(PRESET), np.array(SPEEDS))
    for i, w in enumerate(SPEEDS):
        p = steady[w]
        print(f"{w:.0f} rad/s: tip radius {p.tip_radius_m:.5f} (undamped {undamped['tip_radius_m'][i]:.5f}) m, "
              f"verticality {p.verticality_m:.5f} ({undamped['verticality_m'][i]:.5f}) m")
        assert p.tip_radius_m == pytest.approx(undamped["tip_radius_m"][i], rel=5e-4)
        assert p.verticality_m == pytest.approx(undamped["verticality_m"][i], rel=5e-4)


@pytest.mark.parametrize("tow_end,expected", [("pinned", (0.17, 0.22, 0.19)), ("clamped", (0.76, 1.18, 1.41))])
def test_bending_stiffness_raises_verticality_a_little(tow_end, expected):
    # verticality (the tip's drop below the tow point) with EI against EI = 0, branch solver
    stiff = model_curves(load_twin_config(PRESET, overrides=[f"tether.tow_end={tow_end}"]), np.array(SPEEDS))
    limp = model_curves(load_twin_config(PRESET, overrides=["tether.bending_stiffness=0"]), np.array(SPEEDS))
    rise = 100 * (stiff["verticality_m"] / limp["verticality_m"] - 1)
    tip = 100 * (stiff["tip_radius_m"] / limp["tip_radius_m"] - 1)
    print(f"{tow_end}: verticality {np.round(limp['verticality_m'], 5)} -> {np.round(stiff['verticality_m'], 5)} m "
          f"({np.round(rise, 2)} %), tip radius {np.round(tip, 2)} %")
    assert rise == pytest.approx(expected, abs=0.03)
