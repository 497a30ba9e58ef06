"""The twin against the 1977 experiment: Table A.1's speeds, [RA77]'s published tip radius,
the thesis's ADAMS column, and each preset's steady tip radius (solved directly), with
errors against the published values.

At and past 7.163 rad/s the experiment's line was on the narrow branch (its tip radius fell
from 21.6 to 10.3 in): there a model's narrow solution (smallest tip radius) is compared, and
a model that has none at that speed (its lower fold lies above it) is compared on its wide
one and marked so. Below, the branch connected to rest at its first crossing."""
from __future__ import annotations

import math
from dataclasses import dataclass

from rigd.twin.reference import INCH, TABLE_A1

PRESETS = ("russell-anderson-1977", "russell-anderson-1977-physical")
NARROW_FROM_RAD_S = 7.0
PRE_JUMP = (0.968, 1.936, 2.904, 3.872, 4.646, 5.808)


@dataclass
class Row:
    omega_rad_s: float
    published_m: float
    adams_m: float | None
    model_m: dict[str, float]             # preset -> tip radius
    wide_only: dict[str, bool]            # preset -> no narrow solution at this speed
    stable: dict[str, bool]               # preset -> that solution is stable (branch solver)


def model_points(preset: str, omegas: list[float]) -> list[tuple[float, bool, bool]]:
    from rigd.twin.branch import SteadySolver, refine_at, trace_branch
    from rigd.twin.presets import load_twin_config
    cfg = load_twin_config(preset)
    solver, raw = SteadySolver(cfg), []
    trace_branch(cfg, 0.0, 1.3 * max(omegas), solver=solver, raw=raw, stability=False)
    out = []
    wide_radius = 0.5 * max(r["published_tip_radius_m"] for r in TABLE_A1)
    for w in omegas:
        if w == 0:
            out.append((cfg.tow_radius, False, True))
            continue
        ys = refine_at(solver, raw, w, first_only=False)
        radii = [solver.observe(y[:-1], w).tip_radius_m for y in ys]
        k = min(range(len(ys)), key=radii.__getitem__) if w >= NARROW_FROM_RAD_S else 0
        stable = solver.growth_rate(ys[k][:-1], w) < 1e-6
        out.append((radii[k], w >= NARROW_FROM_RAD_S and radii[k] > wide_radius, stable))
    return out


def experiment_table(presets=PRESETS) -> list[Row]:
    omegas = [r["omega_rad_s"] for r in TABLE_A1]
    per = {p: model_points(p, omegas) for p in presets}
    return [Row(r["omega_rad_s"], r["published_tip_radius_m"], r["adams_tip_radius_m"],
                {p: per[p][i][0] for p in presets}, {p: per[p][i][1] for p in presets},
                {p: per[p][i][2] for p in presets})
            for i, r in enumerate(TABLE_A1)]


def rms_error(rows: list[Row], column, speeds=PRE_JUMP) -> float:
    """RMS of (column - published) over the rows at `speeds`; column(row) -> m or None."""
    errs = [column(r) - r.published_m for r in rows
            if any(abs(r.omega_rad_s - w) < 1e-9 for w in speeds) and column(r) is not None]
    return math.sqrt(sum(e * e for e in errs) / len(errs))


def markdown(rows: list[Row], presets=PRESETS) -> str:
    head = "| Ω (rad/s) | [RA77] published (in) | ADAMS (in) | " + " | ".join(f"`{p}` (in)" for p in presets) + " |"
    lines = [head, "|" + "---|" * (3 + len(presets))]
    for r in rows:
        cells = [f"{r.omega_rad_s:g}", f"{r.published_m / INCH:.2f}",
                 "—" if r.adams_m is None else f"{r.adams_m / INCH:.2f} ({(r.adams_m - r.published_m) / INCH:+.2f})"]
        for p in presets:
            v = r.model_m[p]
            cells.append(f"{v / INCH:.2f} ({(v - r.published_m) / INCH:+.2f})" + (" wide" if r.wide_only[p] else "")
                         + ("" if r.stable[p] else " unstable"))
        lines.append("| " + " | ".join(cells) + " |")
    rms = [f"ADAMS {rms_error(rows, lambda r: r.adams_m) / INCH:.2f} in"] + \
          [f"`{p}` {rms_error(rows, lambda r, p=p: r.model_m[p]) / INCH:.2f} in" for p in presets]
    lines.append("")
    lines.append("RMS error against the published values over the six pre-jump speeds: " + ", ".join(rms) + ". "
                 "(+/-: model minus published; wide: the model has no narrow solution there; unstable: "
                 "the branch solver finds that steady whirl unstable)")
    return "\n".join(lines)
