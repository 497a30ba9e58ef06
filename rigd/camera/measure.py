"""Verticality and tip radius from tip detections on the rig's clock.

In steady whirl the tip runs a horizontal circle about the axis, at radius r and height z,
a constant angle phi behind (or ahead of) the arm: tip(t) = (r cos(theta(t) + phi),
r sin(theta(t) + phi), z), theta the arm's angle from the tach edges. Over a hold, the
detections of every camera fit (r, z, phi) by least squares in pixels (scipy), with the
covariance s^2 (J^T J)^-1 as the uncertainty of the mean. A constant delay between a
frame's stamp and its exposure is a constant angle at a constant speed: phi takes it.

Per frame (the time series): with one camera, the tip is where the frame's ray meets the
vertical half-plane through the axis at theta + phi (the thesis's arrangement: a camera
looking across that plane); frames that see the plane nearly edge-on are left out. With
two cameras whose frames coincide, the rays are triangulated (no phi needed).

Verticality is measured down from the tow point, which is at the arm's height (z = 0):
h = -z. Tip radius: r.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

TICKS_PER_S = 2e6                 # the MCU's edge timer (rigd.control.estimator)
MIN_PLANE_COS = 0.35              # per-frame: the half-plane at least ~20 deg off edge-on


class ArmPhase:
    """The arm's angle on the MCU clock, from the tach's edges: one marker pitch per edge,
    interpolated between edges (the arm's angle at the first marker edge is 0, a constant
    the fitted phi absorbs). No angle before two edges or long after the last one."""

    def __init__(self, markers: int = 1, keep: int = 4000):
        self.pitch = 2 * math.pi / markers
        self._edges: deque[tuple[float, int]] = deque(maxlen=keep)   # (MCU s, edge count)
        self._last: tuple[int, int] | None = None
        self._wrap = 0

    def observe(self, tel) -> None:
        key = (tel.edge_count, tel.last_edge_ticks)
        if self._last is not None and key == self._last:
            return
        if self._last is not None and tel.last_edge_ticks < self._last[1] and tel.edge_count > self._last[0]:
            self._wrap += 1 << 32             # the 32-bit tick counter wrapped
        if self._last is not None and tel.edge_count < self._last[0]:
            self._edges.clear()               # the MCU restarted: counts begin again
            self._wrap = 0
        self._last = key
        if tel.edge_count:
            self._edges.append(((tel.last_edge_ticks + self._wrap) / TICKS_PER_S, int(tel.edge_count)))

    def speed_at(self, t: float) -> float | None:
        """The arm's speed over the last edge interval before t, rad/s."""
        e = self._edges
        for i in range(len(e) - 1, 0, -1):
            (t0, n0), (t1, n1) = e[i - 1], e[i]
            if t1 <= t + 1e-9 and t1 > t0:
                return self.pitch * (n1 - n0) / (t1 - t0)
        return None

    def angle_at(self, t: float) -> float | None:
        e = self._edges
        if len(e) < 2 or t < e[0][0]:
            return None
        # edges are recent: search from the end
        for i in range(len(e) - 1, 0, -1):
            (t0, n0), (t1, n1) = e[i - 1], e[i]
            if t0 <= t <= t1 and t1 > t0:
                return self.pitch * (n0 + (n1 - n0) * (t - t0) / (t1 - t0))
            if t1 < t:
                break
        (t0, n0), (t1, n1) = e[-2], e[-1]
        period = (t1 - t0) / max(n1 - n0, 1)
        if t > t1 and t - t1 <= 1.5 * period:          # just past the last edge: extrapolate
            return self.pitch * (n1 + (t - t1) / period)
        return None


@dataclass(frozen=True)
class TipSample:
    camera: str
    t_s: float                    # the rig's clock (MCU time), s
    t_uncertainty_s: float
    tip_px: tuple[float, float]
    arm_angle_rad: float


@dataclass(frozen=True)
class TipFit:
    tip_radius_m: float
    verticality_m: float
    phase_rad: float
    tip_radius_unc_m: float       # 1 sigma of the mean, from the fit's covariance
    verticality_unc_m: float
    rms_px: float
    frames: int
    cameras: tuple[str, ...]

    def as_dict(self) -> dict:
        return {"tip_radius_m": self.tip_radius_m, "tip_radius_unc_m": self.tip_radius_unc_m,
                "verticality_m": self.verticality_m, "verticality_unc_m": self.verticality_unc_m,
                "phase_rad": self.phase_rad, "rms_px": self.rms_px, "frames": self.frames,
                "cameras": list(self.cameras)}


def _tip(r: float, z: float, psi: np.ndarray) -> np.ndarray:
    return np.column_stack([r * np.cos(psi), r * np.sin(psi), np.full(len(psi), z)])


def fit_circle(samples: list[TipSample], calibrations: dict, guess: tuple[float, float] | None = None) -> TipFit | None:
    """(r, z, phi) from a hold's detections; None with fewer than 8 usable ones."""
    from scipy import optimize
    by_cam: dict[str, list[TipSample]] = {}
    for s in samples:
        if s.camera in calibrations:
            by_cam.setdefault(s.camera, []).append(s)
    n = sum(len(v) for v in by_cam.values())
    if n < 8:
        return None
    groups = [(calibrations[c], np.array([s.arm_angle_rad for s in v]), np.array([s.tip_px for s in v], float))
              for c, v in by_cam.items()]

    def residuals(x):
        r, z, phi = x
        return np.concatenate([(cal.project(_tip(r, z, th + phi)) - px).ravel() for cal, th, px in groups])

    r0, z0 = guess or (0.1, -0.5)
    # phi is periodic and the cost has local minima: start from the best few of a coarse scan
    # (each least-squares start costs ~40 ms; a scan point ~0.1 ms)
    scan = np.linspace(-math.pi, math.pi, 24, endpoint=False)
    starts = []
    for rr in (r0, 2 * r0 + 0.2):
        for zz in (z0, 0.5 * z0):
            starts += [(float(np.sum(residuals([rr, zz, p]) ** 2)), rr, zz, p) for p in scan]
    starts.sort(key=lambda s: s[0])
    best = None
    for _, rr, zz, phi0 in starts[:3]:
        try:
            # soft L1 past 2 px: a stray detection (a bead of another red thing) barely pulls
            sol = optimize.least_squares(residuals, [rr, zz, phi0], x_scale=[0.1, 0.1, 1.0],
                                         loss="soft_l1", f_scale=2.0)
        except ValueError:
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None:
        return None
    r, z, phi = best.x
    if r < 0:                                  # the same circle, half a turn round
        r, phi = -r, phi + math.pi
    phi = (phi + math.pi) % (2 * math.pi) - math.pi
    res = best.fun
    dof = max(len(res) - 3, 1)
    s2 = float(res @ res) / dof
    try:
        cov = s2 * np.linalg.inv(best.jac.T @ best.jac)
        sr, sz = math.sqrt(max(cov[0, 0], 0.0)), math.sqrt(max(cov[1, 1], 0.0))
    except np.linalg.LinAlgError:
        sr = sz = math.inf
    return TipFit(float(r), float(-z), float(phi), sr, sz, math.sqrt(float(np.mean(res ** 2))) * math.sqrt(2),
                  n, tuple(by_cam))


def tip_in_plane(calibration, tip_px, azimuth_rad: float) -> tuple[float, float] | None:
    """(tip radius, verticality) where the pixel's ray meets the vertical half-plane through
    the axis at this azimuth; None when the camera sees that plane nearly edge-on or the
    ray meets it behind the camera."""
    origin, d = calibration.rays([tip_px])
    d = d[0]
    normal = np.array([-math.sin(azimuth_rad), math.cos(azimuth_rad), 0.0])
    cos = float(normal @ d)
    if abs(cos) < MIN_PLANE_COS:
        return None
    s = -float(normal @ origin) / cos
    if s <= 0:
        return None
    p = origin + s * d
    r = float(p[0] * math.cos(azimuth_rad) + p[1] * math.sin(azimuth_rad))
    if r < 0:
        return None                            # the other half of the plane
    return r, float(-p[2])


def triangulate(calibrations: list, pixels: list) -> np.ndarray:
    """The point nearest every camera's ray (least squares), rig frame."""
    a, b = np.zeros((3, 3)), np.zeros(3)
    for cal, px in zip(calibrations, pixels):
        o, d = cal.rays([px])
        d = d[0]
        m = np.eye(3) - np.outer(d, d)
        a += m
        b += m @ o
    return np.linalg.solve(a, b)
