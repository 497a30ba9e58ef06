"""Is a steady whirl stable, and what changes that? One speed, one branch, and a list of
candidate changes to the configuration, each solved directly (rigd.twin.branch): the
equilibrium's tip radius and verticality, and the leading eigenvalue of the linearized
dynamics about it (its real part the growth rate, its imaginary part the frequency, in the
arm's frame, of the mode that grows or decays slowest).

This is how the 12.777 rad/s question (issue 17: the experiment saw a steady narrow whirl
where the cross-flow model's is unstable) is asked of each physical candidate in turn.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

from rigd.config import TwinConfig, apply_overrides
from rigd.twin.errors import SolverFailed


@dataclass
class StabilityRow:
    candidate: str                      # the overrides, or "as configured"
    omega_rad_s: float
    tip_radius_m: float
    verticality_m: float
    growth_rate_1_s: float              # > 0: unstable
    mode_period_s: float | None         # 2 pi / frequency of the leading mode (None: not oscillatory)
    stable: bool
    solutions: int                      # steady whirls at this speed on the branch from rest, traced to 1.6 omega (3 inside the jump)


def split_candidate(text: str) -> list[str]:
    """'KEY=V KEY=V' into assignments; a value may hold spaces (a list: wind=[1, 0, 0]), so
    it splits only where the next KEY= begins."""
    return [a for a in re.split(r"\s+(?=[A-Za-z_][\w.]*\s*=)", text.strip()) if a]


def with_overrides(cfg: TwinConfig, assignments: list[str]) -> TwinConfig:
    return apply_overrides(cfg.model_dump(), assignments, option="--candidate")


def steady_stability(cfg: TwinConfig, omega: float, branch: str = "narrow", label: str = "as configured") -> StabilityRow:
    """The equilibrium at `omega` on the branch from rest (narrow: the one of smallest tip
    radius, past the jump; first: where sweeping up first meets the speed) and its stability."""
    from rigd.twin.branch import SteadySolver, refine_at, trace_branch
    solver, raw = SteadySolver(cfg), []
    top = 1.6 * omega + 0.1             # past the upper fold: every crossing of omega is found
    trace_branch(cfg, 0.0, top, solver=solver, raw=raw, stability=False)
    found = refine_at(solver, raw, omega, first_only=False)      # every crossing: the first is sweeping up
    if not found:
        raise SolverFailed(f"no steady whirl found at {omega:g} rad/s on the branch from rest")
    obs = [solver.observe(y[:-1], omega) for y in found]
    k = min(range(len(obs)), key=lambda i: obs[i].tip_radius_m) if branch == "narrow" else 0
    lam = solver.leading_eigenvalue(found[k][:-1], omega)
    period = 2 * math.pi / abs(lam.imag) if abs(lam.imag) > 1e-9 else None
    return StabilityRow(label, omega, obs[k].tip_radius_m, obs[k].verticality_m, lam.real, period, lam.real < 1e-6,
                        len(found))


def candidates(cfg: TwinConfig, omega: float, changes: list[list[str]], branch: str = "narrow") -> list[StabilityRow]:
    """The configuration as it is, then each list of overrides applied to it alone (every
    one checked before the first is solved)."""
    variants = [(" ".join(a), with_overrides(cfg, a)) for a in changes]
    rows = [steady_stability(cfg, omega, branch)]
    for label, variant in variants:
        try:
            rows.append(steady_stability(variant, omega, branch, label))
        except SolverFailed as exc:
            raise SolverFailed(f"--candidate '{label}': {exc}") from None
    return rows
