"""The rig's own line (spiderwire-58in, preset untouched, default time step) survives every
motion a rig gives its arm: brisk spin-ups, steps, an e-stop, long holds at every speed of
the experiment, and random schedules within the control limits (issue 12).

Survival alone is not the claim: each case also checks the state it ends in is the physics
(finite, the line no longer than itself, verticality rising with speed)."""
from __future__ import annotations

import numpy as np
import pytest

from rigd.config import ControlConfig
from rigd.twin.engine import Twin
from rigd.twin.motion import PiecewiseLinearSpeed
from rigd.twin.presets import load_twin_config
from rigd.twin.steady import parallel_map

PRESET = "spiderwire-58in"
MAX_SPEED = ControlConfig().max_speed_rad_s          # the regulator never asks for more
# rad/s^2: the thesis motor at full duty from rest, its no-load 470 rpm over tau 0.2 s; the arm
# cannot turn faster than that, so a schedule's step is a ramp at this rate
MAX_ACCEL = 470 * 2 * np.pi / 60 / 0.2


def follow(times, speeds, until_s):
    """Run the twin along linear ramps between knots; the observation at the end."""
    twin = Twin(load_twin_config(PRESET))
    twin.follow(PiecewiseLinearSpeed(tuple(times), tuple(speeds)), until_s)
    return twin.observe()


def physical(o, cfg=load_twin_config(PRESET)) -> None:
    assert np.all(np.isfinite(o.polyline_m))
    segments = np.linalg.norm(np.diff(o.polyline_m[1:], axis=0), axis=1)
    assert segments.sum() == pytest.approx(cfg.tether.length, rel=1e-6)   # rigid links stay rigid
    assert 0 < o.verticality_m <= cfg.tether.length + 1e-9
    assert o.tip_radius_m <= cfg.tow_radius + cfg.tether.length


@pytest.mark.parametrize("name,times,speeds,until,final_w", [
    ("spin-up 0->25 in 0.3 s", (0, 0.3), (0, 25), 6.0, 25),
    ("spin-up 0->12 in 0.15 s", (0, 0.15), (0, 12), 6.0, 12),
    ("steps 12->25->12", (0, 3, 3.01, 7, 7.01), (0, 12, 25, 25, 12), 11.0, 12),
    ("e-stop 25->0 in 0.5 s", (0, 3, 6, 6.5), (0, 25, 25, 0), 9.0, 0),
])
def test_the_rigs_line_survives_a_rigs_motions(name, times, speeds, until, final_w):
    o = follow(times, speeds, until)
    physical(o)
    assert o.omega_rad_s == pytest.approx(final_w, abs=1e-4)
    print(f"{name}: tip radius {o.tip_radius_m:.4f} m, verticality {o.verticality_m:.4f} m at {until} s")


def _staircase(_):
    """12, 13, ... 25 rad/s, each reached in 0.5 s and held 30 s; the state at each hold's end."""
    speeds = np.arange(12, 26)
    times, knots, t = [0.0], [0.0], 0.0
    for w in speeds:
        times += [t + 0.5, t + 30.5]
        knots += [float(w), float(w)]
        t += 30.5
    twin = Twin(load_twin_config(PRESET))
    motion = PiecewiseLinearSpeed(tuple(times), tuple(knots))
    out = []
    for k in range(len(speeds)):
        twin.follow(motion, times[2 + 2 * k])
        o = twin.observe()
        physical(o)
        out.append((o.omega_rad_s, o.tip_radius_m, o.verticality_m))
    return out


def test_a_30_s_hold_at_every_speed_of_the_experiment():
    holds = _staircase(None)
    w, r, v = np.array(holds).T
    for row in holds:
        print("hold %.0f rad/s: tip radius %.4f m, verticality %.4f m" % row)
    assert np.allclose(w, np.arange(12, 26), atol=1e-6)
    assert np.all(np.diff(v) < 0)        # the line rises (verticality falls) with every rad/s...
    # ...and the tip radius barely moves over the range (0.45 m within 2 %, as measured)
    assert np.ptp(r) / r.mean() < 0.02


def random_schedule(seed: int, duration_s: float = 6.0):
    """Knots from rest: holds, ramps, and steps (at MAX_ACCEL), speeds 0..MAX_SPEED."""
    rng = np.random.default_rng(seed)
    times, speeds = [0.0], [0.0]
    while times[-1] < duration_s:
        kind = rng.choice(["hold", "ramp", "step"])
        w0 = speeds[-1]
        if kind == "hold":
            times.append(times[-1] + rng.uniform(0.3, 2.0))
            speeds.append(w0)
            continue
        w1 = float(rng.uniform(0.0, MAX_SPEED))
        accel = MAX_ACCEL if kind == "step" else rng.uniform(5.0, MAX_ACCEL)
        span = max(abs(w1 - w0) / accel, 0.01)
        times.append(times[-1] + span)
        speeds.append(w1)
    return times, speeds


def _random_case(seed: int):
    times, speeds = random_schedule(seed)
    twin = Twin(load_twin_config(PRESET))
    twin.follow(PiecewiseLinearSpeed(tuple(times), tuple(speeds)), times[-1] + 1.0)
    o = twin.observe()
    physical(o)
    return seed, len(times), max(speeds)


def test_fifty_random_schedules_run_without_a_restart():
    done = parallel_map(_random_case, list(range(50)))
    assert [seed for seed, _, _ in done] == list(range(50))
    assert max(top for _, _, top in done) > 0.9 * MAX_SPEED      # the schedules reach the limit
    print(f"50 random schedules, {sum(n for _, n, _ in done)} knots, none diverged")
