"""MoorDyn as an independent oracle (issue 17, item 3): the physical benchmark preset's twin
(the branch solver at the preset's 20 links) against MoorDyn's lumped-mass cable model of
the same tether in air (tests/moordyn_peer.py), time-stepped to a steady whirl.

MoorDyn's answer is its own converged one: each speed runs at 10 and 20 segments, and the
two are Richardson-extrapolated (second order: 10/20/40/80 segments converge at order
1.8-2.1, table in moordyn_peer.py), because MoorDyn at 20 segments alone is still 0.25 %
short at 5.808 rad/s; the 10/20 extrapolation is within 0.03 % of the 40/80 one. The narrow branch at 8.711 rad/s is reached by starting the line in the twin's
narrow-branch shape; that this start does not choose MoorDyn's answer is checked by a
second way there, at 10 segments: from rest, spun up past the upper fold (8.94 rad/s) to
9.6 rad/s in 3 s, held 6 s while the line jumps to the narrow branch, and brought back down
to 8.711 in 2 s.

Run `pytest -s tests/test_moordyn_oracle.py` to see the figures.
"""
from __future__ import annotations

import concurrent.futures as cf
import math
import multiprocessing
import os
import time

import numpy as np
import pytest

import moordyn_peer as peer

pytestmark = pytest.mark.skipif(
    not peer.available() and not os.environ.get("CI"),
    reason="moordyn is not installed (the test extra has it: pip install -e '.[test]')")

PRESET = "russell-anderson-1977-physical"
PRE_JUMP = (1.936, 2.904, 3.872, 5.808)       # rad/s, Table A.1 speeds below the jump
NARROW = 8.711                                # rad/s, past the jump: the narrow branch
COARSE, FINE = 10, 20                         # MoorDyn segment counts, extrapolated
TOL = 2e-3                                    # twin against MoorDyn: 0.2 %, as issue 17 asks
# from rest to the narrow branch: up past the upper fold, hold while the line jumps, down
VIA_JUMP = [(3.0, 9.6), (9.0, 9.6), (11.0, NARROW)]
IN = 0.0254


def _twin_shape(solver, y, omega):
    """The twin's steady state: tip radius, verticality, and its shape (tow point first)
    turned so that the tow point is at azimuth 0."""
    ob = solver.observe(y[:-1], omega)
    poly = np.asarray(ob.polyline_m[1:])
    phi = math.atan2(poly[0, 1], poly[0, 0])
    c, s = math.cos(phi), math.sin(phi)
    turn = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])    # rotate by -phi
    return ob.tip_radius_m, ob.verticality_m, poly @ turn.T


def _twin():
    from rigd.twin.branch import SteadySolver, refine_at, trace_branch
    from rigd.twin.presets import load_twin_config
    cfg = load_twin_config(PRESET)
    solver, raw = SteadySolver(cfg), []
    _, folds = trace_branch(cfg, 0.0, 9.0, solver=solver, raw=raw, stability=False)
    out = {}
    for w in PRE_JUMP:
        out[w] = _twin_shape(solver, refine_at(solver, raw, w)[0], w)     # the branch from rest
    narrow = refine_at(solver, raw, NARROW, first_only=False)
    assert len(narrow) == 3, "8.711 rad/s should lie inside the fold (wide, middle, narrow)"
    out[NARROW] = _twin_shape(solver, narrow[-1], NARROW)                # the last: narrow
    return cfg, out, [f["omega_rad_s"] for f in folds]


def _peer(b, omega, segments, shape=None, profile=None, t_max=40.0):
    t0 = time.perf_counter()
    r = peer.steady_whirl(b, omega, segments, shape=shape, profile=profile, t_max=t_max)
    return r, time.perf_counter() - t0


def _extrapolate(coarse, fine):
    """Richardson, second order, from N and 2N segments."""
    return fine + (fine - coarse) / 3.0


@pytest.fixture(scope="module")
def runs():
    t0 = time.perf_counter()
    from rigd.twin.presets import load_twin_config
    b = peer.benchmark(load_twin_config(PRESET))
    ctx = multiprocessing.get_context("spawn")       # no fork of a process holding MuJoCo
    with cf.ProcessPoolExecutor(max_workers=2, mp_context=ctx) as pool:
        # needs no twin: starts while the twin's branch is traced here
        via = pool.submit(_peer, b, NARROW, COARSE, profile=VIA_JUMP, t_max=60.0)
        cfg, twin, folds = _twin()
        t_twin = time.perf_counter() - t0
        jobs = {}
        for n in (FINE, COARSE):                      # the costly ones first
            for w in (NARROW,) + PRE_JUMP:
                jobs[w, n] = pool.submit(_peer, b, w, n, shape=twin[w][2])
        md = {k: f.result() for k, f in jobs.items()}
        via = via.result()
    wall = time.perf_counter() - t0
    rows = []
    for w in PRE_JUMP + (NARROW,):
        (rc, tc), (rf, tf) = md[w, COARSE], md[w, FINE]
        rows.append(dict(
            omega=w, twin_tip=twin[w][0], twin_vert=twin[w][1], coarse=rc, fine=rf,
            tip=_extrapolate(rc.tip_radius_m, rf.tip_radius_m),
            vert=_extrapolate(rc.verticality_m, rf.verticality_m), cpu=tc + tf))
    print(f"\nMoorDyn: EA {peer.EA_N} N, RK2, dtM = {peer.CFL} x segment / wave speed;"
          f" twin: {PRESET}, {cfg.tether.links} links, folds {', '.join(f'{f:.3f}' for f in folds)} rad/s")
    print(f"{'omega':>6} {'twin tip in':>11} {'MD10':>9} {'MD20':>9} {'MD extrap':>9} {'tip diff':>8}"
          f"  {'twin h in':>9} {'MD extrap':>9} {'h diff':>7}  {'settle s':>8} {'var':>7} {'cpu s':>6}")
    for r in rows:
        print(f"{r['omega']:6.3f} {r['twin_tip'] / IN:11.4f} {r['coarse'].tip_radius_m / IN:9.4f}"
              f" {r['fine'].tip_radius_m / IN:9.4f} {r['tip'] / IN:9.4f} {100 * (r['twin_tip'] / r['tip'] - 1):+7.3f}%"
              f"  {r['twin_vert'] / IN:9.4f} {r['vert'] / IN:9.4f} {100 * (r['twin_vert'] / r['vert'] - 1):+6.3f}%"
              f"  {r['fine'].simulated_s:8.2f} {r['fine'].variation:7.1e} {r['cpu']:6.1f}")
    v, tv = via
    print(f"narrow branch from rest via {VIA_JUMP} at {COARSE} segments: {v.tip_radius_m / IN:.5f} in"
          f" (from the twin's shape {md[NARROW, COARSE][0].tip_radius_m / IN:.5f}), {tv:.1f} s cpu")
    print(f"twin {t_twin:.1f} s, all {wall:.1f} s wall")
    return dict(rows=rows, via=v, narrow_coarse=md[NARROW, COARSE][0], folds=folds)


def _check(r):
    assert r["coarse"].converged and r["fine"].converged, \
        f"MoorDyn did not settle at {r['omega']} rad/s (variation {r['fine'].variation:.1e})"
    assert abs(r["twin_tip"] / r["tip"] - 1) < TOL, r
    assert abs(r["twin_vert"] / r["vert"] - 1) < TOL, r


@pytest.mark.parametrize("omega", PRE_JUMP)
def test_twin_agrees_with_moordyn_before_the_jump(runs, omega):
    _check(next(r for r in runs["rows"] if r["omega"] == omega))


def test_twin_agrees_with_moordyn_on_the_narrow_branch(runs):
    r = next(r for r in runs["rows"] if r["omega"] == NARROW)
    assert r["tip"] < 9 * IN, "not the narrow branch: the tip should be inside the tow circle"
    _check(r)


def test_the_narrow_branch_is_moordyns_own(runs):
    """Reached from rest through the jump, MoorDyn lands where it lands from the twin's shape:
    the start picks the branch, not the answer."""
    v, t = runs["via"], runs["narrow_coarse"]
    assert v.converged
    # each settled to 1e-4 (peak to peak over a revolution), the slow mode there leaves
    # ~1.5e-4 unsettled: 5e-4 apart at most, a quarter of the oracle's tolerance
    assert abs(v.tip_radius_m / t.tip_radius_m - 1) < 5e-4
    assert abs(v.verticality_m / t.verticality_m - 1) < 5e-4
