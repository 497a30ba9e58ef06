"""MoorDyn 2.7.2 (PyPI `moordyn`) as an independent peer of the twin: the tether benchmark
set up in MoorDyn's lumped-mass cable model, in air, and time-stepped to a steady whirl.

Why a peer: the twin is rigid links on joints in MuJoCo; MoorDyn is a validated
lumped-mass, axially elastic cable code written by other people. The same physics
(line mass, crossflow drag, a drogue point mass with its drag area, gravity, the tow point
driven around its circle) discretised another way must give the same steady whirl.

How MoorDyn is put in air (the facts in shared/design.md, "MoorDyn 2.7.2 in air"):
- the whole system hangs 50 m under the surface of a 1000 m deep "sea" whose density is
  the preset's air density (MoorDyn scales line drag by the submerged fraction, so the
  line must be fully under);
- buoyancy removed by giving the line a diameter d/100 and drag coefficients x100 (the same
  drag force, 1e-4 of the displaced volume); the drogue point has no volume, CdA =
  0.47 * pi/4 * d_drogue^2, no added mass;
- EA = 10 N (nearly inextensible: halving it moves the tip radius by 3e-5), internal
  damping at critical (BA = -1), RK2 with dtM = CFL * segment length / axial wave speed.
  design.md used CFL 0.16 here (MoorDyn's own default, 0.5 in its definition, dt over the
  segment's axial period, is 3.14 in this one and goes NaN). Measured at 20 segments,
  5.808 rad/s: 0.16 and 0.5 give the same steady tip radius to 5e-7, 0.8 still runs and
  1.0 fails at once; 0.5 is used, 3x cheaper than 0.16;
- the tow point is a coupled point: each coupling step passes its position on the circle
  at the step's start and the chord velocity, so MoorDyn's linear extrapolation ends the
  step on the circle;
- no output files (disableOutput), no log.

Start: by default the line is started in a given shape (points from the tow point to the
tip, in the frame turning with the arm) moving as a rigid whirl, written into MoorDyn's own
state file format and loaded with LoadState; MoorDyn then relaxes to its own equilibrium.
`shape=None` starts from rest, hanging straight, and follows a speed profile (slower: 10 to
20 simulated seconds more). Either way the answer is MoorDyn's: convergence is checked on
the time series, not assumed; on the narrow branch both starts give the same tip radius
to 1e-5 (tests/test_moordyn_oracle.py).

Segment count (tip radius in inches, from the twin's shape, settled to 1e-4):
    rad/s      10        20        40        80     order   extrapolated (40/80)
    3.872   20.2437   20.2849   20.2958   20.2990   1.9/1.8    20.3001
    5.808   21.4134   21.5256   21.5578   21.5666   1.8/1.9    21.5695
    8.711    5.1488    5.1735    5.1798    5.1813   2.0/2.1     5.1818
second order, as a lumped-mass line should be; 20 segments alone are 0.25 % short at
5.808 rad/s, so the oracle extrapolates 10/20 (within 0.03 % of the 40/80 figure).
"""
from __future__ import annotations

import contextlib
import math
import os
import struct
import sys
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

EA_N = 10.0            # axial stiffness
CFL = 0.5              # internal step dtM = CFL * segment length / axial wave speed
DEPTH_M = 50.0         # the tow point's depth under the "surface"
SEA_M = 1000.0         # water depth: the seabed is far below everything


@dataclass
class PeerResult:
    omega_rad_s: float
    segments: int
    tip_radius_m: float
    verticality_m: float
    converged: bool
    variation: float          # relative peak-to-peak of the tip radius over the last revolution
    drift: float              # relative change of that revolution's mean from the one before
    simulated_s: float
    steps: int                # MoorDyn internal steps taken
    dtM_s: float
    step_wall_s: float        # wall time of the stepping loop (MoorDyn's steps and the driving)
    history: np.ndarray = field(repr=False, default=None)   # (t, tip radius, verticality)


def available() -> bool:
    try:
        import moordyn  # noqa: F401
    except ImportError:
        return False
    return True


@contextlib.contextmanager
def _quiet_fd(fd: int = 1):
    """MoorDyn prints its banner and progress from C++ to stdout: silence the descriptor."""
    sys.stdout.flush()
    try:
        saved = os.dup(fd)
    except OSError:
        yield
        return
    with open(os.devnull, "wb") as null:
        try:
            os.dup2(null.fileno(), fd)
            yield
        finally:
            sys.stdout.flush()
            os.dup2(saved, fd)
            os.close(saved)


def benchmark(cfg) -> dict:
    """The benchmark in SI from a TwinConfig (the preset, converted at loading)."""
    t, dr = cfg.tether, cfg.drogue
    if cfg.drag.model != "crossflow":
        raise ValueError("MoorDyn's line drag is crossflow (normal) plus tangential: "
                         f"the config's drag model is {cfg.drag.model!r}")
    if any(abs(w) > 0 for w in cfg.environment.wind):
        raise ValueError("the peer runs in still air")
    return dict(length=t.length, diameter=t.diameter, linear_mass=t.linear_mass,
                tow_radius=cfg.tow_radius, rho=cfg.environment.air_density,
                g=cfg.environment.gravity, cdn=cfg.drag.cd, cdt=cfg.drag.ct,
                drogue_mass=dr.mass if dr is not None else 0.0,
                drogue_cda=(dr.cd * math.pi / 4 * dr.diameter ** 2) if dr is not None else 0.0)


def input_file(b: dict, segments: int, ea: float = EA_N, cfl: float = 0.16) -> tuple[str, float]:
    """MoorDyn's input file text and its internal time step."""
    seg = b["length"] / segments
    dtm = cfl * seg / math.sqrt(ea / b["linear_mass"])
    z0 = -DEPTH_M
    text = f"""--------------------- MoorDyn Input File ------------------------------------
rigd tether benchmark in air (tests/moordyn_peer.py)
----------------------- LINE TYPES ------------------------------------------
TypeName   Diam    Mass/m     EA     BA/-zeta    EI    Cd     Ca    CdAx    CaAx
(name)     (m)     (kg/m)     (N)    (N-s/-)     (N-m^2) (-)  (-)   (-)     (-)
tether  {b['diameter'] / 100:.12e}  {b['linear_mass']:.12e}  {ea:.6g}  -1.0  0.0  {b['cdn'] * 100:.12g}  0.0  {b['cdt'] * 100:.12g}  0.0
---------------------- POINTS --------------------------------
ID   Attachment  X       Y     Z      Mass   Volume  CdA    Ca
(#)   (-)        (m)    (m)   (m)     (kg)   (m^3)  (m^2)  (-)
1    Coupled  {b['tow_radius']:.12g}  0.0  {z0:.12g}  0.0  0.0  0.0  0.0
2    Free     {b['tow_radius']:.12g}  0.0  {z0 - b['length']:.12g}  {b['drogue_mass']:.12e}  0.0  {b['drogue_cda']:.12e}  0.0
---------------------- LINES --------------------------------------
ID    LineType   AttachA  AttachB  UnstrLen  NumSegs  LineOutputs
(#)   (name)     (#)      (#)      (m)       (-)      (-)
1     tether     1        2        {b['length']:.12g}  {segments}  -
---------------------- OPTIONS -----------------------------------------
0          writeLog
{dtm:.9e}  dtM
rk2        tScheme
{b['rho']:.12g}  WtrDnsty
{SEA_M:.6g}  WtrDpth
{b['g']:.12g}  g
0          TmaxIC
1          disableOutput
------------------------- need this line -------------------------------------
"""
    return text, dtm


def _resample(shape: np.ndarray, segments: int) -> np.ndarray:
    """Points at equal arc length along a polyline (tow point first, tip last)."""
    seg = np.linalg.norm(np.diff(shape, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], segments + 1)
    return np.column_stack([np.interp(q, s, shape[:, k]) for k in range(3)])


def _write_state(path: str, template: bytes, nodes: np.ndarray, vels: np.ndarray) -> None:
    """MoorDyn's state file (SaveState/LoadState; the format moorpy_export writes): a header,
    then per entity (n, k, n x k doubles). Here: the coupled point, the drogue point
    (r, v), then the line's interior nodes (r, v)."""
    head = template[:9]
    out = [head, template[9:25]]
    off = 25
    entity = 0
    while off < len(template):
        n, k = struct.unpack_from("<QQ", template, off)
        off += 16
        vals = np.frombuffer(template, "<f8", count=n * k, offset=off).reshape(n, k).copy()
        off += n * k * 8
        if entity == 1:                                   # the drogue: the line's last node
            vals[0] = np.concatenate([nodes[-1], vels[-1]])
        elif entity == 2:                                 # the interior nodes
            if n != len(nodes) - 2:
                raise RuntimeError(f"MoorDyn state: {n} interior nodes, expected {len(nodes) - 2}")
            vals[:] = np.hstack([nodes[1:-1], vels[1:-1]])
        out.append(struct.pack("<QQ", n, k) + vals.astype("<f8").tobytes())
        entity += 1
    if entity != 3:
        raise RuntimeError(f"MoorDyn state: {entity} entities, expected 3")
    with open(path, "wb") as f:
        f.write(b"".join(out))


@contextlib.contextmanager
def _system(b: dict, omega: float, segments: int, shape: np.ndarray | None, ea: float = EA_N,
            cfl: float = CFL):
    """A MoorDyn system of the benchmark, initialised; started in `shape` (tow point first, in
    the frame turning with the arm) as a rigid whirl at `omega`, or hanging at rest (None)."""
    import moordyn

    text = input_file(b, segments, ea, cfl)[0]
    rt, z0 = b["tow_radius"], -DEPTH_M
    with tempfile.TemporaryDirectory(prefix="rigd-moordyn-") as tmp:
        path = os.path.join(tmp, "tether.dat")
        with open(path, "w") as f:
            f.write(text)
        with _quiet_fd():
            system = moordyn.Create(path)
            moordyn.SetVerbosity(system, moordyn.LEVEL_NONE)
            if moordyn.Init(system, [rt, 0.0, z0], [0.0, 0.0, 0.0]) != 0:
                raise RuntimeError("MoorDyn failed to initialise")
        try:
            if shape is not None:
                shape = np.asarray(shape, float)
                nodes = _resample(shape - shape[0], segments)
                nodes += np.array([rt, 0.0, z0])
                vels = omega * np.column_stack([-nodes[:, 1], nodes[:, 0], np.zeros(len(nodes))])
                state = os.path.join(tmp, "state.bin")
                with _quiet_fd():
                    moordyn.SaveState(system, state)
                with open(state, "rb") as f:
                    template = f.read()
                _write_state(state, template, nodes, vels)
                with _quiet_fd():
                    moordyn.LoadState(system, state)
            yield system
        finally:
            with _quiet_fd():
                moordyn.Close(system)


def plain_step_cost(b: dict, omega: float, segments: int, shape: np.ndarray, seconds: float,
                    cfl: float = CFL, coupling_dt: float = 1e-3, ea: float = EA_N) -> float:
    """Wall s per simulated s of MoorDyn alone, driven the cheapest way a coupled code drives
    it: a plain loop of 1 ms coupling steps (the tow point's positions and velocities
    computed before the clock starts), nothing read back (issue 24 item 4). steady_whirl's
    own loop also reads the drogue and checks convergence every step; measured at 24 segments
    that costs about the same (1.007x): MoorDyn's own steps dominate."""
    import moordyn

    rt, z0 = b["tow_radius"], -DEPTH_M
    n = int(round(seconds / coupling_dt))
    th = omega * coupling_dt * np.arange(n + 1)
    xs = [[rt * math.cos(a), rt * math.sin(a), z0] for a in th]
    vs = [[(xs[k + 1][i] - xs[k][i]) / coupling_dt for i in range(3)] for k in range(n)]
    with _system(b, omega, segments, shape, ea=ea, cfl=cfl) as system:
        step = moordyn.Step
        w0 = time.perf_counter()
        for k in range(n):
            step(system, xs[k], vs[k], k * coupling_dt, coupling_dt)
        return (time.perf_counter() - w0) / seconds


def steady_whirl(b: dict, omega: float, segments: int = 20, shape: np.ndarray | None = None,
                 t_max: float = 40.0, tol: float = 1e-4, coupling_dt: float = 1e-3,
                 profile: list[tuple[float, float]] | None = None, min_revs: int = 1,
                 ea: float = EA_N, cfl: float = CFL, keep_history: bool = False) -> PeerResult:
    """MoorDyn's steady whirl at `omega`: the tip radius (horizontal distance of the line's
    end from the axis) and verticality (tow point height minus the end's height).

    `shape`: (M, 3) points of an initial shape, tow point first, in the frame turning with
    the arm with the tow point at azimuth 0 (any height): the line starts there in a rigid
    whirl at `omega`. None: start hanging at rest and follow `profile`, (time, speed) knots
    of a piecewise-linear arm speed from (0, 0) (default: up to `omega` in 3 s); the speed
    after the last knot is `omega`. A profile that goes past the upper fold and comes back
    reaches the narrow branch from rest.

    Converged when the tip radius over the last revolution (at least `min_revs` revolutions
    after the start, or after the profile's last knot; checked every 1/8 revolution) varies
    by less than `tol`, relative, peak to peak. A steady whirl has a constant tip radius, so
    any drift or oscillation shows in that figure; the slowest mode seen here (the narrow
    branch) shrinks by ~0.6 a revolution, so what is left to settle is ~1.5x `variation`.
    """
    import moordyn

    dtm = input_file(b, segments, ea, cfl)[1]
    rt = b["tow_radius"]
    z0 = -DEPTH_M
    with _system(b, omega, segments, shape, ea, cfl) as system:
        if shape is not None:
            knots = [(0.0, omega)]
        else:
            knots = [(0.0, 0.0)] + [(float(a), float(w)) for a, w in (profile or [(3.0, omega)])
                                    if a > 0]
            if abs(knots[-1][1] - omega) > 1e-12:
                raise ValueError("the profile must end at omega")
        kt = np.array([k[0] for k in knots])
        kw = np.array([k[1] for k in knots])
        # the angle at each knot: the integral of the piecewise-linear speed
        kth = np.concatenate([[0.0], np.cumsum(np.diff(kt) * (kw[1:] + kw[:-1]) / 2)])
        ramp = kt[-1]

        def theta(t):
            if t >= ramp:
                return kth[-1] + omega * (t - ramp)
            i = int(np.searchsorted(kt, t, side="right")) - 1
            dt_, w0 = t - kt[i], kw[i]
            slope = (kw[i + 1] - w0) / (kt[i + 1] - kt[i])
            return kth[i] + w0 * dt_ + slope * dt_ * dt_ / 2

        drogue = moordyn.GetPoint(system, 2)
        period = 2 * math.pi / omega
        per_rev = max(1, int(round(period / coupling_dt)))
        dtc = period / per_rev                  # a whole number of coupling steps a revolution
        hist_t, hist_r, hist_h = [], [], []
        t = 0.0
        k = 0
        x0 = np.array([rt, 0.0, z0])
        converged = False
        variation = drift = float("nan")
        n_max = int(math.ceil(t_max / dtc))
        check = max(1, per_rev // 8)
        wall0 = time.perf_counter()
        while k < n_max:
            th1 = theta(t + dtc)
            x1 = np.array([rt * math.cos(th1), rt * math.sin(th1), z0])
            moordyn.Step(system, x0, (x1 - x0) / dtc, t, dtc)
            k += 1
            t = k * dtc
            x0 = x1
            r = moordyn.GetPointPos(drogue)
            hist_t.append(t)
            hist_r.append(math.hypot(r[0], r[1]))
            hist_h.append(z0 - r[2])
            if not math.isfinite(hist_r[-1]):
                raise RuntimeError(f"MoorDyn went NaN at t = {t:.4f} s")
            if k % check == 0 and t - ramp >= max(min_revs, 1) * period - 1e-9:
                w = np.asarray(hist_r[-per_rev:])
                variation = (w.max() - w.min()) / w.mean()
                if len(hist_r) >= 2 * per_rev:
                    drift = abs(w.mean() / np.mean(hist_r[-2 * per_rev:-per_rev]) - 1)
                if variation < tol:
                    converged = True
                    break
        step_wall = time.perf_counter() - wall0
        steps = int(round(t / dtm))
    w = slice(-per_rev, None)
    hist = np.column_stack([hist_t, hist_r, hist_h])
    return PeerResult(omega_rad_s=omega, segments=segments,
                      tip_radius_m=float(np.mean(hist[w, 1])), verticality_m=float(np.mean(hist[w, 2])),
                      converged=converged, variation=float(variation), drift=float(drift),
                      simulated_s=t, steps=steps, dtM_s=dtm, step_wall_s=step_wall,
                      history=hist if keep_history else None)
