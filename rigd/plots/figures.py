"""The shape pictures as PNG: superposition (front and bottom view) and the tip's path (top
and side view), in the shared style. Lengths in metres, world frame, z up."""
from __future__ import annotations

import numpy as np

from rigd.plots.shapes import envelope, tip_path
from rigd.plots.style import COLORS, figure, save

MAX_DRAWN = 400          # polylines drawn per window (evenly chosen); the envelope uses all


def _thin(lines: np.ndarray) -> np.ndarray:
    if len(lines) <= MAX_DRAWN:
        return lines
    return lines[np.linspace(0, len(lines) - 1, MAX_DRAWN).round().astype(int)]


def plot_superposition(lines: np.ndarray, path, title: str, measured: np.ndarray | None = None):
    """Every polyline of the window, front view (x-z) and bottom view (x-y, looking up), the
    envelope's outline and the node. Returns the Envelope."""
    env = envelope(lines)
    with figure(2, size=(11, 5.2), title=title) as (fig, (front, bottom)):
        for set_, colour, label in ((lines, COLORS["twin"], "twin"), (measured, COLORS["measured"], "measured")):
            if set_ is None or len(set_) == 0:
                continue
            drawn = _thin(set_)
            alpha = max(0.04, min(0.5, 8.0 / len(drawn)))
            for k, p in enumerate(drawn):
                front.plot(p[1:, 0], p[1:, 2], color=colour, lw=0.7, alpha=alpha,
                           label=f"{label} ({len(set_)} shapes)" if k == 0 else None)
                bottom.plot(p[1:, 0], p[1:, 1], color=colour, lw=0.7, alpha=alpha)
            bottom.plot(drawn[:, -1, 0], drawn[:, -1, 1], ".", color=colour, ms=2)
        for sign in (1, -1):
            front.plot(sign * env.radius_m, env.height_m, color="k", lw=1.0, ls=":",
                       label="envelope (largest radius)" if sign == 1 else None)
        if env.node is not None:
            s, r, z = env.node
            front.plot([r, -r], [z, z], "o", color=COLORS["node"], ms=7, mec="k",
                       label=f"node: {r * 100:.1f} cm from the axis, {s:.3f} m down the line")
            circle = np.linspace(0, 2 * np.pi, 120)
            bottom.plot(r * np.cos(circle), r * np.sin(circle), color=COLORS["node"], lw=1.2)
        front.axvline(0, color="0.6", lw=0.8)
        bottom.plot(0, 0, "+", color="0.4", ms=10)
        front.set_title("front view")
        front.set_xlabel("x (m)"), front.set_ylabel("z (m)")
        bottom.set_title("bottom view (looking up)")
        bottom.set_xlabel("x (m)"), bottom.set_ylabel("y (m)")
        bottom.invert_xaxis()                 # seen from below: x runs the other way
        for ax in (front, bottom):
            ax.set_aspect("equal", adjustable="datalim")
        front.legend(loc="lower left")
        save(fig, path)
    return env


def plot_tip_path(lines: np.ndarray, path, title: str, tip_radius_m: float | None = None):
    """The tip's path over the window: top view (x-y) with its mean circle, side view (x-z).
    Returns the TipPath."""
    tp = tip_path(lines)
    xyz = tp.xyz_m
    with figure(2, size=(10, 4.8), title=title) as (fig, (top, side)):
        top.plot(xyz[:, 0], xyz[:, 1], color=COLORS["twin"], lw=1.0, label=f"tip path ({len(xyz)} samples)")
        circle = np.linspace(0, 2 * np.pi, 180)
        top.plot(tp.radius_m * np.cos(circle), tp.radius_m * np.sin(circle), "k:", lw=0.8,
                 label=f"mean radius {tp.radius_m * 100:.2f} cm")
        if tip_radius_m is not None:
            top.plot([], [], " ", label=f"twin tip radius {tip_radius_m * 100:.2f} cm")
        top.plot(0, 0, "+", color="0.4", ms=10)
        top.set_title("top view")
        top.set_xlabel("x (m)"), top.set_ylabel("y (m)")
        side.plot(xyz[:, 0], xyz[:, 2], color=COLORS["twin"], lw=1.0)
        side.axvline(0, color="0.6", lw=0.8)
        side.set_title("side view")
        side.set_xlabel("x (m)"), side.set_ylabel("z (m)")
        for ax in (top, side):
            ax.set_aspect("equal", adjustable="datalim")
        top.legend(loc="upper right")
        save(fig, path)
    return tp
