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


def fit_circle(samples: list[TipSample], calibrations: dict, guess: tuple | None = None) -> TipFit | None:
    """(r, z, phi) from a hold's detections; None with fewer than 8 usable ones. `guess`:
    (r, z) to start the scan of phi from, or (r, z, phi) to start from alone (the running
    fit's last answer, which a hold's fit almost always agrees with)."""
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

    def residuals(x, keep=None):
        r, z, phi = x
        res = np.concatenate([(cal.project(_tip(r, z, th + phi)) - px).ravel() for cal, th, px in groups])
        return res if keep is None else res[keep]

    def solve(x0, keep=None, loss="linear"):
        try:
            return optimize.least_squares(residuals, x0, x_scale=[0.1, 0.1, 1.0], loss=loss, f_scale=2.0,
                                          kwargs={"keep": keep})
        except ValueError:
            return None

    if guess is not None and len(guess) == 3:
        starts = [tuple(guess)]
    else:
        # phi is periodic and the cost has local minima: start from the best few of a coarse
        # scan (a least-squares start costs ~10-40 ms; a scan point ~0.1 ms)
        r0, z0 = guess[:2] if guess else (0.1, -0.5)
        scan = np.linspace(-math.pi, math.pi, 24, endpoint=False)
        ranked = sorted((float(np.sum(residuals([rr, zz, p]) ** 2)), rr, zz, p)
                        for rr in (r0, 2 * r0 + 0.2) for zz in (z0, 0.5 * z0) for p in scan)
        starts = [x[1:] for x in ranked[:3]]
    best = None
    for x0 in starts:
        # soft L1 past 2 px: a stray detection (another red thing) barely pulls
        sol = solve(list(x0), loss="soft_l1")
        if sol is not None and (best is None or sol.cost < best.cost):
            best = sol
    if best is None:
        return None
    # the figures and their covariance from plain least squares on the points the robust fit
    # kept (within 5 px): the robust loss's Jacobian is scaled by it, its s^2 would not be
    raw = residuals(best.x).reshape(-1, 2)
    keep = np.repeat(np.hypot(raw[:, 0], raw[:, 1]) <= 5.0, 2)
    if keep.sum() >= 16:
        final = solve(best.x, keep) or best
    else:
        final, keep = best, None
    r, z, phi = final.x
    if r < 0:                                  # the same circle, half a turn round
        r, phi = -r, phi + math.pi
    phi = (phi + math.pi) % (2 * math.pi) - math.pi
    res = final.fun
    dof = max(len(res) - 3, 1)
    s2 = float(res @ res) / dof
    try:
        cov = s2 * np.linalg.inv(final.jac.T @ final.jac)
        sr, sz = math.sqrt(max(cov[0, 0], 0.0)), math.sqrt(max(cov[1, 1], 0.0))
    except np.linalg.LinAlgError:
        sr = sz = math.inf
    return TipFit(float(r), float(-z), float(phi), sr, sz, math.sqrt(float(np.mean(res ** 2))) * math.sqrt(2),
                  n, tuple(by_cam))


def tips_in_plane(calibration, tip_px, azimuths_rad) -> np.ndarray:
    """(N, 2) of (tip radius, verticality) where each pixel's ray meets the vertical
    half-plane through the axis at its azimuth; NaN where the camera sees that plane nearly
    edge-on, or the ray meets it behind the camera or on the other half."""
    origin, d = calibration.rays(tip_px)
    psi = np.asarray(azimuths_rad, float)
    normal = np.column_stack([-np.sin(psi), np.cos(psi), np.zeros(len(psi))])
    cos = np.einsum("ij,ij->i", normal, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -(normal @ origin) / cos
    p = origin + s[:, None] * d
    r = p[:, 0] * np.cos(psi) + p[:, 1] * np.sin(psi)
    out = np.column_stack([r, -p[:, 2]])
    out[(np.abs(cos) < MIN_PLANE_COS) | ~(s > 0) | ~(r >= 0)] = np.nan
    return out


def tip_in_plane(calibration, tip_px, azimuth_rad: float) -> tuple[float, float] | None:
    """tips_in_plane for one pixel: (tip radius, verticality), or None."""
    hit = tips_in_plane(calibration, [tip_px], [azimuth_rad])[0]
    return (float(hit[0]), float(hit[1])) if np.isfinite(hit).all() else None


def triangulate(calibrations: list, pixels: list, turns_rad=None) -> np.ndarray:
    """The point nearest every camera's ray (least squares), rig frame. `turns_rad`: each
    ray turned about the axis by this angle first (a frame taken dt before another, in steady
    whirl at w, sees the tip where it was w dt ago: turning that ray by w dt brings it to the
    same instant)."""
    a, b = np.zeros((3, 3)), np.zeros(3)
    for k, (cal, px) in enumerate(zip(calibrations, pixels)):
        o, d = cal.rays([px])
        d = d[0]
        if turns_rad is not None and turns_rad[k]:
            c, s = math.cos(turns_rad[k]), math.sin(turns_rad[k])
            rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            o, d = rot @ o, rot @ d
        m = np.eye(3) - np.outer(d, d)
        a += m
        b += m @ o
    return np.linalg.solve(a, b)
