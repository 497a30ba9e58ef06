"""The one matplotlib style of rigd's pictures (Agg: no display needed), and drawing helpers
shared by them: a branch with its stable part solid and its unstable part dashed."""
from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

# one colour per kind of thing, the same in every picture
COLORS = {"twin": "#1f5fbf", "measured": "#d9480f", "branch": "#333333", "adams": "#2b8a3e",
          "published": "#862e9c", "node": "#e6a700", "setpoint": "#555555", "band": "#cfe3ff"}
RC = {"figure.dpi": 110, "savefig.dpi": 110, "font.size": 9, "axes.titlesize": 10,
      "axes.grid": True, "grid.alpha": 0.3, "axes.spines.top": False, "axes.spines.right": False,
      "legend.fontsize": 8, "legend.frameon": False, "lines.linewidth": 1.4}


def pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


@contextmanager
def figure(ncols: int = 1, nrows: int = 1, size=(6.0, 4.0), title: str | None = None):
    """A figure in the house style; yields (fig, axes) and closes it afterwards."""
    plt = pyplot()
    with plt.rc_context(RC):
        fig, axes = plt.subplots(nrows, ncols, figsize=size, squeeze=False)
        try:
            if title:
                fig.suptitle(title)
            yield fig, axes.ravel()
        finally:
            plt.close(fig)


def save(fig, path: str | Path) -> Path:
    fig.tight_layout()
    fig.savefig(path)
    return Path(path)


def plot_branch(ax, points, field: str, color: str, label: str | None, scale: float = 1.0,
                xscale: float = 1.0) -> None:
    """A traced branch (dicts or BranchPoints with omega_rad_s, `field`, stable): stable runs
    solid, unstable runs dashed (stability not computed, a NaN growth rate: solid), one
    colour, one legend entry. Each run shares its first point with the previous one."""
    def get(p, k):
        return p[k] if isinstance(p, dict) else getattr(p, k)

    def is_stable(p) -> bool:
        growth = p.get("max_growth_rate") if isinstance(p, dict) else getattr(p, "max_growth_rate", None)
        return (growth is not None and growth != growth) or bool(get(p, "stable"))   # NaN: unknown
    runs, cur, cur_stable = [], [], None
    for p in points:
        stable = is_stable(p)
        if cur_stable is not None and stable != cur_stable:
            runs.append((cur_stable, cur + [p]))
            cur = []
        cur.append(p)
        cur_stable = stable
    if cur:
        runs.append((cur_stable, cur))
    for stable, run in runs:
        ax.plot([get(p, "omega_rad_s") * xscale for p in run], [get(p, field) * scale for p in run],
                "-" if stable else "--", color=color, label=label, lw=1.2)
        label = None
