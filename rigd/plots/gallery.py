"""The per-speed gallery of shapes: small multiples, one panel per hold that ran to its end,
each the twin's tether at the end of the hold's settled part seen in its own plane (distance
from the axis against height: the whirl's profile, whatever its phase), titled by its setpoint,
with the hold's mean speed, tip radius and verticality over the settled part (the hold's figures, rigd.plots.curves.hold_point: run.json's where
it has them). Panels share their axes, so the shapes compare at a glance."""
from __future__ import annotations

import math

import numpy as np

from rigd.plots.curves import hold_point, settled
from rigd.plots.run_data import TWIN_SHAPE, RunData
from rigd.plots.shapes import in_window

COLUMNS = 4                  # panels a row


def gallery_data(run: RunData) -> list[dict]:
    """A panel per hold that ran to its end and has a twin shape in its settled part: the
    hold's point (hold_point) with `shape_t_s` and `profile_m` ((P, 2): distance from the
    axis, height, for each point of the polyline, axis first)."""
    times, lines = run.shapes(TWIN_SHAPE)
    panels = []
    for w in run.holds():
        if w.cut:
            continue
        t0, t1 = settled(w)
        ts, ls = in_window(times, lines, t0, t1)
        if not len(ls):
            continue
        line = ls[-1]
        panels.append({**hold_point(run, w), "label": w.label, "shape_t_s": float(ts[-1]),
                       "profile_m": np.column_stack([np.hypot(line[:, 0], line[:, 1]), line[:, 2]])})
    return panels


def speed_text(rad_s: float | None, units) -> str:
    from rigd.display_units import DIGITS
    if rad_s is None:
        return "-"
    return f"{units.speed_of(rad_s):.{max(DIGITS[units.speed] - 2, 1)}f} {units.speed}"


def panel_text(panel: dict, units) -> str:
    """What a panel says under its title: the twin's tip radius and verticality."""
    from rigd.display_units import DIGITS
    d = DIGITS[units.length]

    def shown(v):
        return "-" if v is None else f"{units.length_of(v):.{d}f} {units.length}"
    text = (f"mean speed {speed_text(panel['speed_rad_s'], units)}\ntip radius {shown(panel['twin_tip_radius_m'])}"
            f"\nverticality {shown(panel['twin_verticality_m'])}")
    if panel.get("measured_tip_radius_m") is not None:
        text += (f"\nmeasured: {shown(panel['measured_tip_radius_m'])}, "
                 f"{shown(panel.get('measured_verticality_m'))}")
    return text


def plot_gallery(panels: list[dict], path, title: str, units=None) -> None:
    """The small multiples as PNG (see the module docstring); lengths and speeds in `units`."""
    from rigd.display_units import Units
    from rigd.plots.style import COLORS, figure, save
    u = units or Units()
    if not panels:
        raise ValueError("no hold with a twin shape to draw")
    k = u.length_of(1.0)
    ncols = min(len(panels), COLUMNS)
    nrows = math.ceil(len(panels) / ncols)
    with figure(ncols, nrows, size=(2.9 * ncols, 3.4 * nrows + 0.4), title=title) as (fig, axes):
        allp = np.concatenate([p["profile_m"] for p in panels]) * k
        r_max = max(float(allp[:, 0].max()), 1e-9) * 1.08
        z_lo, z_hi = float(allp[:, 1].min()), float(allp[:, 1].max())
        pad = 0.06 * max(z_hi - z_lo, r_max)
        for ax, p in zip(axes, panels):
            prof = p["profile_m"] * k
            ax.plot(prof[:2, 0], prof[:2, 1], color="0.55", lw=2.0, gid="arm")
            ax.plot(prof[1:, 0], prof[1:, 1], "-", color=COLORS["twin"], lw=1.4, gid="shape")
            ax.plot(prof[-1, 0], prof[-1, 1], "o", color=COLORS["twin"], ms=4, gid="tip")
            ax.axvline(0, color="0.6", lw=0.8)
            ax.set_title(f"segment {p['segment']}: {speed_text(p['setpoint_rad_s'], u)}")
            ax.text(0.97, 0.03, panel_text(p, u), transform=ax.transAxes, ha="right", va="bottom", fontsize=7.5,
                    gid="figures")
            ax.set_xlim(-0.04 * r_max, r_max)
            ax.set_ylim(z_lo - pad, z_hi + pad)
            ax.set_aspect("equal", adjustable="box")
            ax.set_xlabel(f"from the axis ({u.length})")
            ax.set_ylabel(f"z ({u.length})")
        for ax in axes[len(panels):]:
            ax.set_visible(False)
        save(fig, path)
