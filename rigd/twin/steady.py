"""Steady whirl by time integration: spin the twin to a speed and wait until it settles.

Steadiness criterion (what `settled` means): over the trailing window (at least
`window_s` and at least three revolutions) the tip radius and the verticality each vary
by no more than `tolerance` times the tether length peak to peak, and their window means
moved by no more than that since the previous window. Values reported are the window means.
"""
from __future__ import annotations

import math
import os
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from multiprocessing import get_all_start_methods, get_context
from typing import Literal

import numpy as np

from rigd.config import TwinConfig
from rigd.twin.engine import Twin
from rigd.twin.motion import ConstantSpeed, Motion, PiecewiseLinearSpeed


@dataclass(frozen=True)
class SteadySettings:
    approach: Literal["up", "down"] = "up"
    spinup_s: float = 10.0        # smooth spin-up from rest (up), or to the start speed (down)
    from_omega: float | None = None  # down: start speed; default 2x the target
    ramp_s: float = 20.0          # down: linear ramp from the start speed to the target
    window_s: float = 3.0
    tolerance: float = 1e-3       # fraction of the tether length
    max_time_s: float = 300.0

    def motion(self, omega: float) -> Motion:
        if self.approach == "up":
            return ConstantSpeed(omega, self.spinup_s)
        hi = self.from_omega if self.from_omega is not None else 2.0 * omega
        t1 = self.spinup_s
        t2 = t1 + self.spinup_s        # dwell at the start speed
        return PiecewiseLinearSpeed((0.0, t1, t2, t2 + self.ramp_s), (0.0, hi, hi, omega))


@dataclass(frozen=True)
class SteadyPoint:
    omega_rad_s: float
    tip_radius_m: float
    verticality_m: float
    settled: bool
    sim_s: float
    approach: str
    tip_radius_ptp_m: float
    verticality_ptp_m: float
    load_torque_Nm: float


def steady_point(cfg: TwinConfig, omega: float, settings: SteadySettings = SteadySettings()) -> SteadyPoint:
    twin = Twin(cfg)
    motion = settings.motion(omega)
    chunk_s = twin.chunk_steps * twin.dt
    rev_s = 2 * math.pi / abs(omega) if omega else 0.0
    window = max(settings.window_s, 3 * rev_s)
    n_window = max(2, int(round(window / chunk_s)))
    tol = settings.tolerance * cfg.tether.length
    hist: deque = deque(maxlen=2 * n_window)
    state = {"settled": False}
    start_checks = motion.end_s + window

    def check(tw: Twin) -> bool:
        o = tw.observe()
        hist.append((o.tip_radius_m, o.verticality_m, o.load_torque_Nm))
        if tw.time < start_checks or len(hist) < 2 * n_window:
            return False
        arr = np.asarray(hist)
        prev, last = arr[:n_window], arr[n_window:]
        ptp = np.ptp(last[:, :2], axis=0)
        drift = np.abs(last[:, :2].mean(axis=0) - prev[:, :2].mean(axis=0))
        state["settled"] = bool(np.all(ptp <= tol) and np.all(drift <= tol))
        return state["settled"]

    twin.follow(motion, settings.max_time_s, check)
    arr = np.asarray(hist)[-n_window:]
    return SteadyPoint(
        omega_rad_s=float(omega),
        tip_radius_m=float(arr[:, 0].mean()),
        verticality_m=float(arr[:, 1].mean()),
        settled=state["settled"],
        sim_s=round(twin.time, 6),
        approach=settings.approach,
        tip_radius_ptp_m=float(np.ptp(arr[:, 0])),
        verticality_ptp_m=float(np.ptp(arr[:, 1])),
        load_torque_Nm=float(arr[:, 2].mean()),
    )


def _worker(args) -> dict:
    cfg_dict, omega, settings = args
    return asdict(steady_point(TwinConfig.model_validate(cfg_dict), omega, settings))


def steady_points(cfg: TwinConfig, omegas: list[float], settings: SteadySettings = SteadySettings(),
                  workers: int | None = None) -> list[SteadyPoint]:
    """Each speed independently from rest, in parallel across cores (in the given order)."""
    jobs = [(cfg.model_dump(), w, settings) for w in omegas]
    return [SteadyPoint(**r) for r in parallel_map(_worker, jobs, workers, desc="steady")]


def parallel_map(fn, jobs: list, workers: int | None = None, desc: str | None = None) -> list:
    """fn over jobs on local cores, in order (one process: no pool at all); with `desc`, a
    progress bar of jobs done (rigd.progress: a terminal only)."""
    from rigd.progress import bar
    workers = min(len(jobs), workers or os.cpu_count() or 1)
    with bar(total=len(jobs), desc=desc or "", unit="job") if desc else _NoBar() as progress:
        if workers <= 1:
            out = []
            for j in jobs:
                out.append(fn(j))
                progress.update(1)
            return out
        # fork: workers start at once and need no importable __main__ (MuJoCo holds no threads)
        method = "fork" if "fork" in get_all_start_methods() else "spawn"
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context(method)) as pool:
            out = []
            for r in pool.map(fn, jobs):
                out.append(r)
                progress.update(1)
            return out


class _NoBar:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def update(self, n=1):
        pass
