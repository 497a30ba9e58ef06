"""A shape asked, the speed that gives it: the steady branch (rigd.twin.branch) inverted.

The branch from rest is traced once, through its folds, to a ceiling above the speed limit
(so a shape that needs more than the limit is named as such, not as unreachable). Every
place where the asked observable (verticality or tip radius) crosses the target along it is
a solution, solved exactly (the equilibrium at the crossing, by regula falsi along the
chord between two traced states) and classified by the eigenvalues there.

Branches: where the line has a jump, the part of the S-curve from rest to the upper fold is
the *wide* branch, the part past the lower fold the *narrow* one, between them the *middle*
(unstable) one; a line with no fold up to the ceiling has one branch, *single*. Between the
folds (the hysteresis band) the wide and the narrow whirl both exist at one speed, and which
one the line is on depends on where it came from: the path to each is planned here (past
the upper fold and back down for the narrow one, from below the lower fold for the wide one).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from rigd.config import TwinConfig
from rigd.twin.branch import BranchPoint, SteadySolver, fold_jumps, one_blas_thread, trace_branch
from rigd.twin.errors import SolverFailed
from rigd.twin.quantities import QUANTITIES, apart, asked_text

BRANCHES = ("auto", "wide", "narrow")
CEILING_FACTOR = 1.25         # the branch is traced to this times the speed limit
MAX_CEILING = 200.0           # rad/s
FOLD_MARGIN = 0.08            # past a fold by this fraction of its speed: the jump then takes ~2-3 s on the benchmark
FOLD_DWELL_S = 8.0            # and this long there (the jump 4.6 s after passing it 4 % past, 7 s at 2 %)
MIN_FOLD_MARGIN = 0.02        # a speed limit may cut the margin to this, no lower (the dwell grows as it shrinks)


class ShapeError(ValueError):
    """A shape that cannot be held: the message is one line naming the reachable range."""


@dataclass
class Waypoint:
    speed_rad_s: float
    dwell_s: float          # held there before going on (0: go straight on)
    why: str


@dataclass
class Solution:
    omega_rad_s: float
    tip_radius_m: float
    verticality_m: float
    branch: str             # wide | middle | narrow | single
    stable: bool
    growth_rate_1_s: float  # the leading eigenvalue's real part (> 0: unstable)
    in_band: bool           # inside the hysteresis band: another stable whirl at this speed
    # the steady whirls at this speed, by branch: their tip radius (which one a line is on)
    tip_radius_by_branch_m: dict = field(default_factory=dict)
    path: list[Waypoint] = field(default_factory=list)
    trace_index: int = -1   # the traced segment it lies on (from point i to i + 1)

    def value(self, quantity: str) -> float:
        return getattr(self, QUANTITIES[quantity])


@dataclass
class Fold:
    kind: str               # upper (the jump sweeping up) | lower (sweeping down)
    omega_rad_s: float
    tip_radius_m: float
    verticality_m: float


def _fmt(x: float) -> str:
    return f"{x:.3f}"


class BranchMap:
    """The traced branch of one configuration up to `ceiling_rad_s`, and its inversions."""

    @one_blas_thread()
    def __init__(self, cfg: TwinConfig, ceiling_rad_s: float):
        self.cfg, self.ceiling = cfg, float(ceiling_rad_s)
        self.solver = SteadySolver(cfg)
        self.raw: list[np.ndarray] = []
        try:
            self.points, _ = trace_branch(cfg, 0.0, self.ceiling, solver=self.solver, raw=self.raw,
                                          stability=False)
        except SolverFailed as exc:     # its --ds is not this command's: the ceiling is
            raise SolverFailed(f"{exc.where}, tracing the branch up to {self.ceiling:g} rad/s",
                               hint="a lower top speed stops the trace short of it: rigd twin invert "
                                    "--max-speed, or the rig's control.max_speed_rad_s for a shape segment") from None
        self.raw = self.raw[:len(self.points)]
        jumps = fold_jumps(self.points)
        self._fold_index = [j.index for j in jumps]
        self.folds = [Fold(j.kind, j.omega_rad_s, j.tip_radius_m, j.verticality_m) for j in jumps]
        self._stable: tuple[float, list[bool]] | None = None
        self._stable_k: dict[int, bool] = {}

    # ------------------------------------------------------------ branches
    @property
    def upper(self) -> Fold | None:
        return next((f for f in self.folds if f.kind == "upper"), None)

    @property
    def lower(self) -> Fold | None:
        up = self.upper
        return next((f for f in self.folds if f.kind == "lower" and up is not None), None)

    @property
    def band(self) -> tuple[float, float] | None:
        """The hysteresis band (lower fold, upper fold) in rad/s, or None (no jump)."""
        if self.upper is None or self.lower is None:
            return None
        return self.lower.omega_rad_s, self.upper.omega_rad_s

    def label(self, segment: int) -> str:
        """The branch of the traced segment from point `segment` to the next."""
        if not self.folds:
            return "single"
        piece = sum(1 for f in self._fold_index if f <= segment)
        return "wide" if piece == 0 else ("narrow" if piece == len(self.folds) else "middle")

    # ------------------------------------------------------------ exact points
    def _along(self, i: int, s: float) -> np.ndarray | None:
        """The equilibrium a fraction `s` along the chord from traced state i to i + 1
        (pseudo-arclength: well defined at a fold too)."""
        a, b = self.raw[i], self.raw[i + 1]
        chord = b - a
        tangent = chord / np.linalg.norm(chord)
        pred = a + s * chord
        y, _ = self.solver.correct(pred[:-1], pred[-1], tangent, pred)
        return y

    def _observe(self, y: np.ndarray):
        return self.solver.observe(y[:-1], y[-1])

    def _solve_crossing(self, i: int, key: str, target: float, tol: float = 1e-7) -> np.ndarray | None:
        """Regula falsi (Illinois) on the fraction along segment i for observable == target."""
        lo, hi = 0.0, 1.0
        f_lo = getattr(self.points[i], key) - target
        f_hi = getattr(self.points[i + 1], key) - target
        best, side = None, 0
        for _ in range(40):
            s = hi - f_hi * (hi - lo) / (f_hi - f_lo) if f_hi != f_lo else 0.5 * (lo + hi)
            y = self._along(i, s)
            if y is None:
                return best
            f = getattr(self._observe(y), key) - target
            best = y
            if abs(f) < tol:
                return y
            if (f < 0) == (f_lo < 0):
                lo, f_lo = s, f
                if side == -1:
                    f_hi *= 0.5
                side = -1
            else:
                hi, f_hi = s, f
                if side == 1:
                    f_lo *= 0.5
                side = 1
        return best

    def _solution(self, y: np.ndarray, branch: str, i: int = -1) -> Solution:
        obs = self._observe(y)
        lam = self.solver.leading_eigenvalue(y[:-1], y[-1])
        omega = float(y[-1])
        band = self.band
        return Solution(omega, float(obs.tip_radius_m), float(obs.verticality_m), branch, lam.real < 1e-6,
                        float(lam.real), band is not None and band[0] < omega < band[1],
                        self.tip_radius_by_branch(omega), trace_index=i)

    def _at_speed(self, omega: float) -> list[tuple[int, np.ndarray]]:
        """(segment, state) of each steady whirl at exactly `omega` on the traced branch."""
        out = []
        for i in range(len(self.points) - 1):
            a, b = self.raw[i][-1], self.raw[i + 1][-1]
            if (a - omega) * (b - omega) <= 0 and a != b:
                s = (omega - a) / (b - a)
                pred = self.raw[i] + s * (self.raw[i + 1] - self.raw[i])
                fixed = np.zeros(len(pred))
                fixed[-1] = 1.0
                y, _ = self.solver.correct(pred[:-1], omega, fixed, np.concatenate([pred[:-1], [omega]]))
                if y is not None and not any(j == i - 1 and np.allclose(y, z) for j, z in out):
                    out.append((i, y))
        return out

    @one_blas_thread()
    def tip_radius_by_branch(self, omega: float) -> dict:
        """The steady whirls at `omega` on the traced branch, by branch: their tip radius."""
        out = {}
        for i, y in self._at_speed(omega):
            out.setdefault(self.label(i), float(self._observe(y).tip_radius_m))
        return out

    @one_blas_thread()
    def invert(self, quantity: str, target: float) -> list[Solution]:
        """Every steady whirl on the branch (up to the ceiling) with `quantity` == target
        (a speed: every whirl at that speed), in order along the branch."""
        if quantity == "speed":
            return [self._solution(y, self.label(i), i) for i, y in self._at_speed(target)]
        key = QUANTITIES[quantity]
        out = []
        for i in range(len(self.points) - 1):
            f0 = getattr(self.points[i], key) - target
            f1 = getattr(self.points[i + 1], key) - target
            if f0 == 0 or f0 * f1 < 0:
                y = self.raw[i] if f0 == 0 else self._solve_crossing(i, key, target)
                if y is not None:
                    out.append(self._solution(y, self.label(i), i))
        return out

    # ------------------------------------------------------------ what can be reached
    @one_blas_thread()
    def stable_points(self, limit: float) -> list[bool]:
        """Stability at every traced point up to `limit` rad/s (False above it; computed once,
        when asked: the costly part)."""
        if self._stable is None or self._stable[0] != limit:
            self._stable = (limit, [y[-1] <= limit + 1e-9 and self.solver.growth_rate(y[:-1], y[-1]) < 1e-6
                                    for y in self.raw])
        return self._stable[1]

    def _stable_at(self, k: int) -> bool:
        if k not in self._stable_k:
            y = self.raw[k]
            self._stable_k[k] = self.solver.growth_rate(y[:-1], y[-1]) < 1e-6
        return self._stable_k[k]

    @one_blas_thread()
    def stretch(self, sol: Solution, quantity: str, limit: float) -> tuple[float, str, float, str]:
        """The speeds around `sol` over which `quantity` moves one way with speed on its branch,
        stable and within `limit`: (low, what ends it, high, what ends it). An end is the
        quantity's turning point (past it a correction's sign is wrong), a fold (the line would
        jump), the limit (solved there, not the last traced point), instability or rest. Only the
        points walked are checked for stability (the costly part)."""
        key, i, w = QUANTITIES[quantity], sol.trace_index, sol.omega_rad_s
        om = [p.omega_rad_s for p in self.points]
        val = [getattr(p, key) for p in self.points]
        if not 0 <= i < len(om) - 1:
            return w, "the solution", w, "the solution"
        sign = np.sign((val[i + 1] - val[i]) * (om[i + 1] - om[i]))

        def same_way(k: int) -> bool:          # segment k goes up in speed, the quantity the same way
            return om[k + 1] > om[k] and self.label(k) == sol.branch and \
                np.sign((val[k + 1] - val[k]) * (om[k + 1] - om[k])) == sign

        def why_not(k: int) -> str:
            return "fold" if om[k + 1] <= om[k] or self.label(k) != sol.branch else "turning point"
        hi, hi_is, k = None, None, i
        while hi is None:
            if om[k + 1] > limit:
                hi, hi_is = limit, "speed limit"
            elif not self._stable_at(k + 1):
                hi, hi_is = om[k] if k > i else w, "stability"
            elif k + 2 >= len(om) or not same_way(k + 1):
                hi, hi_is = om[k + 1], ("turning point" if k + 2 >= len(om) else why_not(k + 1))
            k += 1
        lo, lo_is, k = None, None, i
        while lo is None:
            if k == 0:
                lo, lo_is = 0.0, "rest"
            elif not self._stable_at(k):
                lo, lo_is = om[k + 1] if k < i else w, "stability"
            elif not same_way(k - 1):
                lo, lo_is = om[k], why_not(k - 1)
            k -= 1
        return min(lo, w), lo_is, max(hi, w), hi_is

    def reachable(self, quantity: str, limit: float, margin: float = FOLD_MARGIN
                  ) -> list[tuple[str, float, float, float, float]]:
        """(branch, lowest and highest value, lowest and highest speed) of each stretch of
        stable whirls that a schedule can reach from rest within `limit` rad/s, in order along
        the branch: at or below the limit (a stretch cut by it ends at the limit's own whirl,
        not the last traced point), and the narrow branch only where the path past the upper
        fold (by `margin`) is within the limit too."""
        key, stable = QUANTITIES.get(quantity, "omega_rad_s"), self.stable_points(limit)
        upper = self.upper
        narrow_ok = upper is None or fold_top(upper.omega_rad_s, limit, margin) <= limit + 1e-9
        runs: list[list] = []
        for i, p in enumerate(self.points):
            lab = self.label(max(i - 1, 0))                    # a fold point ends the piece before it
            if not (stable[i] and p.omega_rad_s <= limit + 1e-9) or (lab == "narrow" and not narrow_ok):
                continue
            v = getattr(p, key)
            if runs and runs[-1][0] == lab and runs[-1][5] == i - 1:
                r = runs[-1]
                r[1], r[2], r[3], r[4], r[5] = min(r[1], v), max(r[2], v), min(r[3], p.omega_rad_s), \
                    max(r[4], p.omega_rad_s), i
            else:
                runs.append([lab, v, v, p.omega_rad_s, p.omega_rad_s, i])
        for r in runs:                          # cut by the limit: its end is the whirl at the limit
            j = r[5] + 1
            if j < len(self.points) and self.points[j].omega_rad_s > limit and r[4] < limit:
                at = [s for s in self.invert("speed", limit) if s.branch == r[0] and s.stable]
                if at:
                    v = at[0].value(quantity) if quantity != "speed" else limit
                    r[1], r[2], r[4] = min(r[1], v), max(r[2], v), limit
        return [tuple(r[:5]) for r in runs if r[3] < r[4]]

    def reachable_text(self, quantity: str, limit: float, preset: str | None = None,
                       asked: float | None = None) -> str:
        """The reachable stretches in words; their ends with the digits that tell them from
        `asked` (a refused 0.55 m never reads as inside "0.550-1.473 m")."""
        def fmt(x: float) -> str:
            return _fmt(x) if asked is None else apart(x, asked)[0]
        parts = []
        for lab, lo, hi, w0, w1 in self.reachable(quantity, limit):
            name = "" if lab == "single" else f"{lab} branch "
            parts.append(f"{name}{w0:.3f}-{w1:.3f} rad/s" if quantity == "speed" else
                         f"{name}{fmt(lo)}-{fmt(hi)} m ({w0:.2f}-{w1:.2f} rad/s)")
        of = f" of {preset}" if preset else ""
        words = "stable whirls" if quantity == "speed" else f"{quantity.replace('_', ' ')}"
        up = self.upper
        note = ""
        if up is not None and fold_top(up.omega_rad_s, limit) > limit + 1e-9:
            note = (f" (the narrow branch needs the path past the upper fold to "
                    f"{fold_top(up.omega_rad_s, limit):.3f} rad/s)")
        return f"the reachable {words}{of} up to {limit:g} rad/s: " + (", ".join(parts) or "none (no stable whirl)") \
            + note


def _ceil3(x: float) -> str:
    """`x` rounded up at the third decimal: a limit that works."""
    import math
    return f"{math.ceil(x * 1000 - 1e-6) / 1000:.3f}"


def fold_top(upper: float, limit: float = float("inf"), margin: float = FOLD_MARGIN) -> float:
    """How far past the upper fold the narrow whirl's path goes: by `margin`, or to the speed
    limit where that is lower; never under MIN_FOLD_MARGIN past it (check_path then refuses).
    Rounded up at the third decimal so the path's top reads the same everywhere."""
    import math
    top = min(upper * (1 + margin), limit)
    top = max(top, upper * (1 + MIN_FOLD_MARGIN))
    return math.ceil(top * 1000 - 1e-6) / 1000


def fold_dwell(upper: float, top: float, margin: float = FOLD_MARGIN, dwell_s: float = FOLD_DWELL_S) -> float:
    """The dwell at `top`: FOLD_DWELL_S at the full margin, longer closer to the fold (the jump
    took 2-3 s at 8 %, 4.6 s at 4 %, 7 s at 2 %; this keeps ~2x of it)."""
    past = max(top / upper - 1, MIN_FOLD_MARGIN)
    return dwell_s * max(1.0, (margin / past) ** 0.5)


def plan_path(sol: Solution, bmap: BranchMap, start_rad_s: float = 0.0, margin: float = FOLD_MARGIN,
              dwell_s: float = FOLD_DWELL_S, limit: float = float("inf")) -> list[Waypoint]:
    """The speeds to go through from `start_rad_s` to the solution so that the line lands on
    its branch. Inside the band, or just outside it within `margin` of a fold (where the jump
    is too slow to count on during the hold: 7.16 against the upper fold's 7.131 did not
    jump), the narrow whirl past the upper fold by `margin` (to `limit` where that is lower,
    dwelling longer) and back down, unless it starts past that already; the wide one from
    below the lower fold by `margin`, unless it starts there. A start just past a fold is not
    counted as jumped (7.16, then narrow 7.0, stayed wide). Elsewhere the speed alone decides."""
    band = bmap.band
    target = Waypoint(sol.omega_rad_s, 0.0, "to the target")
    if band is None:
        return [target]
    lower, upper = band
    top, bottom = fold_top(upper, limit, margin), lower * (1 - margin)
    if sol.branch == "narrow" and sol.omega_rad_s < upper * (1 + margin):
        if start_rad_s >= top:
            return [target]
        dwell = fold_dwell(upper, top, margin, dwell_s)
        past = f"{100 * (top / upper - 1):.1f} % past it"
        short = "" if dwell == dwell_s else f" (only {past}, for the speed limit: dwell {dwell:.1f} s)" \
            if top <= limit + 1e-9 else f" ({past}, the least counted on: dwell {dwell:.1f} s)"
        return [Waypoint(top, dwell, f"past the upper fold ({upper:.3f} rad/s): the line jumps to the narrow whirl"
                                     f"{short}"),
                Waypoint(sol.omega_rad_s, 0.0, "back down to the target on the narrow branch")]
    if sol.branch == "wide" and sol.omega_rad_s > bottom and (sol.in_band or start_rad_s > bottom):
        if start_rad_s <= bottom:
            return [Waypoint(sol.omega_rad_s, 0.0, "up to the target from below the band, on the wide branch")]
        return [Waypoint(bottom, dwell_s, f"below the lower fold ({lower:.3f} rad/s): the line jumps to the wide whirl"),
                Waypoint(sol.omega_rad_s, 0.0, "up to the target from below, on the wide branch")]
    return [target]


def choose(solutions: list[Solution], branch: str, bmap: BranchMap, quantity: str, target: float,
           limit: float, preset: str | None = None, auto_words: str = 'branch = "auto"') -> Solution:
    """The solution a schedule holds: on the asked branch (auto: the stable one at the lowest
    speed), stable, within `limit`; ShapeError in one line naming the reachable range."""
    words = asked_text(quantity, target)
    if branch not in BRANCHES:
        raise ShapeError(f"branch {branch!r}: one of {', '.join(BRANCHES)}")
    if branch != "auto" and not bmap.folds:
        raise ShapeError(f"branch {branch!r}: this line has no jump up to {bmap.ceiling:g} rad/s (one steady whirl "
                         f"at each speed): use {auto_words}")
    on = [s for s in solutions if branch == "auto" or s.branch == branch]
    reach = _Lazy(lambda: bmap.reachable_text(quantity, limit, preset, target))     # the costly part: only to refuse
    if not on:
        where = "" if branch == "auto" else f" on the {branch} branch"
        raise ShapeError(f"{words}{where}: no steady whirl gives it; {reach}")
    stable = [s for s in on if s.stable]
    if not stable:
        s = on[0]
        raise ShapeError(f"{words}: the steady whirl that gives it ({s.omega_rad_s:.3f} rad/s, {s.branch} branch) is "
                         f"unstable (growth rate {s.growth_rate_1_s:+.3g} 1/s); {reach}")
    within = [s for s in stable if s.omega_rad_s <= limit + 1e-9]
    if not within:
        s = min(stable, key=lambda x: x.omega_rad_s)
        need, lim = apart(s.omega_rad_s, limit)
        raise ShapeError(f"{words}: needs {need} rad/s, above the speed limit {lim} rad/s "
                         f"(refused, not clipped); {reach}")
    return min(within, key=lambda x: x.omega_rad_s)


class _Lazy:
    def __init__(self, fn):
        self.fn = fn

    def __format__(self, spec: str) -> str:
        return format(self.fn(), spec)


def ceiling_for(limit: float) -> float:
    return min(MAX_CEILING, CEILING_FACTOR * limit)


def check_path(sol: Solution, limit: float, quantity: str, target: float, bmap: BranchMap | None = None,
               preset: str | None = None) -> None:
    """ShapeError where the path to `sol` goes above `limit`: naming the limit that would do
    and (with `bmap`) the reachable range within this one."""
    top = max(w.speed_rad_s for w in sol.path)
    if top > limit + 1e-9:
        via = next(w for w in sol.path if w.speed_rad_s == top)
        reach = f"; {bmap.reachable_text(quantity, limit, preset, target)}" if bmap is not None else ""
        hi, lim = apart(top, limit)
        raise ShapeError(f"{asked_text(quantity, target)} on the {sol.branch} branch at "
                         f"{sol.omega_rad_s:.3f} rad/s: the path goes to {hi} rad/s ({via.why}), above the "
                         f"speed limit {lim} rad/s (refused, not clipped; a limit >= {_ceil3(top)} rad/s would "
                         f"do){reach}")


def solution_dict(sol: Solution) -> dict:
    d = asdict(sol)
    d["path"] = [asdict(w) for w in sol.path]
    return d


def inversion_report(bmap: BranchMap, quantity: str, target: float, limit: float, preset: str | None) -> dict:
    """What `rigd twin invert` says: every solution with its stability and path from rest,
    the folds, and the reachable range (JSON-ready)."""
    sols = bmap.invert(quantity, target)
    for s in sols:
        s.path = plan_path(s, bmap, 0.0, limit=limit)
    return {"preset": preset, "quantity": quantity, "target_m": target, "speed_limit_rad_s": limit,
            "folds": [asdict(f) for f in bmap.folds], "band_rad_s": list(bmap.band) if bmap.band else None,
            "solutions": [solution_dict(s) | {"within_limit": s.omega_rad_s <= limit + 1e-9,
                                              "path_within_limit": max(w.speed_rad_s for w in s.path) <= limit + 1e-9}
                          for s in sols],
            "reachable": [dict(zip(("branch", "low_m", "high_m", "from_rad_s", "to_rad_s"), r))
                          for r in bmap.reachable(quantity, limit)]}


__all__ = ["BranchMap", "BranchPoint", "Solution", "Waypoint", "ShapeError", "choose", "plan_path", "check_path",
           "ceiling_for", "inversion_report", "QUANTITIES", "BRANCHES"]
