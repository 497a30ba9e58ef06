"""The twin's stepping API: the lockstep feed the live rig uses, and parallel determinism."""
import numpy as np
import pytest

from rigd.twin.engine import Twin
from rigd.twin.motion import ConstantSpeed
from rigd.twin.steady import SteadySettings, steady_points


def test_lockstep_feed_matches_prescribed_motion(benchmark_cfg):
    """Feeding measured (t, angle, speed) at 100 Hz, as the control loop will, lands on the
    same whirl as following the motion directly."""
    motion = ConstantSpeed(4.646, 8.0)
    direct = Twin(benchmark_cfg)
    direct.follow(motion, 30.0)
    fed = Twin(benchmark_cfg)
    ticks = np.arange(1, 3001) * 0.01 + 0.0004   # tick times need not be whole steps
    for t in ticks:
        theta, omega, _ = motion.state(t)
        fed.advance_to(float(t), float(theta), float(omega))
    assert abs(fed.time - ticks[-1]) < fed.dt
    a, b = direct.observe(), fed.observe()
    assert b.tip_radius_m == pytest.approx(a.tip_radius_m, rel=2e-3)
    assert b.verticality_m == pytest.approx(a.verticality_m, rel=2e-3)
    assert b.arm_angle_rad == pytest.approx(a.arm_angle_rad, abs=0.06)


def test_advance_to_the_past_does_nothing(benchmark_cfg):
    twin = Twin(benchmark_cfg)
    twin.advance_to(0.5, 0.0, 0.0)
    assert twin.advance_to(0.2, 0.1, 1.0) == 0
    assert twin.time == pytest.approx(0.5)


def test_parallel_points_equal_serial_ones(benchmark_cfg):
    settings = SteadySettings(max_time_s=25.0)
    serial = steady_points(benchmark_cfg, [2.0, 3.0], settings, workers=1)
    parallel = steady_points(benchmark_cfg, [2.0, 3.0], settings, workers=2)
    assert serial == parallel
