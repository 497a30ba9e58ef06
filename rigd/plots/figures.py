"""The shape pictures as PNG: superposition (front and bottom view) and the tip's path (top
and side view), in the shared style. World frame, z up; lengths shown in `units`
(rigd.display_units: cm unless asked), computed in metres."""
from __future__ import annotations

import numpy as np

from rigd.plots.shapes import envelope, tip_path
from rigd.plots.style import COLORS, figure, save

MAX_DRAWN = 400          # polylines drawn per window (evenly chosen); the envelope uses all


def _thin(lines: np.ndarray) -> np.ndarray:
    if len(lines) <= MAX_DRAWN:
        return lines
    return lines[np.linspace(0, len(lines) - 1, MAX_DRAWN).round().astype(int)]


def plot_superposition(lines: np.ndarray, path, title: str, measured: np.ndarray | None = None, units=None):
    """Every polyline of the window, front view (x-z) and bottom view (x-y, looking up), the
    envelope's outline and the node. Returns the Envelope (metres)."""
    from rigd.display_units import Units
    u = units or Units()
    k = u.length_of(1.0)
    env = envelope(lines)
    with figure(2, size=(11, 5.2), title=title) as (fig, (front, bottom)):
        for set_, colour, label in ((lines, COLORS["twin"], "twin"), (measured, COLORS["measured"], "measured")):
            if set_ is None or len(set_) == 0:
                continue
            drawn = _thin(set_) * k
            alpha = max(0.04, min(0.5, 8.0 / len(drawn)))
            for k, p in enumerate(drawn):
                front.plot(p[1:, 0], p[1:, 2], color=colour, lw=0.7, alpha=alpha,
                           label=f"{label} ({len(set_)} shapes)" if k == 0 else None)
                bottom.plot(p[1:, 0], p[1:, 1], color=colour, lw=0.7, alpha=alpha)
            bottom.plot(drawn[:, -1, 0], drawn[:, -1, 1], ".", color=colour, ms=2)
        for sign in (1, -1):
            front.plot(sign * env.radius_m * k, env.height_m * k, color="k", lw=1.0, ls=":",
                       label="envelope (largest radius)" if sign == 1 else None)
        if env.node is not None:
            s, r, z = env.node
            label = f"node: {u.length_of(r):.2f} {u.length} from the axis, {u.length_of(s):.2f} {u.length} down the line"
            r, z = r * k, z * k
            front.plot([r, -r], [z, z], "o", color=COLORS["node"], ms=7, mec="k", label=label)
            circle = np.linspace(0, 2 * np.pi, 120)
            bottom.plot(r * np.cos(circle), r * np.sin(circle), color=COLORS["node"], lw=1.2)
        front.axvline(0, color="0.6", lw=0.8)
        bottom.plot(0, 0, "+", color="0.4", ms=10)
        front.set_title("front view")
        front.set_xlabel(f"x ({u.length})"), front.set_ylabel(f"z ({u.length})")
        bottom.set_title("bottom view (looking up)")
        bottom.set_xlabel(f"x ({u.length})"), bottom.set_ylabel(f"y ({u.length})")
        bottom.invert_xaxis()                 # seen from below: x runs the other way
        for ax in (front, bottom):
            ax.set_aspect("equal", adjustable="datalim")
        front.legend(loc="lower left")
        save(fig, path)
    return env


def orbit_caption(tp, units=None) -> str:
    """The fitted orbit in words, in `units` (rigd.display_units.Units)."""
    from rigd.display_units import DIGITS, Units
    u = units or Units()
    d, L = DIGITS[u.length], u.length_of
    return (f"orbit radius {L(tp.orbit_radius_m):.{d}f} {u.length} about ({L(tp.centre_m[0]):.{d}f}, "
            f"{L(tp.centre_m[1]):.{d}f}) {u.length}, spread {L(tp.radius_spread_m):.{d}f} {u.length}")


def plot_tip_path(lines: np.ndarray, path, title: str, tip_radius_m: float | None = None, units=None):
    """The tip over the window as it moves: each sample a dot (the samples come a few a turn:
    joined by chords a steady whirl would look like a wobble), the orbit fitted to them (a
    circle: centre and radius) and the band of the samples' radial scatter about it (its
    spread), top view (x-y); side view (x-z), dots. Lengths in `units` (default cm). Returns
    the TipPath."""
    from rigd.display_units import Units
    u = units or Units()
    k = u.length_of(1.0)
    tp = tip_path(lines)
    xyz = tp.xyz_m * k
    cx, cy, R = tp.centre_m[0] * k, tp.centre_m[1] * k, tp.orbit_radius_m * k
    d = np.hypot(xyz[:, 0] - cx, xyz[:, 1] - cy)
    with figure(2, size=(10, 4.8), title=title) as (fig, (top, side)):
        circle = np.linspace(0, 2 * np.pi, 361)
        ring_x = np.concatenate([cx + d.max() * np.cos(circle), cx + d.min() * np.cos(circle[::-1])])
        ring_y = np.concatenate([cy + d.max() * np.sin(circle), cy + d.min() * np.sin(circle[::-1])])
        top.fill(ring_x, ring_y, color=COLORS["band"], lw=0, gid="spread",
                 label=f"spread {tp.radius_spread_m * k:.2f} {u.length} (samples' radial scatter)")
        top.plot(cx + R * np.cos(circle), cy + R * np.sin(circle), color=COLORS["twin"], lw=1.2, gid="orbit",
                 label=orbit_caption(tp, u))
        top.plot(xyz[:, 0], xyz[:, 1], ".", ls="none", color=COLORS["twin"], ms=3, gid="samples",
                 label=f"tip ({len(xyz)} samples)")
        if tip_radius_m is not None:
            top.plot([], [], " ", label=f"twin tip radius {u.length_of(tip_radius_m):.2f} {u.length}")
        top.plot(0, 0, "+", color="0.4", ms=10)
        top.set_title("top view")
        top.set_xlabel(f"x ({u.length})"), top.set_ylabel(f"y ({u.length})")
        side.plot(xyz[:, 0], xyz[:, 2], ".", ls="none", color=COLORS["twin"], ms=3, gid="samples")
        side.axvline(0, color="0.6", lw=0.8)
        side.set_title("side view")
        side.set_xlabel(f"x ({u.length})"), side.set_ylabel(f"z ({u.length})")
        for ax in (top, side):
            ax.set_aspect("equal", adjustable="datalim")
        top.legend(loc="upper right")
        save(fig, path)
    return tp
