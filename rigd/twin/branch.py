"""Steady whirl solved directly: an equilibrium in the frame turning with the arm, traced
over the arm speed by pseudo-arclength continuation (through the folds, so the unstable
middle branch of the S-curve is found too), each point classified by the eigenvalues of the
linearized dynamics.

Equilibrium: with the arm at constant speed and the tether at rest relative to it, the
tether's generalized force vanishes: qfrc_smooth (gravity, centrifugal and Coriolis bias,
bushings, and the drag the compiled callback applies) is zero on the tether's dofs. Unknowns
are the tether's joint coordinates, as a tangent-space offset from a base configuration
(mj_integratePos), so ball joints work like hinges.

The solver uses two hinges per joint (joint.kind = hinge2): a ball joint's spin about a link
is a neutral mode (zero eigenvalue) that would make every point look marginal; it has no
effect on the shape (checked against ball joints in the time domain, tests).
"""
from __future__ import annotations

import ctypes
import glob
import os
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from rigd.config import ConfigError, TwinConfig
from rigd.twin.engine import Twin
from rigd.twin.errors import SolverFailed


@dataclass
class BranchPoint:
    omega_rad_s: float
    tip_radius_m: float
    verticality_m: float
    stable: bool
    max_growth_rate: float       # largest real part of the eigenvalues, 1/s


@lru_cache(maxsize=1)
def _openblas_threads():
    """(get, set) of the thread count of numpy's bundled OpenBLAS, or None (another BLAS)."""
    here = os.path.dirname(np.__file__)
    for path in glob.glob(os.path.join(here, "..", "numpy.libs", "*openblas*")) + \
            glob.glob(os.path.join(here, ".dylibs", "*openblas*")):
        try:
            lib = ctypes.CDLL(path)           # the copy numpy already loaded
        except OSError:
            continue
        for suffix in ("64_", "_64_", ""):
            get = getattr(lib, f"scipy_openblas_get_num_threads{suffix}", None)
            put = getattr(lib, f"scipy_openblas_set_num_threads{suffix}", None)
            if get and put:
                get.restype, put.argtypes = ctypes.c_int, [ctypes.c_int]
                return get, put
    return None


@contextmanager
def one_blas_thread():
    """Dense algebra on one thread while tracing. The matrices are small (59 and 116 square);
    spread over all cores of a busy machine, OpenBLAS ran a 116x116 eigenproblem in 1.1 s
    against 16 ms on one thread, and that was most of a branch's time."""
    fns = _openblas_threads()
    if fns is None:
        yield
        return
    get, put = fns
    before = get()
    put(1)
    try:
        yield
    finally:
        put(before)


def check_steady(cfg: TwinConfig) -> None:
    """A steady whirl (an equilibrium in the arm's frame) exists for this configuration."""
    if any(cfg.environment.wind[:2]):
        # in the arm's frame a horizontal wind turns once a revolution: no equilibrium there
        raise ConfigError(f"environment.wind={cfg.environment.wind}: a steady whirl exists only without a "
                          "horizontal wind (use `rigd twin steady` or `rigd twin run` to integrate one)")


class SteadySolver:
    def __init__(self, cfg: TwinConfig):
        check_steady(cfg)
        cfg = cfg.model_copy(deep=True)
        cfg.joint.kind = "hinge2"
        cfg.drag.fade_in = 0.0
        self.twin = Twin(cfg)
        self.m, self.d = self.twin.model, self.twin.data
        self.tdofs = np.arange(1, self.m.nv)
        self.n = len(self.tdofs)
        self.base = self.d.qpos.copy()
        link_weight = cfg.link_mass * cfg.environment.gravity * cfg.link_length
        self.scale = 1.0 / max(link_weight, 1e-12)          # residuals in units of a link's weight moment

    def _set(self, x: np.ndarray, omega: float, v: np.ndarray | None = None, forces_only: bool = False) -> None:
        """The state (x, omega[, v]) computed through. `forces_only`: just what qfrc_smooth
        needs (kinematics, velocities, passive forces with the drag, bias, and the drag's
        mapping to the joints), without the mass matrix and its factorization, which are
        over half of mj_forward for a 29-link line and which a residual never reads: the
        same qfrc_smooth to the bit (tests), in about half the time."""
        m, d = self.m, self.d
        if m.nq == m.nv:                 # hinges only: the tangent offset is the coordinate offset
            qpos = self.base.copy()
            qpos[1:] += x
        else:
            dq = np.zeros(m.nv)
            dq[self.tdofs] = x
            qpos = self.base.copy()
            mujoco.mj_integratePos(m, qpos, dq, 1.0)
        d.qpos[:] = qpos
        d.qvel[:] = 0.0
        d.qvel[0] = omega
        if v is not None:
            d.qvel[self.tdofs] = v
        d.qfrc_applied[:] = 0.0
        d.time = 0.0
        if forces_only:
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_fwdVelocity(m, d)
            # forms qfrc_smooth (and a qacc from the last factorization, which nothing reads)
            mujoco.mj_fwdAcceleration(m, d)
        else:
            mujoco.mj_forward(m, d)

    def residual(self, x: np.ndarray, omega: float) -> np.ndarray:
        self._set(x, omega, forces_only=True)
        return self.d.qfrc_smooth[1:] * self.scale       # the tether's dofs follow the arm's

    def jacobian(self, x: np.ndarray, omega: float, h: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
        r0 = self.residual(x, omega)
        jx = np.empty((self.n, self.n))
        for i in range(self.n):
            xp = x.copy()
            xp[i] += h
            jx[:, i] = (self.residual(xp, omega) - r0) / h
        jw = (self.residual(x, omega + h) - r0) / h
        return r0, jx, jw

    def growth_rate(self, x: np.ndarray, omega: float, h: float = 1e-7) -> float:
        """Largest real part of the eigenvalues of the tether's linearized dynamics."""
        return float(self.leading_eigenvalue(x, omega, h).real)

    def leading_eigenvalue(self, x: np.ndarray, omega: float, h: float = 1e-7) -> complex:
        """The eigenvalue of largest real part of the tether's linearized dynamics
        M q'' = f(q, q') (its imaginary part: the mode's angular frequency in the arm's frame).
        At an equilibrium f = 0, so d(M^-1 f) = M^-1 df: the stiffness is the residual's own
        Jacobian, the damping its derivative in the velocities (the position stage is reused
        for those), and M is factored once."""
        m, d, n, t = self.m, self.d, self.n, self.tdofs
        _, jx, _ = self.jacobian(x, omega, h)
        self._set(x, omega)
        f0 = d.qfrc_smooth[t].copy()
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        jv = np.empty((n, n))
        for i in range(n):
            d.qvel[t] = 0.0
            d.qvel[t[i]] = h
            mujoco.mj_forwardSkip(m, d, mujoco.mjtStage.mjSTAGE_POS, 0)
            jv[:, i] = (d.qfrc_smooth[t] - f0) / h
        d.qvel[t] = 0.0
        mk = np.linalg.solve(full[np.ix_(t, t)], np.hstack([jx / self.scale, jv]))
        a = np.block([[np.zeros((n, n)), np.eye(n)], [mk[:, :n], mk[:, n:]]])
        eig = np.linalg.eigvals(a)
        return complex(eig[np.argmax(eig.real)])

    def observe(self, x: np.ndarray, omega: float):
        self._set(x, omega)
        return self.twin.observe()

    def correct(self, x, omega, tangent, y_pred, tol=1e-10, max_iter=40, jac=None, info=None):
        """Newton on [residual; tangent . (y - y_pred)] = 0. The Jacobian of the residual
        (finite differences: n + 1 residuals, the costly part) is reused while the residual
        keeps shrinking fast (a chord iteration, ~0.05 per step here; at most 3 Jacobians).
        `jac`, if given, is one to start with. `info`, if given, receives "jac" (the Jacobian
        last used) and "fresh" (how many were computed)."""
        y = y_pred.copy()
        fresh = 0
        last = np.inf
        for it in range(max_iter):
            if jac is None:
                if fresh == 3:
                    break
                r, jx, jw = self.jacobian(y[:-1], y[-1])
                jac = np.hstack([jx, jw[:, None]])
                fresh += 1
                last = np.inf
            else:
                r = self.residual(y[:-1], y[-1])
            size = np.max(np.abs(r))
            if info is not None:
                info.update(jac=jac, fresh=fresh)
            if size < tol:
                return y, it
            if not np.isfinite(size) or size > 4 * last:      # diverging
                return None, it
            refresh = size > 0.5 * last       # converging slowly: a fresh Jacobian next time
            last = size
            f = np.concatenate([r, [tangent @ (y - y_pred)]])
            try:
                y = y - np.linalg.solve(np.vstack([jac, tangent[None, :]]), f)
            except np.linalg.LinAlgError:
                return None, it
            if refresh:
                jac = None
        return None, max_iter


MAX_POINTS = 2000          # a trace's points at most (the CLI says so when a trace ends on it)


@one_blas_thread()
def trace_branch(cfg: TwinConfig, omega_start: float, omega_stop: float, ds: float = 0.12,
                 max_points: int | None = None, solver: "SteadySolver | None" = None, raw: list | None = None,
                 stability: bool = True) -> tuple[list[BranchPoint], list[dict]]:
    """The steady branch from omega_start (0: hanging at rest) to omega_stop, its last point
    exactly at omega_stop (unless `max_points`, default MAX_POINTS, ran out first). `raw`, if
    given, receives the solver's (x, omega) states in order (for refine_at)."""
    max_points = max_points or MAX_POINTS
    s = solver or SteadySolver(cfg)
    n = s.n
    x = np.zeros(n)
    omega = float(omega_start)
    if omega > 0:                       # start on the branch connected to rest
        x = _walk_up_from_rest(s, omega)
    y = np.concatenate([x, [omega]])
    tangent = np.zeros(n + 1)
    tangent[-1] = 1.0
    ys, tangents = [y], [tangent]
    step = ds
    while len(ys) < max_points and y[-1] < omega_stop:
        for _ in range(20):
            y_pred = y + step * tangent
            info: dict = {}
            y_new, iters = s.correct(y[:-1], y[-1], tangent, y_pred, info=info)
            if y_new is not None and np.linalg.norm(y_new - y) > 1e-9:
                break
            step *= 0.5
        else:
            raise SolverFailed(f"continuation stalled near {y[-1]:.3f} rad/s", hint="try a smaller --ds")
        t_new = y_new - y
        t_new /= np.linalg.norm(t_new)
        if y[-1] < omega_stop < y_new[-1]:
            # the step overshot the end: without this the branch ended at the last point below
            # it (24.926 of 25 asked), the overshooting one being cut off
            end = _correct_at(s, y, y_new, omega_stop)
            if end is not None:
                y_new = end
        y, tangent = y_new, t_new
        ys.append(y)
        tangents.append(tangent)
        # grow the step while one Jacobian carries the corrector through
        step = min(ds, step * (1.3 if info["fresh"] <= 1 and iters <= 10 else 1.0))
    if raw is not None:
        raw.extend(ys)
    out = []
    for y in ys:
        obs = s.observe(y[:-1], y[-1])
        g = s.growth_rate(y[:-1], y[-1]) if stability else float("nan")
        out.append(BranchPoint(float(y[-1]), obs.tip_radius_m, obs.verticality_m, g < 1e-6, g))
    folds = []
    for i in range(1, len(tangents) - 1):
        if tangents[i][-1] * tangents[i + 1][-1] < 0:          # d omega / ds changes sign
            folds.append({"omega_rad_s": out[i].omega_rad_s, "tip_radius_m": out[i].tip_radius_m,
                          "verticality_m": out[i].verticality_m})
    return [p for p in out if p.omega_rad_s <= omega_stop + 1e-9], folds


START_STEPS = 29          # the walk from rest to a trace's start speed, in even steps...
START_STEP_MIN = 1e-3     # ...halved where the corrector fails, down to this (rad/s)


def _walk_up_from_rest(s: "SteadySolver", omega: float) -> np.ndarray:
    """The equilibrium at `omega` on the branch connected to rest, by natural continuation in
    speed from rest: 29 even steps, as ever; where one fails (the rig's line from 13 rad/s
    up needs steps under about 0.45 rad/s near 11), again from rest in steps of at most
    0.25 rad/s, each halved where the corrector fails."""
    tangent = np.zeros(s.n + 1)
    tangent[-1] = 1.0
    x = np.zeros(s.n)
    for w in np.linspace(0.0, omega, START_STEPS + 1)[1:]:
        y, _ = s.correct(x, w, tangent, np.concatenate([x, [w]]))
        if y is None:
            break
        x = y[:-1]
    else:
        return x
    x, w, step = np.zeros(s.n), 0.0, min(0.25, omega)
    while w < omega:
        target = min(omega, w + step)
        y, _ = s.correct(x, target, tangent, np.concatenate([x, [target]]))
        if y is None:
            step /= 2
            if step < START_STEP_MIN:
                raise SolverFailed(f"no steady whirl found near {target:.3f} rad/s")
            continue
        x, w, step = y[:-1], target, min(0.25, 1.5 * step)
    return x


@one_blas_thread()
def refine_at(solver: SteadySolver, ys: list, omega: float, first_only: bool = True) -> list[np.ndarray]:
    """Exact equilibria at `omega` on the traced branch: one per crossing of omega along it
    (the first is the one reached by sweeping up from rest)."""
    found = []
    for a, b in zip(ys, ys[1:]):
        if (a[-1] - omega) * (b[-1] - omega) <= 0 and a[-1] != b[-1]:
            y = _correct_at(solver, a, b, omega)
            if y is not None:
                found.append(y)
                if first_only:
                    break
    return found


def _correct_at(solver: SteadySolver, a: np.ndarray, b: np.ndarray, omega: float) -> np.ndarray | None:
    """The equilibrium at exactly `omega` between the branch's states a and b (whose speeds
    straddle it), or None if the corrector does not converge."""
    f = (omega - a[-1]) / (b[-1] - a[-1])
    guess = a + f * (b - a)
    tangent = np.zeros(len(guess))
    tangent[-1] = 1.0                      # hold omega fixed
    y, _ = solver.correct(guess[:-1], omega, tangent, np.concatenate([guess[:-1], [omega]]))
    return y


@dataclass
class FoldJump:
    """A fold of a traced branch, and where the whirl goes from it."""
    index: int                   # of the point in the branch's list
    kind: str                    # "upper": speed peaks there (the jump sweeping up); "lower": a speed minimum
    omega_rad_s: float
    tip_radius_m: float
    verticality_m: float
    to_tip_radius_m: float | None    # the stable branch it jumps to at the same speed (None: not traced)


def _get(p, k):
    return p[k] if isinstance(p, dict) else getattr(p, k)


def fold_jumps(points) -> list[FoldJump]:
    """The folds of a traced branch (BranchPoints or their dicts), in order along it: where the
    speed turns back (trace_branch's folds), with the tip radius the whirl jumps to there,
    read off the branch beyond the turn (sweeping up past an upper fold: the first rising part
    after it; sweeping down past a lower fold: the last rising part before it)."""
    om = [_get(p, "omega_rad_s") for p in points]
    tip = [_get(p, "tip_radius_m") for p in points]
    out = []
    for i in range(1, len(points) - 1):
        if (om[i] - om[i - 1]) * (om[i + 1] - om[i]) >= 0:
            continue
        kind = "upper" if om[i] > om[i - 1] else "lower"
        js = range(i + 1, len(points) - 1) if kind == "upper" else range(i - 2, -1, -1)
        to = None
        for j in js:
            if om[j] < om[j + 1] and om[j] <= om[i] <= om[j + 1]:
                f = (om[i] - om[j]) / (om[j + 1] - om[j])
                to = tip[j] + f * (tip[j + 1] - tip[j])
                break
        out.append(FoldJump(i, kind, om[i], tip[i], _get(points[i], "verticality_m"), to))
    return out


def stability_runs(points) -> list[tuple[bool, float, float]]:
    """(stable, from omega, to omega) for each stretch of the branch along which stability
    holds; consecutive stretches share their boundary point."""
    runs: list[tuple[bool, float, float]] = []
    for p in points:
        st, w = bool(_get(p, "stable")), _get(p, "omega_rad_s")
        if runs and runs[-1][0] == st:
            runs[-1] = (st, runs[-1][1], w)
        else:
            runs.append((st, runs[-1][2] if runs else w, w))
    return runs


def write_png(points, path, title: str) -> None:
    """Tip radius against speed: stable solid, unstable dashed, each fold a marker with a
    dotted arrow to where the whirl jumps from it."""
    from rigd.plots.style import COLORS, figure, plot_branch, save
    with figure(1, size=(7.0, 4.5), title=title) as (fig, (ax,)):
        plot_branch(ax, points, "tip_radius_m", COLORS["branch"], "steady whirl (dashed: unstable)")
        folds = fold_jumps(points)
        if folds:
            ax.plot([f.omega_rad_s for f in folds], [f.tip_radius_m for f in folds], "o", ls="none",
                    color=COLORS["measured"], label="fold (turning point)", zorder=3)
        for f in folds:
            if f.to_tip_radius_m is not None:
                ax.annotate("", xy=(f.omega_rad_s, f.to_tip_radius_m), xytext=(f.omega_rad_s, f.tip_radius_m),
                            arrowprops=dict(arrowstyle="->", ls=":", color=COLORS["measured"]))
            ax.annotate(f"{f.kind} fold {f.omega_rad_s:.3f} rad/s", (f.omega_rad_s, f.tip_radius_m),
                        textcoords="offset points", xytext=(6, 4 if f.kind == "upper" else -10), fontsize=8)
        ax.set_xlabel("arm speed (rad/s)")
        ax.set_ylabel("tip radius (m)")
        ax.legend()
        save(fig, path)
