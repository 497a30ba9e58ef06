"""The report's pictures as PNG files, in rigd's one style (rigd.plots.style): speed against
setpoint with each hold's settle band and duty against time (drawn here), the tether's
superposition, tip path and curves against speed (rigd.plots' own functions), and the
speed traces of several runs overlaid. A picture the run has no data for is not drawn: its
caption says why."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rigd.config import control_default

RUN_PICTURES = ("speed", "gallery", "superposition", "tip-path", "curves")   # one progress step each, per run


@dataclass
class Picture:
    title: str
    png: Path | None           # None: not drawn, `caption` says why
    caption: str


def _band(meta: dict) -> float:
    """config.control.settle_band: the settle band's half-width as a fraction of the setpoint."""
    band = ((meta.get("config") or {}).get("control") or {}).get("settle_band")
    return float(band) if isinstance(band, (int, float)) else control_default("settle_band")


def speed_and_duty(run, out: Path) -> Picture:
    """Speed against setpoint (each hold shaded, its settle band drawn), the speed's error
    relative to the setpoint (where the band, a few percent, can be seen), and duty."""
    import numpy as np

    from rigd.plots.run_data import with_breaks       # no line across a gap (a daemon's idle time)
    from rigd.plots.style import COLORS, figure, save
    speed, setpoint = run.series("/rig/speed_rad_s"), run.series("/rig/setpoint_rad_s")
    true, duty = run.series("/rig/true_speed_rad_s"), run.series("/rig/duty")
    title = "speed against setpoint, and duty"
    if speed is None and setpoint is None:
        return Picture(title, None, "not drawn: the recording has no speed channels")
    band = _band(run.meta)
    with figure(1, 3, size=(11, 8.4), title=f"{run.name}: {title}") as (fig, (ax_w, ax_e, ax_d)):
        ax_e.sharex(ax_w)
        ax_d.sharex(ax_w)
        for k, w in enumerate(run.holds()):
            first = k == 0
            for ax in (ax_w, ax_e, ax_d):
                ax.axvspan(w.t0, w.t1, color="0.95", lw=0, label="hold segment" if first and ax is ax_w else None)
            if w.setpoint_rad_s is not None:
                sp = w.setpoint_rad_s
                ax_w.fill_between([w.t0, w.t1], sp * (1 - band), sp * (1 + band), color=COLORS["band"], lw=0,
                                  label=f"settle band (setpoint ± {band * 100:g} %)" if first else None)
            ax_e.fill_between([w.t0, w.t1], -band * 100, band * 100, color=COLORS["band"], lw=0)
        if setpoint is not None:
            ax_w.plot(*with_breaks(*setpoint), color=COLORS["setpoint"], ls="--", lw=1.0, label="setpoint")
        for series, colour, label in ((true, COLORS["adams"], "true speed (sim)"),
                                      (speed, COLORS["measured"], "speed (estimate)")):
            if series is None:
                continue
            ax_w.plot(*with_breaks(*series), color=colour, lw=1.0, label=label)
            if setpoint is not None:
                sp = np.interp(series[0], *setpoint)
                moving = sp > 0.05 * max(float(np.nanmax(setpoint[1])), 1e-9)   # no percent of ~0
                err = np.where(moving, 100 * (series[1] - sp) / np.where(moving, sp, 1.0), np.nan)
                ax_e.plot(*with_breaks(series[0], err), color=colour, lw=0.9)
        ax_w.set_ylabel("arm speed (rad/s)")
        ax_w.legend(loc="lower right")
        ax_e.axhline(0, color=COLORS["setpoint"], lw=0.8, ls="--")
        ax_e.set_ylim(-4 * band * 100, 4 * band * 100)
        ax_e.set_ylabel("error (% of setpoint)")
        if duty is not None:
            ax_d.plot(*with_breaks(*duty), color=COLORS["branch"], lw=1.0, label="duty")
        else:
            ax_d.text(0.5, 0.5, "no duty channel", transform=ax_d.transAxes, ha="center")
        ax_d.set_ylabel("duty (fraction)")
        ax_d.set_xlabel("time since the run began (s)")
        save(fig, out)
    return Picture(title, out, f"Grey: each hold segment; blue: its settle band, setpoint ± {band * 100:g} % "
                               "(config.control.settle_band), also in the middle panel, the speed's error "
                               f"in percent of the setpoint (clipped at ± {4 * band * 100:g} %).")


def _settled_half(run):
    """(t0, t1, label) of the last hold segment's settled half, or None without holds."""
    from rigd.plots.curves import settled
    holds = run.holds()
    if not holds:
        return None
    w = holds[-1]
    return (*settled(w), f"{w.label}, settled half")


def _no_shapes(run, what: str) -> str:
    from rigd.plots.run_data import TWIN_SHAPE
    have = run.shapes(TWIN_SHAPE)[0]
    if not len(have):
        return "not drawn: the run has no twin shapes (recorded with --twin-preset none?)"
    return f"not drawn: no tether shapes in {what} (the twin's cover {have[0]:.2f} s to {have[-1]:.2f} s)"


def _last_hold_shapes(run, title: str):
    """(t0, t1, what, twin shapes) of the last hold's settled half, or a Picture saying why not."""
    from rigd.plots.run_data import TWIN_SHAPE
    from rigd.plots.shapes import in_window
    window = _settled_half(run)
    if window is None:
        return Picture(title, None, "not drawn: the run has no hold segment")
    t0, t1, what = window
    lines = in_window(*run.shapes(TWIN_SHAPE), t0, t1)[1]
    if not len(lines):
        return Picture(title, None, _no_shapes(run, what))
    return t0, t1, what, lines


def gallery(run, out: Path, units=None) -> Picture:
    """The twin's shape at each hold, small multiples (rigd.plots.gallery)."""
    from rigd.plots.gallery import gallery_data, plot_gallery
    title = "the twin's shape at each hold"
    if not run.holds():
        return Picture(title, None, "not drawn: the run has no hold segment")
    panels = gallery_data(run)
    if not panels:
        return Picture(title, None, _no_shapes(run, "any hold's settled half"))
    plot_gallery(panels, out, f"{run.name}: {title}", units)
    return Picture(title, out, f"{len(panels)} hold segment{'s' if len(panels) != 1 else ''}, one panel each, titled "
                               "by its setpoint: the twin's line at the end of the hold's settled half, in its own "
                               "plane (distance from the axis against height; grey: the arm), with the hold's mean "
                               "speed, tip radius and verticality over the settled half (as in the segment table).")


def superposition(run, out: Path, units=None) -> Picture:
    from rigd.plots.figures import plot_superposition
    from rigd.plots.run_data import MEASURED_SHAPE
    from rigd.plots.shapes import in_window
    title = "superposition of the tether's shapes"
    got = _last_hold_shapes(run, title)
    if isinstance(got, Picture):
        return got
    t0, t1, what, lines = got
    measured = in_window(*run.shapes(MEASURED_SHAPE), t0, t1)[1]
    env = plot_superposition(lines, out, f"superposition, {run.name}: {what}", measured if len(measured) else None,
                             units)
    u = units or _default_units()
    node = "no node" if env.node is None else \
        (f"node {u.length_of(env.node[1]):.2f} {u.length} from the axis, "
         f"{u.length_of(env.node[0]):.2f} {u.length} down the line")
    return Picture(title, out, f"{what} ({t0:.2f} s to {t1:.2f} s): {len(lines)} twin shapes"
                               f"{f', {len(measured)} measured' if len(measured) else ''}; {node}.")


def tip_path(run, out: Path, units=None) -> Picture:
    from rigd.plots.figures import orbit_caption, plot_tip_path
    title = "the tip's path"
    got = _last_hold_shapes(run, title)
    if isinstance(got, Picture):
        return got
    t0, t1, what, lines = got
    twin_r = run.mean("/twin/tip_radius_m", t0, t1)
    tp = plot_tip_path(lines, out, f"tip path, {run.name}: {what}", twin_r, units)
    return Picture(title, out, f"{what} ({t0:.2f} s to {t1:.2f} s): {len(lines)} samples of the tip (dots: they "
                               f"come a few a turn), the orbit fitted to them, {orbit_caption(tp, units)} (the "
                               "samples' radial scatter about it, shaded).")


def curves(run, out: Path, branch: bool = True, units=None) -> Picture:
    from rigd.plots.curves import branch_for, hold_points, plot_curves
    from rigd.twin.errors import SolverFailed, TwinUnstable
    from rigd.twin.reference import reference_points
    title = "verticality and tip radius against speed"
    points = hold_points(run)
    if not points:
        return Picture(title, None, "not drawn: the run has no hold segment")
    if not any(p.get("twin_tip_radius_m") is not None or p.get("measured_tip_radius_m") is not None for p in points):
        return Picture(title, None, "not drawn: the run recorded no tip radius (no twin: --twin-preset none?)")
    notes, traced, reference = [], None, []
    twin_meta = run.meta.get("twin")
    if twin_meta:
        from rigd.config import TwinConfig
        try:
            cfg = TwinConfig.model_validate(twin_meta)
        except ValueError as exc:
            cfg = None
            notes.append(f"run.json's twin is not a twin configuration ({str(exc).splitlines()[0]}): no branch")
        if cfg is not None:
            reference = reference_points(cfg, run.meta.get("twin_preset"))
            if branch:
                try:
                    traced = branch_for(cfg, points, reference)
                except (TwinUnstable, SolverFailed) as exc:
                    notes.append(f"the twin's branch could not be traced: {exc}")
            else:
                notes.append("the twin's branch left out (--no-branch)")
    plot_curves(points, out, traced, reference, title=f"{run.name}: {title}", units=units)
    folds = f"; {len(traced['folds'])} folds on the twin's branch" if traced else ""
    ref = "; Table A.1's points for the benchmark" if reference else ""
    return Picture(title, out, f"One point per hold segment (mean over its settled half){folds}{ref}."
                               + "".join(f" {n[0].upper()}{n[1:]}." for n in notes))


def _default_units():
    from rigd.display_units import Units
    return Units()


def run_picture(name: str, run, out: Path, branch: bool, units=None) -> Picture:
    """`units`: rigd.display_units.Units for the tether's pictures (default cm,rad/s)."""
    if name == "speed":
        return speed_and_duty(run, out)
    if name == "gallery":
        return gallery(run, out, units)
    if name == "superposition":
        return superposition(run, out, units)
    if name == "tip-path":
        return tip_path(run, out, units)
    return curves(run, out, branch, units)


def overlay(runs: list, out: Path) -> Picture:
    """Speed, its error relative to the setpoint, and duty of several runs on one time base
    (s since each run began), one colour a run; earlier runs drawn wider, so a run that
    lies on top of another still shows the one below."""
    import numpy as np

    from rigd.plots.run_data import with_breaks
    from rigd.plots.style import COLORS, figure, save
    title = "speed, error and duty of the runs, overlaid"
    if not any(r.series("/rig/speed_rad_s") is not None for r in runs):
        return Picture(title, None, "not drawn: no run has a speed channel")
    band = max(_band(r.meta) for r in runs)
    with figure(1, 3, size=(11, 8.4), title=title) as (fig, (ax_w, ax_e, ax_d)):
        ax_e.sharex(ax_w)
        ax_d.sharex(ax_w)
        for k, r in enumerate(runs):
            colour = f"C{k % 10}"                  # matplotlib's default cycle: one colour per run
            lw = 1.0 + 1.6 * (len(runs) - 1 - k) / max(len(runs) - 1, 1)
            name = f"{k + 1}: {r.name}"
            speed, setpoint, duty = (r.series(e) for e in ("/rig/speed_rad_s", "/rig/setpoint_rad_s", "/rig/duty"))
            if setpoint is not None:
                ax_w.plot(*with_breaks(*setpoint), color=colour, ls="--", lw=0.8, alpha=0.7)
            if speed is not None:
                ax_w.plot(*with_breaks(*speed), color=colour, lw=lw, label=name)
                if setpoint is not None:
                    sp = np.interp(speed[0], *setpoint)
                    moving = sp > 0.05 * max(float(np.nanmax(setpoint[1])), 1e-9)
                    ax_e.plot(*with_breaks(speed[0], np.where(moving, 100 * (speed[1] - sp) / np.where(moving, sp, 1.0),
                                                              np.nan)), color=colour, lw=lw)
            if duty is not None:
                ax_d.plot(*with_breaks(*duty), color=colour, lw=lw, label=name)
        ax_w.plot([], [], color="0.4", ls="--", lw=0.8, label="setpoints (dashed)")
        ax_w.set_ylabel("arm speed (rad/s)")
        ax_e.axhspan(-band * 100, band * 100, color=COLORS["band"], lw=0)
        ax_e.set_ylim(-4 * band * 100, 4 * band * 100)
        ax_e.set_ylabel("error (% of setpoint)")
        ax_d.set_ylabel("duty (fraction)")
        ax_d.set_xlabel("time since each run began (s)")
        ax_w.legend(loc="lower right")
        save(fig, out)
    return Picture(title, out, "Each run's speed estimate (solid) and setpoint (dashed) in its colour, its error "
                               f"in percent of the setpoint (blue: ± {band * 100:g} %, the settle band; clipped at "
                               f"± {4 * band * 100:g} %), and its duty; time counts from each run's own start.")
