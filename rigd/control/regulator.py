"""Speed regulator: feedforward from the identified model on a slew-limited reference,
plus PI on the observer's speed, with anti-windup, an output clamp and a bumpless start.

Every duty it returns is finite and within 0..max_duty: a NaN or infinite input raises
NonFiniteInput (the loop trips on it) instead of reaching the clamp, where min(max, nan) is
max: full duty. While the tach is blind (`hold`) it gives the model's duty for the reference
and leaves the integral alone."""
from __future__ import annotations

import math
from dataclasses import dataclass

from rigd.config import control_default as _default  # one source of defaults
from rigd.control.model import MotorModel


@dataclass
class RegulatorSettings:
    kp: float = _default("kp")                        # duty per rad/s
    ki: float = _default("ki")                        # duty per rad
    slew_rad_s2: float = _default("slew_rad_s2")      # 25 overshot 2.3 % with an identified model
    max_duty: float = _default("max_duty")
    integral_limit: float = _default("integral_limit")


class NonFiniteInput(ValueError):
    """An input to the regulator is NaN or infinite."""


def _finite(**values: float) -> None:
    bad = [f"{k}={v}" for k, v in values.items() if not math.isfinite(v)]
    if bad:
        raise NonFiniteInput("regulator input not finite: " + ", ".join(bad))


class Regulator:
    def __init__(self, model: MotorModel, settings: RegulatorSettings | None = None):
        self.m = model
        self.s = settings or RegulatorSettings()
        self.reference = 0.0          # slew-limited setpoint
        self.alpha_ref = 0.0
        self.integral = 0.0
        self.duty = 0.0

    def start(self, omega_now: float, duty_now: float) -> None:
        """Bumpless: the reference starts at the present speed, the integral absorbs the
        difference between the present duty and the feedforward."""
        self.reference = omega_now
        self.alpha_ref = 0.0
        self.integral = max(-self.s.integral_limit,
                            min(self.s.integral_limit, duty_now - self.m.steady_duty(omega_now)))
        self.duty = duty_now

    def step(self, setpoint: float, omega: float, disturbance: float, dt: float,
             slew_rad_s2: float | None = None) -> float:
        _finite(setpoint=setpoint, omega=omega, disturbance=disturbance, dt=dt)
        s = self.s
        ff = self._feedforward(setpoint, disturbance, dt, slew_rad_s2)
        error = self.reference - omega
        raw = ff + s.kp * error + self.integral
        saturated = raw > s.max_duty or raw < 0.0
        # integrate only on a still reference and an unsaturated output (anti-windup)
        if abs(self.alpha_ref) < 1e-9 and not saturated:
            self.integral = max(-s.integral_limit, min(s.integral_limit, self.integral + s.ki * error * dt))
        return self._out(setpoint, raw)

    def hold(self, setpoint: float, disturbance: float, dt: float, slew_rad_s2: float | None = None) -> float:
        """The tach is blind (edges overdue or refused): the model's duty for the (slewed)
        reference with the last good integral, no P on an estimate nothing confirms and no
        integration, so nothing winds up before the edges come back."""
        _finite(setpoint=setpoint, disturbance=disturbance, dt=dt)
        return self._out(setpoint, self._feedforward(setpoint, disturbance, dt, slew_rad_s2) + self.integral)

    def _feedforward(self, setpoint, disturbance, dt, slew_rad_s2) -> float:
        slew = self.s.slew_rad_s2 if slew_rad_s2 is None else slew_rad_s2
        move = max(-slew * dt, min(slew * dt, setpoint - self.reference))
        self.reference += move
        self.alpha_ref = move / dt if dt > 0 else 0.0
        return self.m.duty_for(self.reference, self.alpha_ref) + disturbance if self.reference > 0 else 0.0

    def _out(self, setpoint: float, raw: float) -> float:
        self.duty = max(0.0, min(self.s.max_duty, raw)) if setpoint > 0 or self.reference > 0 else 0.0
        return self.duty
