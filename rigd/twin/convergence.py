"""Discretisation error of a steady result: the same case at N, 2N and 4N links, solved
directly (rigd.twin.branch), the observed order of convergence and a Richardson
extrapolation to infinitely many links.

For a quantity f converging as f(N) = f* + C N^-p: with f1, f2, f4 at N, 2N, 4N links,
p = log2((f1 - f2) / (f2 - f4)), f* = f4 + (f4 - f2) / (2^p - 1), and the error of the
N-link value is f1 - f*. Where the differences do not shrink (or change sign), the
estimate is not trusted: the order is None and the error is the spread of the three values.

Each speed is taken on the branch connected to rest, at its first crossing of the speed
(sweeping up) unless `branch="narrow"` asks for the one of smallest tip radius (past the
jump, where the narrow branch and the wide one coexist)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from rigd.config import TwinConfig
from rigd.twin.errors import SolverFailed


@dataclass
class Converged:
    omega_rad_s: float
    links: tuple[int, int, int]
    tip_radius_m: tuple[float, float, float]
    verticality_m: tuple[float, float, float]
    order: float | None                  # observed order of the tip radius
    tip_radius_extrapolated_m: float
    tip_radius_error_m: float            # of the N-link value against the extrapolation


def richardson(f1: float, f2: float, f4: float) -> tuple[float | None, float]:
    """(order, extrapolated value) from values at N, 2N, 4N."""
    d1, d2 = f1 - f2, f2 - f4
    if d1 == 0.0 or d2 == 0.0 or d1 * d2 < 0 or abs(d2) >= abs(d1):
        return None, f4
    p = math.log2(d1 / d2)
    return p, f4 + (f4 - f2) / (2.0 ** p - 1.0)


def _steady_at(cfg: TwinConfig, omegas: list[float], branch: str) -> list[tuple[float, float]]:
    from rigd.twin.branch import SteadySolver, refine_at, trace_branch
    solver, raw = SteadySolver(cfg), []
    # past the jump the branch comes back through the speed only after its upper fold, which
    # can lie well above it (fewer links: later)
    top = max(omegas) * (1.6 if branch == "narrow" else 1.05) + 0.1
    trace_branch(cfg, 0.0, top, solver=solver, raw=raw, stability=False)
    out = []
    for w in omegas:
        found = refine_at(solver, raw, w, first_only=branch == "first")
        if not found:
            raise SolverFailed(f"no steady whirl found at {w:g} rad/s on the branch from rest")
        obs = [solver.observe(y[:-1], w) for y in found]
        pick = min(obs, key=lambda o: o.tip_radius_m) if branch == "narrow" else obs[0]
        out.append((pick.tip_radius_m, pick.verticality_m))
    return out


def converge(cfg: TwinConfig, omegas: list[float], links: int | None = None, branch: str = "first") -> list[Converged]:
    n = links or cfg.tether.links
    ns = (n, 2 * n, 4 * n)
    per_n = [_steady_at(cfg.model_copy(update={"tether": cfg.tether.model_copy(update={"links": k})}), omegas, branch)
             for k in ns]
    out = []
    for i, w in enumerate(omegas):
        r = tuple(per_n[j][i][0] for j in range(3))
        h = tuple(per_n[j][i][1] for j in range(3))
        p, ext = richardson(*r)
        err = r[0] - ext if p is not None else max(r) - min(r)
        out.append(Converged(w, ns, r, h, p, ext, err))
    return out
