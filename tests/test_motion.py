"""Arm motions: angle, speed and acceleration agree with each other and with the thesis."""
import numpy as np
import pytest

from rigd.twin.motion import (AdamsAngleStep, AdamsSpeedStep, ConstantSpeed, PiecewiseLinearSpeed,
                              adams_step, parse_profile)

MOTIONS = [
    ConstantSpeed(12.0, 3.0),
    PiecewiseLinearSpeed((1.0, 4.0, 6.0), (2.0, 14.0, 5.0)),
    AdamsAngleStep(0.0, 0.0, 20.0, 15.0),
    AdamsSpeedStep(1.0, 3.0, 9.0, 15.0),
]


@pytest.mark.parametrize("motion", MOTIONS, ids=lambda m: type(m).__name__)
def test_speed_is_derivative_of_angle_and_alpha_of_speed(motion):
    t = np.linspace(0.0, 25.0, 250001)
    theta, omega, alpha = motion.state(t)
    dt = t[1] - t[0]
    assert np.allclose(np.gradient(theta, dt)[1:-1], omega[1:-1], atol=2e-3)
    interior = np.abs(np.gradient(alpha, dt)) < 50  # skip kinks where alpha jumps
    assert np.allclose(np.gradient(omega, dt)[interior][1:-1], alpha[interior][1:-1], atol=2e-3)


def test_adams_step_definition():
    v, _, _ = adams_step(np.array([-1.0, 0.0, 0.5, 1.0, 2.0]), 0.0, 2.0, 1.0, 6.0)
    assert np.allclose(v, [2.0, 2.0, 4.0, 6.0, 6.0])


def test_thesis_sweep_peaks_near_25_rad_s_and_ends_at_15():
    m = AdamsAngleStep(0.0, 0.0, 2000.0, 15.0)
    t = np.linspace(0, 2000, 200001)
    w = m.omega(t)
    assert w.max() == pytest.approx(25.3, abs=0.1)
    assert t[np.argmax(w)] == pytest.approx(1500, abs=20)
    assert w[-1] == pytest.approx(15.0)


def test_constant_speed_is_smooth_and_reaches_speed():
    m = ConstantSpeed(10.0, 4.0)
    th, w, a = m.state(np.array([0.0, 2.0, 4.0, 10.0]))
    assert w.tolist() == pytest.approx([0.0, 5.0, 10.0, 10.0])
    assert a[0] == 0.0 and a[-1] == 0.0
    assert th[-1] == pytest.approx(10.0 * 4.0 / 2 + 10.0 * 6.0)


def test_parse_profile_forms_and_errors():
    assert isinstance(parse_profile("const:5:2"), ConstantSpeed)
    assert parse_profile("ramp:0=0,10=5").omega(np.array(5.0)) == pytest.approx(2.5)
    assert isinstance(parse_profile("adams-angle:0,0,2000,15"), AdamsAngleStep)
    with pytest.raises(ValueError, match="--profile wobble:1: unknown kind"):
        parse_profile("wobble:1")
    with pytest.raises(ValueError, match="must increase"):
        parse_profile("ramp:0=0,0=5")
    with pytest.raises(ValueError, match="X1 must exceed X0"):
        parse_profile("adams-speed:5,0,1,15")


@pytest.mark.parametrize("text, why", [
    ("const:nan", "nan: every number must be finite"), ("const:18:inf", "inf: every number must be finite"),
    ("ramp:0=0,1=nan", "nan: every number must be finite"), ("adams-angle:0,0,1,nan", "must be finite"),
    ("const:250:1", "speed 250 rad/s: at most 200"), ("adams-speed:0,0,1,1e5", "at most 200"),
    ("ramp:0=0,1=-300", "speed -300 rad/s"), ("const:18:-1", "SPINUP_S -1: must be >= 0"),
    ("const:18:1:2", "expected const:W or const:W:SPINUP_S"),
])
def test_a_profile_out_of_range_is_refused_saying_why(text, why):
    """These reached the integrator, which diverged and advised more bending damping
    (`rigd twin run --profile const:nan` exited 1); --omega had the checks."""
    with pytest.raises(ValueError, match=f"--profile {text}: .*{why}"):
        parse_profile(text)
