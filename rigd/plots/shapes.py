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
    radius_m: np.ndarray          # (P-1,) per point of the line, tow point first
    height_m: np.ndarray          # (P-1,) mean height of each point
    arc_m: np.ndarray             # (P-1,) mean arc length from the tow point
    node: tuple[float, float, float] | None   # (arc length, radius, height) of the node, or None


def in_window(times: np.ndarray, lines: np.ndarray, t0: float, t1: float):
    keep = (times >= t0 - 1e-9) & (times <= t1 + 1e-9)
    return times[keep], lines[keep]


def envelope(lines: np.ndarray) -> Envelope:
    from rigd.twin.engine import Observation
    if len(lines) == 0:
        raise ValueError("no shapes in the window")
    line = lines[:, 1:, :]                                   # from the tow point on
    r = np.hypot(line[..., 0], line[..., 1])
    r_env = r.max(axis=0)
    z = line[..., 2].mean(axis=0)
    seg = np.linalg.norm(np.diff(line, axis=1), axis=2).mean(axis=0)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    # the outline as a line in a vertical plane: its distance from the axis is r_env
    node = Observation.find_node(np.column_stack([r_env, np.zeros_like(r_env), z]))
    found = None
    if node is not None:
        s, radius, pos = node
        found = (float(s), float(radius), float(pos[2]))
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
