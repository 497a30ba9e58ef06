"""The line as a material (issue 12): bending stiffness EI and internal bending damping become
per-joint springs and dampers from the link length, the damping leaves steady whirl where it
is, and the stiffness moves verticality by what the README states."""
from __future__ import annotations

import pytest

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


@pytest.mark.parametrize("links", [15, 29, 58])
def test_per_joint_values_follow_the_link_length(links):
    cfg = load_twin_config(PRESET, overrides=[f"tether.links={links}", "joint.stiffness=2e-6"])
    l = cfg.tether.length / links
    assert cfg.joint_totals("stiffness") == pytest.approx([2e-6 + 1e-7 / l] * links, rel=1e-6)
    assert cfg.joint_totals("damping") == pytest.approx([1e-7 / l] * links, rel=1e-6)
    xml = build_mjcf(cfg)
    assert xml.count(f'stiffness="{2e-6 + cfg.tether.bending_stiffness / l!r}"') == 2 * links  # hinge2


@pytest.fixture(scope="module")
def steady():
    """Steady whirl at 12, 18 and 24 rad/s for the preset and its variants, in parallel."""
    variants = {"default": [], "damping/10": ["tether.bending_damping=1e-8"],
                "EI=0": ["tether.bending_stiffness=0"]}
    out = {}
    for name, overrides in variants.items():
        points = steady_points(load_twin_config(PRESET, overrides=overrides), list(SPEEDS), SETTLED)
        assert all(p.settled for p in points), name
        out[name] = {p.omega_rad_s: p for p in points}
    return out


def test_damping_does_not_move_steady_whirl(steady):
    # Zero damping does not hold steady whirl at 1 ms (it diverged at t = 18.7 s at 24 rad/s),
    # so a tenth of the preset's stands for it: 0.002 % apart at most, as measured
    for w in SPEEDS:
        a, b = steady["default"][w], steady["damping/10"][w]
        print(f"{w:.0f} rad/s: tip radius {a.tip_radius_m:.5f} / {b.tip_radius_m:.5f} m, "
              f"verticality {a.verticality_m:.5f} / {b.verticality_m:.5f} m")
        assert a.tip_radius_m == pytest.approx(b.tip_radius_m, rel=2e-3)
        assert a.verticality_m == pytest.approx(b.verticality_m, rel=2e-3)


def test_bending_stiffness_raises_verticality_a_little(steady):
    # measured: +0.45 %, +0.66 %, +0.78 % at 12, 18, 24 rad/s (the line's lower end, where
    # tension is least, stays straighter and hangs lower)
    expected = {12.0: 0.45, 18.0: 0.66, 24.0: 0.78}
    for w in SPEEDS:
        stiff, limp = steady["default"][w], steady["EI=0"][w]
        rise = 100 * (stiff.verticality_m / limp.verticality_m - 1)
        print(f"{w:.0f} rad/s: verticality {limp.verticality_m:.5f} -> {stiff.verticality_m:.5f} m "
              f"({rise:+.2f} %), tip radius {limp.tip_radius_m:.5f} -> {stiff.tip_radius_m:.5f} m")
        assert rise == pytest.approx(expected[w], abs=0.1)
