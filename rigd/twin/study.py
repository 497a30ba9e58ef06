"""The bushing (joint stiffness) study of the thesis (Kolla, section 4.2.1), done with the
steady-whirl branch solver: for each joint stiffness (N m/rad, the same at every joint) the
S-curve is traced with `trace_branch` and its folds are reported, or "no fold" where the
branch is monotonic (the jump has vanished) over the speeds traced.

The speed range is found per value: the branch is traced to `omega_stop` and, while it shows
fewer than two folds, again to twice that speed (up to `omega_max`), with the continuation's
largest step growing in proportion (the S-curve widens with the speed at which it sits).
The folds' speeds are refined by a parabola through the three branch points around each
extremum of the speed along the branch, so they do not depend on the step.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from rigd.config import ConfigError, TwinConfig, apply_override, validate

# The thesis's bushing series 1..5: 1e-7 .. 1e-3 N mm/deg, in N m/rad.
N_MM_PER_DEG = 1e-3 * 180.0 / np.pi
THESIS_SERIES = tuple(10.0 ** e * N_MM_PER_DEG for e in range(-7, -2))
THESIS_RANGE = (THESIS_SERIES[0], THESIS_SERIES[-1])
THESIS_SWEEP_TOP = 25.3            # rad/s, the highest speed the thesis's ADAMS sweep reached


@dataclass
class Fold:
    omega_rad_s: float
    tip_radius_m: float


@dataclass
class StiffnessPoint:
    stiffness: float                     # N m/rad, every joint
    upper: Fold | None                   # where the wide branch ends (the jump down, sweeping up)
    lower: Fold | None                   # where the narrow branch ends (the jump up, sweeping down)
    folds: int                           # how many folds the traced branch has
    omega_stop: float                    # rad/s, the branch was traced from rest to here
    middle_unstable: bool | None         # every point strictly between the folds unstable (None: not checked)
    note: str | None = None              # why the range traced is shorter than asked, if it is
    points: list = field(default_factory=list, repr=False)   # BranchPoints, when asked for

    @property
    def jump(self) -> bool:
        return self.upper is not None

    def summary(self) -> dict:
        return {"stiffness_Nm_per_rad": self.stiffness, "jump": self.jump,
                "upper_fold": asdict(self.upper) if self.upper else None,
                "lower_fold": asdict(self.lower) if self.lower else None,
                "folds": self.folds, "omega_stop_rad_s": self.omega_stop,
                "middle_unstable": self.middle_unstable, "note": self.note}


def _refine(points, ys, i: int) -> Fold:
    """Extremum of omega(s) by a parabola through points i-1, i, i+1 (s: arclength of the
    solver's states); tip radius from the same parabola in s."""
    if i <= 0 or i >= len(points) - 1:
        return Fold(points[i].omega_rad_s, points[i].tip_radius_m)
    s = np.array([0.0, np.linalg.norm(ys[i] - ys[i - 1]),
                  np.linalg.norm(ys[i] - ys[i - 1]) + np.linalg.norm(ys[i + 1] - ys[i])])
    w = np.array([points[j].omega_rad_s for j in (i - 1, i, i + 1)])
    r = np.array([points[j].tip_radius_m for j in (i - 1, i, i + 1)])
    a, b, _ = np.polyfit(s, w, 2)
    if a == 0:
        return Fold(float(w[1]), float(r[1]))
    s_f = float(np.clip(-b / (2 * a), s[0], s[2]))
    return Fold(float(np.polyval(np.polyfit(s, w, 2), s_f)), float(np.polyval(np.polyfit(s, r, 2), s_f)))


def fold_speeds(cfg: TwinConfig, stiffness: float, omega_stop: float = 15.0, omega_max: float = 500.0,
                ds: float = 0.12, stability: bool = True, keep_points: bool = False) -> StiffnessPoint:
    """The branch of `cfg` with every joint's stiffness set to `stiffness` (N m/rad)."""
    from rigd.twin.branch import trace_branch
    data = apply_override(cfg.model_dump(), f"joint.stiffness={float(stiffness)!r}")
    c = validate(data, f"--stiffness {stiffness}", TwinConfig)
    stop = float(omega_stop)
    points = None
    note = None
    while True:
        step = ds * max(1.0, stop / omega_stop)
        ys_try: list = []
        try:
            points_try, folds = trace_branch(c, 0.0, stop, ds=step, raw=ys_try, stability=stability)
        except RuntimeError as exc:
            # the corrector's absolute tolerance stops converging at several hundred rad/s
            # (residuals grow as omega^2): keep the last range that worked, and say so
            if points is None:
                raise ConfigError(f"--stiffness {stiffness:g}: {exc}") from None
            note = f"tracing to {stop:g} rad/s failed ({exc})"
            break
        points, ys = points_try, ys_try
        if len(folds) >= 2 or stop >= omega_max:
            break
        stop = min(2 * stop, omega_max)
    om = [p.omega_rad_s for p in points]
    idx = [i for i in range(1, len(points) - 1)
           if (om[i] - om[i - 1]) * (om[i + 1] - om[i]) < 0]         # omega turns back: a fold
    upper = lower = None
    middle = None
    if len(idx) >= 2:
        upper, lower = _refine(points, ys, idx[0]), _refine(points, ys, idx[1])
        if stability:
            inner = points[idx[0] + 1:idx[1]]
            middle = bool(inner) and all(not p.stable for p in inner)
    elif len(idx) == 1:                 # one fold in range: report it, the other lies beyond
        upper = _refine(points, ys, idx[0])
    return StiffnessPoint(float(stiffness), upper, lower, len(idx), float(points[-1].omega_rad_s), middle,
                          note, points if keep_points else [])


def stiffness_study(cfg: TwinConfig, stiffness: list[float], keep_points: bool = False, **kw) -> list[StiffnessPoint]:
    """fold_speeds for each stiffness value, in the order given (one process: the branches
    are fast, and the machine is shared)."""
    bad = [k for k in stiffness if not np.isfinite(k) or k < 0]
    if bad or not stiffness:
        raise ConfigError(f"--stiffness: need finite values >= 0 (N m/rad), got {bad or 'none'}")
    return [fold_speeds(cfg, k, keep_points=keep_points, **kw) for k in stiffness]


def write_png(results: list[StiffnessPoint], path, title: str = "", overlay: list[float] | None = None) -> None:
    """Fold speeds against stiffness (log axis; the thesis's series shaded; zero stiffness as
    dashed lines) and, where the results carry their points, the branches overlaid (tip
    radius against speed; stable solid, unstable dashed): all of them, or those whose
    stiffness is in `overlay`."""
    from rigd.plots.style import plot_branch, pyplot
    plt = pyplot()
    overlay = [r for r in results if r.points and (overlay is None or
                                                   any(np.isclose(r.stiffness, k, rtol=1e-9, atol=0) for k in overlay))]
    fig, axes = plt.subplots(1, 2 if overlay else 1, figsize=(12 if overlay else 6.5, 4.6), squeeze=False)
    ax = axes[0, 0]
    ax.axvspan(*THESIS_RANGE, color="0.9", label="thesis's series 1-5")
    ax.axhline(THESIS_SWEEP_TOP, color="0.5", lw=0.8, ls=":", label="top speed of the thesis's sweep")
    pos = sorted((r for r in results if r.stiffness > 0), key=lambda r: r.stiffness)
    for attr, colour, label in (("upper", "C3", "upper fold (jump down)"), ("lower", "C0", "lower fold (jump up)")):
        xs = [r.stiffness for r in pos if getattr(r, attr)]
        ys = [getattr(r, attr).omega_rad_s for r in pos if getattr(r, attr)]
        ax.plot(xs, ys, "o-", color=colour, ms=4, label=label)
        for r in results:
            if r.stiffness == 0 and getattr(r, attr):
                ax.axhline(getattr(r, attr).omega_rad_s, color=colour, lw=0.8, ls="--")
    gone = [r for r in pos if not r.jump]
    if gone:
        ax.plot([r.stiffness for r in gone], [r.omega_stop for r in gone], "kx", label="no fold up to here")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("joint stiffness (N m/rad, every joint)")
    ax.set_ylabel("arm speed at the fold (rad/s)")
    if any(r.stiffness == 0 for r in results):
        ax.plot([], [], "k--", lw=0.8, label="zero stiffness (either fold)")
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_axisbelow(True)
    if overlay:
        ax2 = axes[0, 1]
        for n, r in enumerate(overlay):
            colour = f"C{n % 10}"
            plot_branch(ax2, r.points, "tip_radius_m", colour, f"{r.stiffness:.3g} N m/rad")
        ax2.set_xscale("log")
        ax2.set_xlabel("arm speed (rad/s)")
        ax2.set_ylabel("tip radius (m)")
        ax2.set_title("steady branches (dashed: unstable)", fontsize=10)
        ax2.legend(fontsize=7, loc="upper left" if len(overlay) < 8 else "best", ncol=1 if len(overlay) < 8 else 2)
        ax2.grid(True, which="both", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
