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

from dataclasses import dataclass

import mujoco
import numpy as np

from rigd.config import TwinConfig
from rigd.twin.engine import Twin


@dataclass
class BranchPoint:
    omega_rad_s: float
    tip_radius_m: float
    verticality_m: float
    stable: bool
    max_growth_rate: float       # largest real part of the eigenvalues, 1/s


class SteadySolver:
    def __init__(self, cfg: TwinConfig):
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

    def _set(self, x: np.ndarray, omega: float, v: np.ndarray | None = None) -> None:
        m, d = self.m, self.d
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
        mujoco.mj_forward(m, d)

    def residual(self, x: np.ndarray, omega: float) -> np.ndarray:
        self._set(x, omega)
        return self.d.qfrc_smooth[self.tdofs] * self.scale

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
        m, n = self.m, self.n

        def accel(xx, vv):
            self._set(xx, omega, vv)
            full = np.zeros((m.nv, m.nv))
            mujoco.mj_fullM(m, self.d, full)
            mtt = full[np.ix_(self.tdofs, self.tdofs)]
            return np.linalg.solve(mtt, self.d.qfrc_smooth[self.tdofs])

        v0 = np.zeros(n)
        a0 = accel(x, v0)
        ax, av = np.empty((n, n)), np.empty((n, n))
        for i in range(n):
            e = np.zeros(n)
            e[i] = h
            ax[:, i] = (accel(x + e, v0) - a0) / h
            av[:, i] = (accel(x, v0 + e) - a0) / h
        a = np.block([[np.zeros((n, n)), np.eye(n)], [ax, av]])
        return float(np.max(np.linalg.eigvals(a).real))

    def observe(self, x: np.ndarray, omega: float):
        self._set(x, omega)
        return self.twin.observe()

    def correct(self, x, omega, tangent, y_pred, tol=1e-10, max_iter=12):
        """Newton on [residual; tangent . (y - y_pred)] = 0. The Jacobian (finite
        differences, the costly part) is reused while the residual keeps shrinking fast."""
        y = y_pred.copy()
        jac = None
        last = np.inf
        for it in range(max_iter):
            if jac is None:
                r, jx, jw = self.jacobian(y[:-1], y[-1])
                jac = np.vstack([np.hstack([jx, jw[:, None]]), tangent[None, :]])
            else:
                r = self.residual(y[:-1], y[-1])
            size = np.max(np.abs(r))
            if size < tol:
                return y, it
            refresh = size > 0.25 * last      # converging slowly: a fresh Jacobian next time
            last = size
            f = np.concatenate([r, [tangent @ (y - y_pred)]])
            try:
                y = y - np.linalg.solve(jac, f)
            except np.linalg.LinAlgError:
                return None, it
            if refresh:
                jac = None
        return None, max_iter


def trace_branch(cfg: TwinConfig, omega_start: float, omega_stop: float, ds: float = 0.12,
                 max_points: int = 2000, solver: "SteadySolver | None" = None, raw: list | None = None,
                 stability: bool = True) -> tuple[list[BranchPoint], list[dict]]:
    """The steady branch from omega_start (0: hanging at rest) to omega_stop. `raw`, if
    given, receives the solver's (x, omega) states in order (for refine_at)."""
    s = solver or SteadySolver(cfg)
    n = s.n
    x = np.zeros(n)
    omega = float(omega_start)
    if omega > 0:                       # start on the branch connected to rest
        for w in np.linspace(0.0, omega, 30)[1:]:
            tangent = np.zeros(n + 1)
            tangent[-1] = 1.0
            y, _ = s.correct(x, w, tangent, np.concatenate([x, [w]]))
            if y is None:
                raise RuntimeError(f"no steady whirl found near {w:.3f} rad/s")
            x = y[:-1]
    y = np.concatenate([x, [omega]])
    tangent = np.zeros(n + 1)
    tangent[-1] = 1.0
    ys, tangents = [y], [tangent]
    step = ds
    while len(ys) < max_points and y[-1] < omega_stop:
        for _ in range(20):
            y_pred = y + step * tangent
            y_new, iters = s.correct(y[:-1], y[-1], tangent, y_pred)
            if y_new is not None:
                break
            step *= 0.5
        else:
            raise RuntimeError(f"continuation stalled near {y[-1]:.3f} rad/s")
        t_new = y_new - y
        t_new /= np.linalg.norm(t_new)
        y, tangent = y_new, t_new
        ys.append(y)
        tangents.append(tangent)
        step = min(ds, step * (1.3 if iters <= 3 else 1.0))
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
            folds.append({"omega_rad_s": out[i].omega_rad_s, "tip_radius_m": out[i].tip_radius_m})
    return [p for p in out if p.omega_rad_s <= omega_stop + 1e-9], folds


def refine_at(solver: SteadySolver, ys: list, omega: float, first_only: bool = True) -> list[np.ndarray]:
    """Exact equilibria at `omega` on the traced branch: one per crossing of omega along it
    (the first is the one reached by sweeping up from rest)."""
    found = []
    for a, b in zip(ys, ys[1:]):
        if (a[-1] - omega) * (b[-1] - omega) <= 0 and a[-1] != b[-1]:
            f = (omega - a[-1]) / (b[-1] - a[-1])
            guess = a + f * (b - a)
            tangent = np.zeros(len(guess))
            tangent[-1] = 1.0                      # hold omega fixed
            y, _ = solver.correct(guess[:-1], omega, tangent, np.concatenate([guess[:-1], [omega]]))
            if y is not None:
                found.append(y)
                if first_only:
                    break
    return found
