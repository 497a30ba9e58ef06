"""The numbers behind the shape pictures, from sampled polylines (N, P, 3) of the line in
the world frame (z up; the axis of rotation is world z; each polyline is axis, tow point,
then each link's lower end, as the twin and the recording give it).

- Superposition: every polyline of a window drawn together. Its envelope is the largest
  distance from the axis each point of the line reaches over the window, against the
  point's mean height: the outline of the swept space in the front view. A node is a
  pronounced interior minimum of that outline (the twin's own criterion,
  Observation.find_node, applied to the envelope).
- Tip path: the line's last point over the window; its mean distance from the axis is the
  tip radius; the orbit (centre, radius) is fitted to the samples, and its spread is the
  samples' radial scatter about it."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Envelope:
    radius_m: np.ndarray          # (M,) along the line, tow point first (POINTS_PER_LINK a link)
    height_m: np.ndarray          # (M,) mean height of each point
    arc_m: np.ndarray             # (M,) mean arc length from the tow point
    node: tuple[float, float, float] | None   # (arc length, radius, height) of the node, or None


POINTS_PER_LINK = 20       # the envelope samples each link: its waist lies inside links, not at joints


def in_window(times: np.ndarray, lines: np.ndarray, t0: float, t1: float):
    keep = (times >= t0 - 1e-9) & (times <= t1 + 1e-9)
    return times[keep], lines[keep]


def along(lines: np.ndarray, per_link: int = POINTS_PER_LINK) -> np.ndarray:
    """Each line (N, P, 3) sampled at `per_link` points a link (straight between its points)."""
    u = np.arange(per_link) / per_link
    a, b = lines[:, :-1, None, :], lines[:, 1:, None, :]
    dense = (a + (b - a) * u[None, None, :, None]).reshape(len(lines), -1, 3)
    return np.concatenate([dense, lines[:, -1:, :]], axis=1)


def envelope(lines: np.ndarray) -> Envelope:
    from rigd.twin.engine import Observation
    if len(lines) == 0:
        raise ValueError("no shapes in the window")
    line = along(lines[:, 1:, :])                            # from the tow point on
    r = np.hypot(line[..., 0], line[..., 1])
    r_env = r.max(axis=0)
    z = line[..., 2].mean(axis=0)
    seg = np.linalg.norm(np.diff(line, axis=1), axis=2).mean(axis=0)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    # the twin's own node criterion on the outline, drawn as a line in a vertical plane
    node = Observation.find_node(np.column_stack([r_env, np.zeros_like(r_env), z]))
    found = None
    if node is not None:
        _, radius, pos = node
        k = int(np.argmin(np.hypot(r_env - radius, z - pos[2])))     # where on the line it is
        found = (float(arc[k]), float(radius), float(pos[2]))
    return Envelope(r_env, z, arc, found)


@dataclass
class TipPath:
    xyz_m: np.ndarray             # (N, 3): the samples, in time order
    radius_m: float               # mean distance from the axis (the twin's tip radius)
    radius_spread_m: float        # the samples' radial scatter about the fitted orbit: the largest
                                  # minus the smallest distance from its centre
    height_m: float               # mean height (below the axis's origin: negative)
    centre_m: tuple[float, float]  # the fitted orbit's centre (x, y)
    orbit_radius_m: float         # the fitted orbit's radius
    radial_rms_m: float           # RMS of the samples' distances from the centre about orbit_radius_m


def fit_orbit(xy: np.ndarray) -> tuple[tuple[float, float], float]:
    """The circle through planar points in the least-squares sense (Kasa's algebraic fit):
    (centre, radius). Fewer than 3 points, or points on a line: the axis as centre and the
    mean distance from it."""
    xy = np.asarray(xy, dtype=float)
    if len(xy) >= 3:
        a = np.column_stack([xy, np.ones(len(xy))])
        sol, _, rank, _ = np.linalg.lstsq(a, (xy ** 2).sum(axis=1), rcond=None)
        if rank == 3:
            c = sol[:2] / 2
            r2 = sol[2] + c @ c
            if r2 > 0 and np.all(np.isfinite(c)):
                return (float(c[0]), float(c[1])), float(np.sqrt(r2))
    return (0.0, 0.0), float(np.hypot(xy[:, 0], xy[:, 1]).mean()) if len(xy) else 0.0


def tip_path(lines: np.ndarray) -> TipPath:
    """The tip's samples (the line's last point) over a window, with the orbit fitted to them.
    The samples come at the recording's shape rate (25 Hz: 8.7 a turn at 18 rad/s), so they
    are points on the orbit, not a path to join."""
    if len(lines) == 0:
        raise ValueError("no shapes in the window")
    tip = lines[:, -1, :]
    r = np.hypot(tip[:, 0], tip[:, 1])
    centre, orbit = fit_orbit(tip[:, :2])
    d = np.hypot(tip[:, 0] - centre[0], tip[:, 1] - centre[1])
    return TipPath(tip, float(r.mean()), float(d.max() - d.min()), float(tip[:, 2].mean()), centre, orbit,
                   float(np.sqrt(np.mean((d - orbit) ** 2))))
