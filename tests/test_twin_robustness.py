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
from rigd.twin.fit import model_curves
from rigd.twin.motion import PiecewiseLinearSpeed
from rigd.twin.presets import load_twin_config
from rigd.twin.steady import parallel_map

PRESET = "spiderwire-58in"
MAX_SPEED = ControlConfig().max_speed_rad_s          # the regulator never asks for more
# rad/s^2: the thesis motor at full duty from rest, its no-load 470 rpm over tau 0.2 s; the arm
# cannot turn faster than that, so a schedule's step is a ramp at this rate
MAX_ACCEL = 470 * 2 * np.pi / 60 / 0.2


def follow(times, speeds, until_s):
    """Run the twin along linear ramps between knots; the twin at the end."""
    twin = Twin(load_twin_config(PRESET))
    twin.follow(PiecewiseLinearSpeed(tuple(times), tuple(speeds)), until_s)
    return twin


def joint_speed(twin) -> float:
    """The fastest the line's joints turn relative to each other, rad/s (0 in steady whirl)."""
    return float(np.max(np.abs(twin.data.qvel[1:])))


@pytest.fixture(scope="module")
def steady():
    """The undamped steady whirl (branch solver) at each speed the cases end at."""
    speeds = np.array([12.0, 25.0] + list(range(12, 26)))
    curves = model_curves(load_twin_config(PRESET), speeds)
    return {float(w): (curves["tip_radius_m"][i], curves["verticality_m"][i]) for i, w in enumerate(speeds)}


def physical(o, cfg=load_twin_config(PRESET)) -> None:
    assert np.all(np.isfinite(o.polyline_m))
    segments = np.linalg.norm(np.diff(o.polyline_m[1:], axis=0), axis=1)
    assert segments.sum() == pytest.approx(cfg.tether.length, rel=1e-6)   # rigid links stay rigid
    assert 0 < o.verticality_m <= cfg.tether.length + 1e-9
    assert o.tip_radius_m <= cfg.tow_radius + cfg.tether.length


@pytest.mark.parametrize("name,times,speeds,until,final_w", [
    ("spin-up 0->25 in 0.3 s", (0, 0.3), (0, 25), 6.0, 25),
    ("spin-up 0->12 in 0.15 s", (0, 0.15), (0, 12), 8.0, 12),
    ("spin-up 0->30 at 1000 rad/s^2", (0, 0.03), (0, 30), 6.0, 30),
    ("steps 12->25->12", (0, 3, 3.01, 7, 7.01), (0, 12, 25, 25, 12), 13.0, 12),
])
def test_the_rigs_line_survives_a_rigs_motions(name, times, speeds, until, final_w, steady):
    twin = follow(times, speeds, until)
    o = twin.observe()
    physical(o)
    assert o.omega_rad_s == pytest.approx(final_w, abs=1e-4)
    print(f"{name}: tip radius {o.tip_radius_m:.4f} m, verticality {o.verticality_m:.4f} m at {until} s, "
          f"joints at most {joint_speed(twin):.2g} rad/s")
    if final_w in steady:     # on the steady whirl: within 0.5 % (12 rad/s settles slowest), joints all but still
        tip, vert = steady[final_w]
        assert o.tip_radius_m == pytest.approx(tip, rel=5e-3)
        assert o.verticality_m == pytest.approx(vert, rel=5e-3)
        assert joint_speed(twin) < 0.05      # measured 1e-6 to 0.041 (a step down to 12 rad/s rings longest)


def test_after_an_e_stop_the_line_comes_to_hang():
    """25 -> 0 rad/s in 0.5 s: the line swings down and its motion dies away."""
    twin = follow((0, 3, 6, 6.5), (0, 25, 25, 0), 6.5)
    cfg, speeds = twin.cfg, []
    for t in (8.0, 11.0, 14.0):
        twin.follow(PiecewiseLinearSpeed((0, 3, 6, 6.5), (0, 25, 25, 0)), t)
        physical(twin.observe())
        speeds.append(joint_speed(twin))
    o = twin.observe()
    print(f"e-stop: joints at most {np.round(speeds, 3)} rad/s at 8, 11, 14 s; verticality {o.verticality_m:.4f} m")
    assert speeds[0] > speeds[1] > speeds[2]          # measured 1.5, 0.42, 0.19 rad/s
    assert o.verticality_m > 0.97 * cfg.tether.length and o.tip_radius_m < cfg.tow_radius + 0.1


def _staircase(speeds):
    """From rest up the stairs: each speed reached in 0.5 s and held 30 s; the state at each
    hold's end."""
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


def test_a_30_s_hold_at_every_speed_of_the_experiment(steady):
    # two staircases (12-18 and 19-25 rad/s), one per core: each stair from the one below
    holds = [h for part in parallel_map(_staircase, [list(range(12, 19)), list(range(19, 26))]) for h in part]
    for w, r, v in holds:
        tip, vert = steady[round(w)]
        print(f"hold {w:.0f} rad/s: tip radius {r:.4f} m ({100 * (r / tip - 1):+.5f} %), "
              f"verticality {v:.4f} m ({100 * (v / vert - 1):+.5f} %)")
        assert r == pytest.approx(tip, rel=1e-5) and v == pytest.approx(vert, rel=1e-5)   # measured <= 2.3e-6
    w = np.array(holds)[:, 0]
    assert np.allclose(w, np.arange(12, 26), atol=1e-4)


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


RANDOM_SCHEDULES = 24     # 50 ran clean too (44 s); 24 keep the suite inside CI's time


def test_random_schedules_run_without_a_restart():
    done = parallel_map(_random_case, list(range(RANDOM_SCHEDULES)))
    assert [seed for seed, _, _ in done] == list(range(RANDOM_SCHEDULES))
    assert max(top for _, _, top in done) > 0.9 * MAX_SPEED      # the schedules reach the limit
    print(f"{RANDOM_SCHEDULES} random schedules, {sum(n for _, n, _ in done)} knots, none diverged")


def test_a_divergence_is_one_line_that_names_the_cure():
    import subprocess
    import sys
    p = subprocess.run([sys.executable, "-m", "rigd.cli", "twin", "run", "--preset", PRESET,
                        "--set", "tether.bending_damping=0", "--profile", "ramp:0=0,0.3=25",
                        "--duration", "2", "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith("rigd: error: the twin's integration diverged between t = 0.4")
    assert "try tether.bending_damping=1e-07 (now 0 N m^2 s" in lines[0]
