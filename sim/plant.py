"""The plant every simulated backend shares: a PWM-fed DC gear-motor turning the arm, and
an optical tachometer on the arm. SI units.

Default motor parameters come from the thesis's motor data (12 V, 470 rpm at 0.140 A with
no load; 300 rpm at 25 oz in and 0.650 A; 160 rpm at 20 oz in and 0.850 A). The maker's
last two points are not consistent with each other or with one DC-motor model, so the fit
uses the no-load point and the 300 rpm point only, with Kt = Ke = k (an ideal machine at
the output shaft):
  speed-torque slope  (49.22 - 31.42) rad/s / 0.1765 N m = 100.8 rad/s per N m = R / k^2
  no-load             12 V = R * 0.140 A + k * 49.22 rad/s
  => k = 0.2288 N m/A, R = 5.28 ohm; no-load torque k * 0.140 A = 0.032 N m, split into
  Coulomb 0.020 N m and viscous 2.4e-4 N m s (the remainder at no-load speed).
At 25 oz in this model draws 0.91 A where the maker says 0.65 A: the gearbox's losses are
not a DC-motor parameter; the speed-torque line, which is what control sees, is kept.
Inductance (2 mH) and inertia (rotor + arm, 2e-3 kg m^2) are typical of the class, not data.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Protocol


class TetherLoad(Protocol):
    def torque(self, t: float, angle_rad: float, omega_rad_s: float) -> float: ...



@dataclass
class MotorParams:
    supply_v: float = 12.0
    resistance_ohm: float = 5.28
    inductance_h: float = 2e-3
    k_nm_per_a: float = 0.2288        # torque constant = back-EMF constant (SI)
    inertia_kg_m2: float = 2e-3       # rotor through the gearbox, plus the arm
    coulomb_nm: float = 0.020
    viscous_nms: float = 2.4e-4


@dataclass
class TachParams:
    """An optical tach reading reflective markers on the arm."""
    markers_per_rev: int = 1
    pulse_s: float = 20e-6            # width of each pulse (rising edge is the event)
    marker_error_rad: float = 0.0     # std. dev. of each marker's fixed placement error
    jitter_s: float = 5e-6            # std. dev. of each edge's timing noise (sensor + ISR)
    miss_prob: float = 0.0            # chance an edge is not seen
    spurious_hz: float = 0.0          # rate of edges from nothing (reflections)
    seed: int = 7


@dataclass
class MotorPlant:
    """Integrates the motor over fixed steps; returns tach edge times within each step.

    `load` (optional) is the tether: `load.torque(t, angle, omega)` in N m, opposing
    positive rotation when positive (sim.tether_load.TwinTetherLoad).
    """
    motor: MotorParams = field(default_factory=MotorParams)
    tach: TachParams = field(default_factory=TachParams)
    load: "TetherLoad | None" = None
    time_s: float = 0.0
    angle_rad: float = 0.0
    omega_rad_s: float = 0.0
    current_a: float = 0.0

    def __post_init__(self):
        self._rng = random.Random(self.tach.seed)
        n = self.tach.markers_per_rev
        self._marker_offsets = [self._rng.gauss(0.0, self.tach.marker_error_rad) if self.tach.marker_error_rad else 0.0
                                for _ in range(n)]
        self._decay_for: tuple[float, float] | None = None
        self._decay = 0.0

    def step(self, dt: float, duty: float, direction: int = 0, supply_v: float | None = None,
             stalled: bool = False) -> list[float]:
        """Advance by dt with the PWM's mean duty (0..1); returns rising-edge times.
        `stalled` locks the rotor (a jam); `supply_v` overrides the supply (a sag)."""
        if stalled:
            m = self.motor
            volts = (m.supply_v if supply_v is None else supply_v) * min(max(duty, 0.0), 1.0)
            self.current_a = (-volts if direction else volts) / m.resistance_ohm
            self.omega_rad_s = 0.0
            self.time_s += dt
            return self._noise([], dt)
        m = self.motor
        volts = (m.supply_v if supply_v is None else supply_v) * min(max(duty, 0.0), 1.0)
        if direction:
            volts = -volts
        # current: exact first-order response over the step at the present speed
        tau_e = m.inductance_h / m.resistance_ohm
        i_inf = (volts - m.k_nm_per_a * self.omega_rad_s) / m.resistance_ohm
        if self._decay_for != (dt, tau_e):     # the same step every time: exp() once
            self._decay_for, self._decay = (dt, tau_e), math.exp(-dt / tau_e)
        decay = self._decay
        i_mean = i_inf + (self.current_a - i_inf) * (1 - decay) * tau_e / dt
        self.current_a = i_inf + (self.current_a - i_inf) * decay
        torque = m.k_nm_per_a * i_mean - m.viscous_nms * self.omega_rad_s
        if self.load is not None:
            torque -= self.load.torque(self.time_s, self.angle_rad, self.omega_rad_s)
        w0 = self.omega_rad_s
        w1 = w0 + torque / m.inertia_kg_m2 * dt
        coulomb_dw = m.coulomb_nm / m.inertia_kg_m2 * dt
        if abs(w1) <= coulomb_dw and abs(w0) <= coulomb_dw:
            w1 = 0.0                                      # stiction holds it
        else:
            w1 -= math.copysign(coulomb_dw, w1 if w1 != 0 else w0)
        theta0 = self.angle_rad
        theta1 = theta0 + 0.5 * (w0 + w1) * dt
        edges = self._edges(theta0, theta1, w0, w1, dt)
        self.angle_rad, self.omega_rad_s = theta1, w1
        edges = self._noise(edges, dt)
        self.time_s += dt
        return edges

    def _noise(self, edges: list[float], dt: float) -> list[float]:
        t = self.tach
        if not edges and not t.spurious_hz:   # nothing to perturb and no draw to make
            return edges
        rng = self._rng
        if t.jitter_s:
            edges = [e + rng.gauss(0.0, t.jitter_s) for e in edges]
        if t.miss_prob:
            edges = [e for e in edges if rng.random() >= t.miss_prob]
        if t.spurious_hz and rng.random() < t.spurious_hz * dt:
            edges.append(self.time_s + rng.random() * dt)
        return sorted(edges)

    def _edges(self, th0: float, th1: float, w0: float, w1: float, dt: float) -> list[float]:
        """Times at which a marker passes the sensor (angle crosses k * 2 pi / markers)."""
        n = self.tach.markers_per_rev
        pitch = 2 * math.pi / n
        lo, hi = sorted((th0, th1))
        first = math.floor(lo / pitch)
        last = math.floor(hi / pitch) + 1
        out = []
        a = 0.5 * (w1 - w0) / dt                         # theta(s) = th0 + w0 s + a s^2
        for k in range(first, last + 1):
            mark = k * pitch + self._marker_offsets[k % n]
            if not lo < mark <= hi:
                continue
            target = mark - th0
            # theta(s) = target: the root written without cancellation (a is often ~0)
            disc = math.sqrt(max(w0 * w0 + 4 * a * target, 0.0))
            denom = w0 + math.copysign(disc, w0 if w0 else 1.0)
            s = 2 * target / denom if denom else math.sqrt(max(target / a, 0.0)) if a else dt
            out.append(self.time_s + min(max(s, 0.0), dt))
        return sorted(out)


def steady_speed(params: MotorParams, duty: float) -> float:
    """Speed the motor settles at with no external load (for tests and feedforward)."""
    v = params.supply_v * duty
    k, r = params.k_nm_per_a, params.resistance_ohm
    # k (v - k w)/r = b w + c  =>  w = (k v / r - c) / (k^2 / r + b)
    w = (k * v / r - params.coulomb_nm) / (k * k / r + params.viscous_nms)
    return max(w, 0.0)


__all__ = ["MotorParams", "TachParams", "MotorPlant", "steady_speed"]
