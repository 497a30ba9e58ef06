"""The identified duty-to-speed model the controller leans on.

In identified form (no need to know k and R apart):  tau * A * dw/dt = duty - A w - B - d
  A   duty per rad/s at steady state,  B   duty to overcome friction,
  tau mechanical time constant,        d   load disturbance (estimated on line).
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field


class MotorModel(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    a_duty_per_rad_s: float = Field(gt=0)
    b_duty: float = Field(ge=0, lt=1)
    tau_s: float = Field(gt=0)
    duty_per_nm: float | None = Field(None, gt=0, description="duty per N m of load (R / (k V)); "
                                      "not identifiable from speed alone: from the motor's data")

    def steady_duty(self, omega: float) -> float:
        return self.a_duty_per_rad_s * abs(omega) + self.b_duty if omega else 0.0

    def duty_for(self, omega: float, alpha: float) -> float:
        """Duty that holds `omega` while accelerating at `alpha` (feedforward)."""
        return self.steady_duty(omega) + self.tau_s * self.a_duty_per_rad_s * alpha

    def accel(self, omega: float, duty: float, disturbance: float = 0.0) -> float:
        drive = duty - disturbance - self.a_duty_per_rad_s * omega
        friction = self.b_duty if omega > 1e-6 or drive > self.b_duty else max(drive, 0.0)
        return (drive - friction) / (self.tau_s * self.a_duty_per_rad_s)

    @classmethod
    def from_plant_params(cls, motor) -> "MotorModel":
        """The exact model of sim.plant.MotorParams (for tests; the rig uses `identify`)."""
        k, r, v = motor.k_nm_per_a, motor.resistance_ohm, motor.supply_v
        g = k * k / r + motor.viscous_nms               # N m per rad/s
        scale = r / (k * v)                              # duty per N m
        return cls(a_duty_per_rad_s=g * scale, b_duty=motor.coulomb_nm * scale,
                   tau_s=motor.inertia_kg_m2 / g, duty_per_nm=scale)

    @classmethod
    def load(cls, path: str | Path) -> "MotorModel":
        with open(path, "rb") as fh:
            try:
                data = tomllib.load(fh)
            except RecursionError:         # nested thousands deep: tomllib recurses
                raise ValueError("not valid TOML: nested too deeply") from None
        return cls.model_validate(data.get("model", data))

    def to_toml(self, gains: dict | None = None) -> str:
        lines = ["# identified by `rigd identify`", "[model]"]
        lines += [f"{k} = {v!r}" for k, v in self.model_dump().items() if v is not None]
        if gains:
            lines += ["", "[suggested_gains]"] + [f"{k} = {v!r}" for k, v in gains.items()]
        return "\n".join(lines) + "\n"

    def suggested_gains(self, bandwidth_rad_s: float = 8.0) -> dict:
        """PI for a closed loop about `bandwidth` (the observer gives speed between edges)."""
        kp = self.a_duty_per_rad_s * max(self.tau_s * bandwidth_rad_s - 1.0, 0.5)
        return {"kp_duty_per_rad_s": kp, "ki_duty_per_rad": kp / max(self.tau_s, 0.05),
                "observer_gain": 0.6}


def tach_speed(period_ticks: int, markers: int, ticks_per_s: float = 2e6) -> float:
    return 2 * math.pi / markers / (period_ticks / ticks_per_s) if period_ticks else 0.0
