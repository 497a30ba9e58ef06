"""Issue 17, item 6: rigd against MoorDyn at equal accuracy, side by side in one run.

The benchmark (physical preset, russell-anderson-1977-physical) at constant arm speed, at
3.872 and 5.808 rad/s (5.808: the largest discretisation error of the pre-jump speeds).
Reference: the branch solver at 40 links (MoorDyn at 80 segments is printed beside it).
Each code is scanned over its own settings (MoorDyn: segments x EA, each qualifying pair
timed); a setting qualifies when its steady tip radius
(time domain, settled) is within 0.2 % of the reference at both speeds. The cheapest
qualifying setting of each is then timed, interleaved (rigd, MoorDyn, rigd, ...), medians:
wall time per simulated second of stepping at steady whirl. Goal: rigd >= 3x faster.
Both are timed through comparable drivers, each its fastest: rigd as a plain Twin.follow at
constant speed, MoorDyn as a plain loop of 1 ms coupling steps with the tow point's path
computed beforehand and nothing read back (tests/moordyn_peer.plain_step_cost).

rigd settings: Twin.follow at constant speed, links x timestep, with the choices that leave
a steady whirl alone and make big steps stable: two hinges per joint (no spin of a thin
link about itself), MuJoCo's implicitfast integrator, bending damping 1e-7 N m^2 s (the
rig line's preset has it; it acts only when the joints move relative to each other). The
preset's own settings (ball joints, implicit, 1 ms, no damping) are timed too, for scale.
MoorDyn settings: segment count, with tests/moordyn_peer.py's setup (EA 10 N, RK2,
dtM = 0.5 segment / wave speed: the largest with a 2x margin to where it fails, see there;
coupling step 1 ms), started from the twin's shape.

Run: python bench/bench_moordyn.py [--quick]  (needs moordyn: pip install -e ".[test]")
"""
from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))
import moordyn_peer as peer  # noqa: E402

from rigd.twin.branch import SteadySolver, refine_at, trace_branch  # noqa: E402
from rigd.twin.engine import Twin  # noqa: E402
from rigd.twin.motion import ConstantSpeed  # noqa: E402
from rigd.twin.presets import load_twin_config  # noqa: E402

PRESET = "russell-anderson-1977-physical"
SPEEDS = (3.872, 5.808)
TOL = 2e-3
GOAL = 3.0
FAST = ["joint.kind=hinge2", "physics.integrator=implicitfast", "tether.bending_damping=1e-7"]
IN = 0.0254


def branch(links: int):
    """Tip radius and the shape (tow point first, tow point at azimuth 0) at each speed."""
    cfg = load_twin_config(PRESET, overrides=[f"tether.links={links}"])
    s, raw = SteadySolver(cfg), []
    trace_branch(cfg, 0.0, max(SPEEDS) + 0.3, solver=s, raw=raw, stability=False)
    out = {}
    for w in SPEEDS:
        ob = s.observe(refine_at(s, raw, w)[0][:-1], w)
        poly = np.asarray(ob.polyline_m[1:])
        phi = math.atan2(poly[0, 1], poly[0, 0])
        c, sn = math.cos(phi), math.sin(phi)
        out[w] = (ob.tip_radius_m, poly @ np.array([[c, sn, 0], [-sn, c, 0], [0, 0, 1]]).T)
    return cfg, out


def rigd_overrides(links: int, dt: float, fast: bool = True) -> list[str]:
    return [f"tether.links={links}", f"physics.timestep={dt}"] + (FAST if fast else [])


def rigd_steady(links: int, dt: float, omega: float, fast: bool = True, settle_s: float = 15.0):
    """Steady tip radius of the time-domain twin: from rest, spun up in 3 s, settled, then
    the mean over one revolution; and the wall time per simulated second of that revolution
    and of 3 s more."""
    twin = Twin(load_twin_config(PRESET, overrides=rigd_overrides(links, dt, fast)))
    motion = ConstantSpeed(omega, 3.0)
    twin.follow(motion, settle_s)
    rs = []
    twin.follow(motion, settle_s + 2 * math.pi / omega,
                on_chunk=lambda t: rs.append(t.observe().tip_radius_m))
    t0, w0 = twin.time, time.perf_counter()
    twin.follow(motion, t0 + 3.0)
    cost = (time.perf_counter() - w0) / (twin.time - t0)
    rs = np.asarray(rs)
    return float(rs.mean()), float((rs.max() - rs.min()) / rs.mean()), cost


def rigd_cost(links: int, dt: float, fast: bool, seconds: float) -> float:
    twin = Twin(load_twin_config(PRESET, overrides=rigd_overrides(links, dt, fast)))
    motion = ConstantSpeed(SPEEDS[-1], 3.0)
    twin.follow(motion, 6.0)
    t0, w0 = twin.time, time.perf_counter()
    twin.follow(motion, t0 + seconds)
    return (time.perf_counter() - w0) / (twin.time - t0)


def moordyn_cost(b, segments: int, shape, seconds: float, ea: float = peer.EA_N) -> float:
    """MoorDyn driven as a plain loop of 1 ms coupling steps, nothing read back: its fastest
    driver (issue 24 item 4). Measured: the scan's loop, which reads the drogue and checks
    convergence every step, costs about the same (1.007x) at these segment counts."""
    return peer.plain_step_cost(b, SPEEDS[-1], segments, shape, seconds, ea=ea)


def moordyn_scan_loop_cost(b, segments: int, shape, seconds: float, ea: float = peer.EA_N) -> float:
    """The scan's own loop (steady_whirl), for the record: the driver the bench timed before."""
    r = peer.steady_whirl(b, SPEEDS[-1], segments, shape=shape, t_max=seconds, tol=0.0, ea=ea)
    return r.step_wall_s / r.simulated_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a smaller scan and shorter timing")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    if not peer.available():
        sys.exit("moordyn is not installed: pip install -e '.[test]' (or moordyn==2.7.2)")
    t_start = time.perf_counter()

    _, ref = branch(40)
    cfg20, twin20 = branch(20)
    b = peer.benchmark(cfg20)
    print(f"reference, branch solver at 40 links: "
          + ", ".join(f"{w} rad/s {ref[w][0] / IN:.5f} in" for w in SPEEDS))

    # ---- rigd: links x timestep, coarse to fine; the first (cheapest) that qualifies
    link_counts = (8, 10, 12, 16) if args.quick else (8, 10, 12, 14, 16, 20)
    steps = (0.008, 0.004, 0.002)
    print("\nrigd (hinge2, implicitfast, bending damping 1e-7), steady tip radius against the reference")
    print(f"{'links':>5} {'dt ms':>5} " + " ".join(f"{w:>8} err" for w in SPEEDS) + f" {'ms/sim s':>9}  ok   (ms per simulated s: 3 s samples, noisy)")
    rigd_ok = []
    for links in link_counts:
        for dt in steps:
            errs, costs, note = [], [], ""
            for w in SPEEDS:
                try:
                    tip, pp, cost = rigd_steady(links, dt, w)
                except Exception as e:                         # TwinUnstable
                    note = f"diverged ({type(e).__name__})"
                    break
                errs.append(tip / ref[w][0] - 1)
                costs.append(cost)
                if pp > 1e-4:
                    note = f"not steady (pp {pp:.1e})"
            if note:
                print(f"{links:5d} {dt * 1e3:5.0f}  {note}")
                continue
            ok = all(abs(e) < TOL for e in errs)
            if ok:
                rigd_ok.append((statistics.median(costs), links, dt))
            print(f"{links:5d} {dt * 1e3:5.0f} " + " ".join(f"{100 * e:+11.3f}%" for e in errs)
                  + f" {1e3 * statistics.median(costs):9.2f}  {'yes' if ok else 'no'}")

    # ---- MoorDyn: segment count x EA. The first three counts that qualify at EA 10 N, then
    # softer lines at each: its internal step scales with the axial wave speed sqrt(EA /
    # mass), so a softer line (still nearly inextensible) steps fewer times a second, and a
    # softer line at more segments can beat a stiffer one at fewer (cost ~ N^2 / sqrt(EA))
    seg_counts = (20, 24, 28, 40) if args.quick else (16, 20, 22, 24, 28, 32, 40)
    print("\nMoorDyn (EA 10 N, RK2, dtM 0.5 segment/wave speed), steady tip radius against the reference")
    print(f"{'segs':>5} " + " ".join(f"{w:>8} err" for w in SPEEDS) + f" {'ms/sim s':>9}  ok")
    md_pairs = []                                   # (segments, EA N) within TOL at both speeds
    for n in seg_counts:
        errs, costs, conv = [], [], True
        for w in SPEEDS:
            r = peer.steady_whirl(b, w, n, shape=twin20[w][1])
            errs.append(r.tip_radius_m / ref[w][0] - 1)
            costs.append(r.step_wall_s / r.simulated_s)
            conv &= r.converged
        ok = conv and all(abs(e) < TOL for e in errs)
        if ok:
            md_pairs.append((n, peer.EA_N))
        print(f"{n:5d} " + " ".join(f"{100 * e:+11.3f}%" for e in errs)
              + f" {1e3 * statistics.median(costs):9.2f}  {'yes' if ok else 'no'}{'' if conv else ' (not settled)'}")
        if len(md_pairs) == 3:
            break
    r80 = None
    if not args.quick:
        r80 = {w: peer.steady_whirl(b, w, 80, shape=twin20[w][1]).tip_radius_m for w in SPEEDS}
        print("MoorDyn at 80 segments against the reference: "
              + ", ".join(f"{w} rad/s {r80[w] / IN:.5f} in ({100 * (r80[w] / ref[w][0] - 1):+.3f}%)" for w in SPEEDS))
    for n, _ in list(md_pairs):
        print(f"\nMoorDyn at {n} segments, softer lines (EA): a larger internal step")
        for ea in (3.0, 1.0, 0.3):
            errs = []
            for w in SPEEDS:
                r = peer.steady_whirl(b, w, n, shape=twin20[w][1], ea=ea)
                errs.append(r.tip_radius_m / ref[w][0] - 1 if r.converged else float("nan"))
            ok = all(abs(e) < TOL for e in errs)
            print(f"  EA {ea:4g} N " + " ".join(f"{100 * e:+11.3f}%" for e in errs) + f"  {'yes' if ok else 'no'}")
            if not ok:
                break
            md_pairs.append((n, ea))
    if not rigd_ok or not md_pairs:
        sys.exit("no qualifying setting for " + ("rigd" if not rigd_ok else "MoorDyn"))
    # the cheapest by construction (cost grows with links and with 1/dt; the scan's own
    # timings are short and noisy on a busy machine): fewest links, then the largest step
    _, links, dt = min(rigd_ok, key=lambda c: (c[1], -c[2]))
    # MoorDyn's qualifying pairs timed each (its plain loop), the cheapest kept
    shape = twin20[SPEEDS[-1]][1]
    pair_cost = {pair: moordyn_cost(b, pair[0], shape, 0.5, pair[1]) for pair in md_pairs}
    print("\nMoorDyn's qualifying settings, a plain loop each (wall s per simulated s): "
          + ", ".join(f"{n} segs EA {ea:g} N {c:.4f}" for (n, ea), c in sorted(pair_cost.items())))
    segs, md_ea = min(pair_cost, key=pair_cost.get)

    # ---- timed side by side, interleaved, at the cheapest qualifying settings
    rig_s, md_s = (3.0, 0.5) if args.quick else (10.0, 2.0)
    rounds = {"rigd": [], "MoorDyn": [], "rigd preset": [], "MoorDyn scan loop": []}
    for _ in range(args.rounds):
        rounds["rigd"].append(rigd_cost(links, dt, True, rig_s))
        rounds["MoorDyn"].append(moordyn_cost(b, segs, twin20[SPEEDS[-1]][1], md_s, md_ea))
        rounds["rigd preset"].append(rigd_cost(20, 1e-3, False, min(rig_s, 2.0)))
        rounds["MoorDyn scan loop"].append(moordyn_scan_loop_cost(b, segs, twin20[SPEEDS[-1]][1], md_s, md_ea))
    med = {k: statistics.median(v) for k, v in rounds.items()}
    print(f"\nat {SPEEDS[-1]} rad/s, medians of {args.rounds} interleaved rounds (wall s per simulated s):")
    print(f"  rigd    {links} links, {dt * 1e3:g} ms   {med['rigd']:.5f}  ({1 / med['rigd']:.0f}x real time)")
    print(f"  MoorDyn {segs} segments, EA {md_ea:g} N {med['MoorDyn']:.5f}  ({1 / med['MoorDyn']:.2f}x real time; a plain "
          f"loop of 1 ms coupling steps; through the scan's loop, which reads it back each step: "
          f"{1 / med['MoorDyn scan loop']:.2f}x)")
    print(f"  (rigd with the preset's own settings, 20 links, ball, implicit, 1 ms: "
          f"{med['rigd preset']:.5f}, {1 / med['rigd preset']:.2f}x real time; it is not tuned for speed)")
    ratio = med["MoorDyn"] / med["rigd"]
    print(f"rigd is {ratio:.1f}x faster than MoorDyn at equal accuracy (goal >= {GOAL:g}x): "
          f"{'PASS' if ratio >= GOAL else 'FAIL'}   [{time.perf_counter() - t_start:.0f} s]")


if __name__ == "__main__":
    main()
