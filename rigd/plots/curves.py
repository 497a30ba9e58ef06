"""Verticality and tip radius against speed: one point per hold segment of a run (the
twin's, and the measured line's where the run records one), over the twin's steady branch
(stable and unstable, folds) and, for the benchmark preset, Table A.1's points.

A hold's point is the mean over its last half (the first half is left to the line to
settle: the thesis waited 25 s at each speed; the hold's own settle time is in its stats),
as defined once in rigd.record.hold_curves. Its tip radius and verticality are run.json's
(the hold's `twin_*` and `measured_*` figures, worked out as it ended) where the hold has
them, so every table and picture shows the same numbers; else they are worked out here
from the recording, the same way (runs recorded before run.json had them)."""
from __future__ import annotations


from rigd.plots.run_data import RunData, Window
from rigd.record.hold_curves import settled_mean, settled_start

HOLD_FIGURES = ("twin_tip_radius_m", "twin_verticality_m", "measured_tip_radius_m", "measured_verticality_m")


def settled(w: Window) -> tuple[float, float]:
    """A hold's settled part: its last SETTLED_FRACTION."""
    return settled_start(w.t0, w.t1), w.t1


def recorded_mean(run: RunData, entity: str, t0: float, t1: float) -> float | None:
    """A scalar channel's settled mean over [t0, t1] from the recording (hold_curves' definition)."""
    s = run.series(entity)
    if s is None:
        return None
    keep = (s[0] >= t0) & (s[0] <= t1)
    return settled_mean(s[1][keep].tolist())


def hold_point(run: RunData, w: Window) -> dict:
    t0, _ = settled(w)
    speed = run.mean("/rig/speed_rad_s", t0, w.t1)
    true = run.mean("/rig/true_speed_rad_s", t0, w.t1)
    out = {"segment": w.segment, "setpoint_rad_s": w.setpoint_rad_s, "from_s": round(t0, 6), "to_s": round(w.t1, 6),
           "speed_rad_s": speed, "true_speed_rad_s": true}
    for who, root in (("twin", "/twin"), ("measured", "/rig/measured")):
        for q in ("tip_radius_m", "verticality_m"):
            key = f"{who}_{q}"
            out[key] = w.stats[key] if key in w.stats else recorded_mean(run, f"{root}/{q}", t0, w.t1)
    shape = w.stats.get("shape")
    if isinstance(shape, dict) and "role" not in shape and shape.get("quantity") in ("verticality", "tip_radius"):
        out[f"asked_{shape['quantity']}_m"] = shape["track_m"]      # a shape segment's hold: what it asked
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
                title: str = "", units=None) -> None:
    """Lengths and speeds shown in `units` (rigd.display_units.Units, default cm,rad/s)."""
    from rigd.display_units import Units
    from rigd.plots.style import COLORS, figure, plot_branch, save
    u = units or Units()
    k, kw = u.length_of(1.0), u.speed_of(1.0)
    with figure(2, size=(11, 4.2), title=title or "verticality and tip radius against speed") as (fig, (ax_h, ax_r)):
        for ax, q, name in ((ax_h, "verticality_m", "verticality"), (ax_r, "tip_radius_m", "tip radius")):
            if branch:
                plot_branch(ax, branch["points"], q, COLORS["branch"], "twin branch (dashed: unstable)", k, kw)
                for j, f in enumerate(branch.get("folds", [])):
                    ax.plot(f["omega_rad_s"] * kw, f[q] * k, "kx", ms=8, mew=1.5, label="fold" if j == 0 else None)
            for who, marker in (("twin", "o"), ("measured", "s")):
                pts = [p for p in points if p.get(f"{who}_{q}") is not None and p.get("speed_rad_s") is not None]
                if pts:
                    ax.plot([p["speed_rad_s"] * kw for p in pts], [p[f"{who}_{q}"] * k for p in pts], marker,
                            color=COLORS[who], ms=6, ls="none", label=f"{who}, per hold")
            asked = [p for p in points if p.get(f"asked_{q}") is not None and p.get("speed_rad_s") is not None]
            for j, p in enumerate(asked):        # asked against achieved: the star, joined to what the line did
                got = p.get(f"measured_{q}") if p.get(f"measured_{q}") is not None else p.get(f"twin_{q}")
                x = p["speed_rad_s"] * kw
                if got is not None:
                    ax.plot([x, x], [p[f"asked_{q}"] * k, got * k], "-", color="black", lw=0.8)
                ax.plot(x, p[f"asked_{q}"] * k, "*", color="black", ms=10, ls="none",
                        label="asked (shape segment)" if j == 0 else None)
            if q == "tip_radius_m":
                for col, marker, label in (("published_tip_radius_m", "D", "[RA77] published (Table A.1)"),
                                           ("adams_tip_radius_m", "^", "thesis ADAMS 5-link (Table A.1)")):
                    ref = [r for r in reference if r.get(col) is not None]
                    if ref:
                        ax.plot([r["omega_rad_s"] * kw for r in ref], [r[col] * k for r in ref], marker, mfc="none",
                                color=COLORS["published" if col.startswith("pub") else "adams"], ms=6,
                                ls="none", label=label)
            ax.set_xlabel(f"arm speed ({u.speed})")
            ax.set_ylabel(f"{name} ({u.length})")
            ax.legend()
        save(fig, path)
