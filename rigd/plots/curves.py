"""Verticality and tip radius against speed: one point per hold segment of a run (the
twin's, and the measured line's where the run records one), over the twin's steady branch
(stable and unstable, folds) and, for the benchmark preset, Table A.1's points.

A hold's point is the mean over its last half (the first half is left to the line to
settle: the thesis waited 25 s at each speed; the hold's own settle time is in its stats)."""
from __future__ import annotations


from rigd.plots.run_data import RunData, Window
from rigd.schedule.events import SETTLED_FRACTION


def settled(w: Window) -> tuple[float, float]:
    """A hold's settled part: its last SETTLED_FRACTION."""
    return w.t1 - SETTLED_FRACTION * (w.t1 - w.t0), w.t1


def hold_point(run: RunData, w: Window) -> dict:
    t0, _ = settled(w)
    speed = run.mean("/rig/speed_rad_s", t0, w.t1)
    true = run.mean("/rig/true_speed_rad_s", t0, w.t1)
    out = {"segment": w.segment, "setpoint_rad_s": w.setpoint_rad_s, "from_s": round(t0, 6), "to_s": round(w.t1, 6),
           "speed_rad_s": speed, "true_speed_rad_s": true}
    for who, root in (("twin", "/twin"), ("measured", "/rig/measured")):
        for q in ("tip_radius_m", "verticality_m"):
            out[f"{who}_{q}"] = run.mean(f"{root}/{q}", t0, w.t1)
    return out


def hold_points(run: RunData) -> list[dict]:
    """A point per hold that ran to its end (a hold cut short never settled)."""
    return [hold_point(run, w) for w in run.holds() if not w.cut]


def branch_for(cfg, points: list[dict], reference: list[dict]) -> dict:
    """The twin's branch over what the curves show: from rest to 1.1x the fastest hold or
    reference point."""
    top = max([p["speed_rad_s"] or 0.0 for p in points] + [r["omega_rad_s"] for r in reference] + [1.0])
    return twin_branch(cfg, 1.1 * top)


def twin_branch(cfg, omega_stop: float) -> dict:
    """The steady branch from rest to `omega_stop` (its points and folds), as JSON-able dicts."""
    from rigd.twin.branch import trace_branch
    points, folds = trace_branch(cfg, 0.0, omega_stop)
    return {"points": [{"omega_rad_s": p.omega_rad_s, "tip_radius_m": p.tip_radius_m,
                        "verticality_m": p.verticality_m, "stable": p.stable,
                        "max_growth_rate": p.max_growth_rate} for p in points], "folds": folds}


def plot_curves(points: list[dict], path, branch: dict | None = None, reference: list[dict] = (),
                title: str = "") -> None:
    from rigd.plots.style import COLORS, figure, plot_branch, save
    with figure(2, size=(11, 4.2), title=title or "verticality and tip radius against speed") as (fig, (ax_h, ax_r)):
        for ax, q, name in ((ax_h, "verticality_m", "verticality (m)"), (ax_r, "tip_radius_m", "tip radius (m)")):
            if branch:
                plot_branch(ax, branch["points"], q, COLORS["branch"], "twin branch (dashed: unstable)")
                for k, f in enumerate(branch.get("folds", [])):
                    ax.plot(f["omega_rad_s"], f[q], "kx", ms=8, mew=1.5, label="fold" if k == 0 else None)
            for who, marker in (("twin", "o"), ("measured", "s")):
                pts = [p for p in points if p.get(f"{who}_{q}") is not None and p.get("speed_rad_s") is not None]
                if pts:
                    ax.plot([p["speed_rad_s"] for p in pts], [p[f"{who}_{q}"] for p in pts], marker,
                            color=COLORS[who], ms=6, ls="none", label=f"{who}, per hold")
            if q == "tip_radius_m":
                for col, marker, label in (("published_tip_radius_m", "D", "[RA77] published (Table A.1)"),
                                           ("adams_tip_radius_m", "^", "thesis ADAMS 5-link (Table A.1)")):
                    ref = [r for r in reference if r.get(col) is not None]
                    if ref:
                        ax.plot([r["omega_rad_s"] for r in ref], [r[col] for r in ref], marker, mfc="none",
                                color=COLORS["published" if col.startswith("pub") else "adams"], ms=6,
                                ls="none", label=label)
            ax.set_xlabel("arm speed (rad/s)")
            ax.set_ylabel(name)
            ax.legend()
        save(fig, path)
