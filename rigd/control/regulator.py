"""Speed regulator: feedforward from the identified model on a slew-limited reference,
plus PI on the observer's speed, with anti-windup, an output clamp and a bumpless start."""
from __future__ import annotations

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
        s = self.s
        slew = s.slew_rad_s2 if slew_rad_s2 is None else slew_rad_s2
        gap = setpoint - self.reference
        move = max(-slew * dt, min(slew * dt, gap))
        self.reference += move
        self.alpha_ref = move / dt if dt > 0 else 0.0
        error = self.reference - omega
        ff = self.m.duty_for(self.reference, self.alpha_ref) + disturbance if self.reference > 0 else 0.0
        raw = ff + s.kp * error + self.integral
        saturated = raw > s.max_duty or raw < 0.0
        # integrate only on a still reference and an unsaturated output (anti-windup)
        if abs(self.alpha_ref) < 1e-9 and not saturated:
            self.integral = max(-s.integral_limit, min(s.integral_limit, self.integral + s.ki * error * dt))
        self.duty = max(0.0, min(s.max_duty, raw)) if setpoint > 0 or self.reference > 0 else 0.0
        return self.duty
