"""The numbers behind the shape pictures, from sampled polylines (N, P, 3) of the line in
the world frame (z up; the axis of rotation is world z; each polyline is axis, tow point,
then each link's lower end, as the twin and the recording give it).

- Superposition: every polyline of a window drawn together. Its envelope is the largest
  distance from the axis each point of the line reaches over the window, against the
  point's mean height: the outline of the swept space in the front view. A node is a
  pronounced interior minimum of that outline (the twin's own criterion,
  Observation.find_node, applied to the envelope).
- Tip path: the line's last point over the window; its radius is the tip radius."""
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
    xyz_m: np.ndarray             # (N, 3)
    radius_m: float               # mean distance from the axis
    radius_spread_m: float        # max - min distance from the axis over the window
    height_m: float               # mean height (below the axis's origin: negative)


def tip_path(lines: np.ndarray) -> TipPath:
    if len(lines) == 0:
        raise ValueError("no shapes in the window")
    tip = lines[:, -1, :]
    r = np.hypot(tip[:, 0], tip[:, 1])
    return TipPath(tip, float(r.mean()), float(r.max() - r.min()), float(tip[:, 2].mean()))
