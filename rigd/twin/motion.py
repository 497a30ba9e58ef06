"""How the arm turns: prescribed profiles, each giving angle, speed and acceleration at t.

All are vectorised over t (numpy arrays in, arrays out). The live rig does not use these:
it feeds measured angles to Twin.advance_to one tick at a time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def adams_step(x, x0: float, h0: float, x1: float, h1: float):
    """ADAMS STEP: h0 + (h1-h0) s^2 (3-2s), s=(x-x0)/(x1-x0) clamped; with d/dx and d2/dx2."""
    x = np.asarray(x, dtype=float)
    span = x1 - x0
    s = np.clip((x - x0) / span, 0.0, 1.0)
    inside = (x > x0) & (x < x1)
    dh = h1 - h0
    value = h0 + dh * s * s * (3 - 2 * s)
    d1 = np.where(inside, dh * 6 * s * (1 - s) / span, 0.0)
    d2 = np.where(inside, dh * 6 * (1 - 2 * s) / span ** 2, 0.0)
    return value, d1, d2


class Motion:
    """theta(t), omega(t), alpha(t); `end_s` is where the profile stops changing (or None)."""
    end_s: float | None = None

    def state(self, t):
        raise NotImplementedError

    def omega(self, t):
        return self.state(t)[1]


@dataclass
class ConstantSpeed(Motion):
    """Spin up smoothly (cubic STEP on speed) from rest to `omega` over `spinup_s`, then hold."""
    omega_rad_s: float
    spinup_s: float = 5.0

    @property
    def end_s(self):
        return self.spinup_s

    def state(self, t):
        t = np.asarray(t, dtype=float)
        w, T = self.omega_rad_s, self.spinup_s
        if T <= 0:
            return w * t, np.full_like(t, w), np.zeros_like(t)
        s = np.clip(t / T, 0.0, 1.0)
        during = t < T
        theta = np.where(during, w * T * (s ** 3 - 0.5 * s ** 4), w * T / 2 + w * (t - T))
        omega = w * s * s * (3 - 2 * s)
        alpha = np.where(during & (t > 0), w * 6 * s * (1 - s) / T, 0.0)
        return theta, omega, alpha


@dataclass
class PiecewiseLinearSpeed(Motion):
    """Linear ramps between (time, speed) knots; constant before the first and after the last."""
    times: tuple[float, ...]
    speeds: tuple[float, ...]

    def __post_init__(self):
        if len(self.times) != len(self.speeds) or len(self.times) < 1:
            raise ValueError("ramp needs matching times and speeds")
        if any(b <= a for a, b in zip(self.times, self.times[1:])):
            raise ValueError("ramp times must increase strictly")
        t = np.asarray(self.times, float)
        w = np.asarray(self.speeds, float)
        # angle at each knot (trapezoid), with the first speed held from t=0
        self._t, self._w = t, w
        self._theta = np.concatenate([[w[0] * t[0]], w[0] * t[0] + np.cumsum(np.diff(t) * (w[1:] + w[:-1]) / 2)])

    @property
    def end_s(self):
        return self.times[-1]

    def state(self, t):
        t = np.asarray(t, dtype=float)
        tk, wk, thk = self._t, self._w, self._theta
        i = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, len(tk) - 1)
        nxt = np.minimum(i + 1, len(tk) - 1)
        span = np.where(nxt > i, tk[nxt] - tk[i], 1.0)
        slope = np.where((nxt > i) & (t >= tk[0]), (wk[nxt] - wk[i]) / span, 0.0)
        before = t < tk[0]
        dt = np.where(before, 0.0, t - tk[i])
        omega = np.where(before, wk[0], wk[i] + slope * dt)
        theta = np.where(before, wk[0] * t, thk[i] + wk[i] * dt + 0.5 * slope * dt * dt)
        return theta, omega, slope


@dataclass
class _AdamsForm(Motion):
    x0: float
    h0: float
    x1: float
    h1: float

    @property
    def end_s(self):
        return self.x1


@dataclass
class AdamsAngleStep(_AdamsForm):
    """The thesis's sweep: theta(t) = STEP(t, x0, h0, x1, h1) * t (speed is not monotonic)."""

    def state(self, t):
        t = np.asarray(t, dtype=float)
        h, d1, d2 = adams_step(t, self.x0, self.h0, self.x1, self.h1)
        return h * t, d1 * t + h, d2 * t + 2 * d1


@dataclass
class AdamsSpeedStep(_AdamsForm):
    """The velocity form: omega(t) = STEP(t, x0, h0, x1, h1)."""

    def state(self, t):
        t = np.asarray(t, dtype=float)
        w, d1, _ = adams_step(t, self.x0, self.h0, self.x1, self.h1)
        # angle: integral of the cubic, piecewise
        a, b = self.x0, self.x1
        span = b - a
        s = np.clip((t - a) / span, 0.0, 1.0)
        pre = self.h0 * np.minimum(t, a)
        mid = self.h0 * span * s + (self.h1 - self.h0) * span * (s ** 3 - 0.5 * s ** 4)
        post = self.h1 * np.maximum(t - b, 0.0)
        return pre + np.where(t > a, mid, 0.0) + post, w, d1


MAX_SPEED_RAD_S = 200.0      # as `rigd twin run --omega`: far past any rig


def _numbers(fields: list[str]) -> list[float]:
    out = [float(x) for x in fields]
    bad = [x for x in out if not math.isfinite(x)]
    if bad:
        raise ValueError(f"{bad[0]}: every number must be finite")
    return out


def _speeds(speeds: list[float]) -> None:
    bad = [w for w in speeds if abs(w) > MAX_SPEED_RAD_S]
    if bad:
        raise ValueError(f"speed {bad[0]:g} rad/s: at most {MAX_SPEED_RAD_S:g} in size")


def parse_profile(text: str) -> Motion:
    """CLI form of a profile.

    const:W[:SPINUP_S]          constant speed with a smooth spin-up (default 5 s)
    ramp:T0=W0,T1=W1,...        linear ramps between knots (seconds = rad/s)
    adams-angle:X0,H0,X1,H1     theta = STEP(t, X0, H0, X1, H1) * t  (the thesis's sweep)
    adams-speed:X0,H0,X1,H1     omega = STEP(t, X0, H0, X1, H1)
    """
    kind, _, args = text.partition(":")
    try:
        if kind == "const":
            parts = _numbers(args.split(":"))
            if len(parts) not in (1, 2):
                raise ValueError("expected const:W or const:W:SPINUP_S")
            _speeds(parts[:1])
            if len(parts) == 2 and parts[1] < 0:
                raise ValueError(f"SPINUP_S {parts[1]:g}: must be >= 0")
            return ConstantSpeed(*parts)
        if kind == "ramp":
            knots = [tuple(_numbers(k.split("="))) for k in args.split(",")]
            if any(len(k) != 2 for k in knots):
                raise ValueError("each knot is TIME=SPEED")
            _speeds([k[1] for k in knots])
            return PiecewiseLinearSpeed(tuple(k[0] for k in knots), tuple(k[1] for k in knots))
        if kind in ("adams-angle", "adams-speed"):
            vals = _numbers(args.split(","))
            if len(vals) != 4:
                raise ValueError("needs X0,H0,X1,H1")
            if vals[2] <= vals[0]:
                raise ValueError("X1 must exceed X0")
            _speeds([vals[1], vals[3]])                       # H0, H1: rad/s in both forms
            return (AdamsAngleStep if kind == "adams-angle" else AdamsSpeedStep)(*vals)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--profile {text}: {exc}") from None
    raise ValueError(f"--profile {text}: unknown kind {kind!r} (const, ramp, adams-angle, adams-speed)")
