"""Issue 24, item 2: the live twin's setting for the rig's line, chosen by accuracy at the
lowest cost.

Reference: the converged steady whirl of `spiderwire-58in`, a Richardson extrapolation
(order 2, which tests/test_convergence.py asserts) of the branch solver at 58 and 116 links,
at 10, 14, 18, 22 and 25 rad/s (the preset's speed range: the thesis's 12-25 rad/s and the
rig's 10). Each candidate setting (links x joint kind x integrator x timestep) runs the
twin in the time domain: spun up from rest in 3 s, settled, then the mean tip radius and
verticality over one revolution; it qualifies when both are within 0.2 % of the reference
at every speed and the whirl is steady there. Cost: wall time per simulated second of
stepping at 25 rad/s, the medians of interleaved rounds (the same run, side by side).
The cheapest qualifying candidate is printed with the preset's own setting beside it.

The rig's line has no jump at its cd 0.25 (one steady whirl at each speed), so the issue's
spin-up-through-the-jump criterion does not apply to this preset.

Run: python bench/bench_live_setting.py [--quick] [--rounds N] [--json]
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np

from rigd.twin.engine import Twin
from rigd.twin.fit import model_curves
from rigd.twin.motion import ConstantSpeed
from rigd.twin.presets import load_twin_config

PRESET = "spiderwire-58in"
SPEEDS = (10.0, 14.0, 18.0, 22.0, 25.0)
TOL = 2e-3                      # the 0.2 %
GOAL_REAL_TIME = 150.0          # the item 5: the rig's live twin >= 150x real time
FAST = ("joint.kind=hinge2", "physics.integrator=implicitfast")


def reference() -> tuple[np.ndarray, np.ndarray]:
    """Converged tip radius and verticality at SPEEDS (branch solver, 58 and 116 links)."""
    c = [model_curves(load_twin_config(PRESET, overrides=[f"tether.links={n}"]), np.array(SPEEDS))
         for n in (58, 116)]
    lim = {k: np.asarray(c[1][k]) + (np.asarray(c[1][k]) - np.asarray(c[0][k])) / 3
           for k in ("tip_radius_m", "verticality_m")}
    return lim["tip_radius_m"], lim["verticality_m"]


def overrides(links: int, fast: bool, dt: float) -> list[str]:
    return [f"tether.links={links}", f"physics.timestep={dt}"] + (list(FAST) if fast else [])


def steady(ov: list[str], omega: float, settle_s: float = 15.0):
    """Mean tip radius and verticality over one revolution after settle_s, and their peak-to-
    peak as a fraction (steadiness)."""
    twin = Twin(load_twin_config(PRESET, overrides=ov))
    motion = ConstantSpeed(omega, 3.0)
    twin.follow(motion, settle_s)
    obs = []
    twin.follow(motion, settle_s + 2 * math.pi / omega,
                on_chunk=lambda t: obs.append((t.observe().tip_radius_m, t.observe().verticality_m)))
    a = np.asarray(obs)
    return a[:, 0].mean(), a[:, 1].mean(), float(np.ptp(a[:, 0]) / a[:, 0].mean())


def cost(ov: list[str], seconds: float) -> float:
    """Wall s per simulated s at 25 rad/s, after a spin-up."""
    twin = Twin(load_twin_config(PRESET, overrides=ov))
    motion = ConstantSpeed(SPEEDS[-1], 3.0)
    twin.follow(motion, 5.0)
    t0, w0 = twin.time, time.perf_counter()
    twin.follow(motion, t0 + seconds)
    return (time.perf_counter() - w0) / (twin.time - t0)


def label(links: int, fast: bool, dt: float) -> str:
    return f"{links} links, {'hinge2/implicitfast' if fast else 'ball/implicit'}, {dt * 1e3:g} ms"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer candidates, shorter timing")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved timing rounds (default 3)")
    ap.add_argument("--json", action="store_true", help="also print one JSON object")
    args = ap.parse_args()
    t_start = time.perf_counter()
    ref_r, ref_v = reference()
    print(f"reference (branch solver, 58/116 links, order 2): tip radius "
          + ", ".join(f"{w:g}: {r:.5f}" for w, r in zip(SPEEDS, ref_r)) + " m")
    link_counts = (29, 36) if args.quick else (29, 34, 36, 40)
    candidates = [(n, False, 1e-3) for n in link_counts]
    candidates += [(n, True, dt) for n in link_counts for dt in ((2e-3, 4e-3) if args.quick else (1e-3, 2e-3, 4e-3, 8e-3))]
    rows = []
    print(f"\n{'setting':<36} {'worst tip err':>13} {'worst vert err':>14}  qualifies")
    for links, fast, dt in candidates:
        ov = overrides(links, fast, dt)
        row = {"setting": label(links, fast, dt), "links": links, "fast": fast, "timestep_s": dt}
        try:
            got = [steady(ov, w) for w in SPEEDS]
        except Exception as exc:                     # TwinUnstable: the setting diverged
            row.update(ok=False, note=f"diverged ({type(exc).__name__})")
            print(f"{row['setting']:<36} {row['note']}")
            rows.append(row)
            continue
        er = np.array([g[0] for g in got]) / ref_r - 1
        ev = np.array([g[1] for g in got]) / ref_v - 1
        steady_ok = max(g[2] for g in got) < 1e-3
        row.update(tip_err=float(np.max(np.abs(er))), vert_err=float(np.max(np.abs(ev))),
                   ok=bool(steady_ok and np.max(np.abs(er)) < TOL and np.max(np.abs(ev)) < TOL))
        if not steady_ok:
            row["note"] = "not steady"
        print(f"{row['setting']:<36} {100 * row['tip_err']:12.3f}% {100 * row['vert_err']:13.3f}%  "
              f"{'yes' if row['ok'] else 'no'}{' (' + row['note'] + ')' if 'note' in row else ''}")
        rows.append(row)
    # time every steady candidate side by side, interleaved
    timed = [r for r in rows if "tip_err" in r]
    seconds = 2.0 if args.quick else 5.0
    samples = {r["setting"]: [] for r in timed}
    for _ in range(args.rounds):
        for r in timed:
            samples[r["setting"]].append(cost(overrides(r["links"], r["fast"], r["timestep_s"]), seconds))
    print(f"\ncost at 25 rad/s, medians of {args.rounds} interleaved rounds of {seconds:g} simulated s:")
    for r in timed:
        r["wall_per_sim_s"] = statistics.median(samples[r["setting"]])
        r["real_time_x"] = 1 / r["wall_per_sim_s"]
        print(f"  {r['setting']:<36} {r['real_time_x']:7.1f}x real time  {'qualifies' if r['ok'] else ''}")
    preset = next((r for r in timed if r["links"] == 29 and not r["fast"]), None)
    ok = [r for r in timed if r["ok"]]
    best = max(ok, key=lambda r: r["real_time_x"]) if ok else None
    if preset is not None:
        print(f"\nthe preset's own setting ({preset['setting']}): {preset['real_time_x']:.1f}x real time, "
              f"worst error {100 * max(preset['tip_err'], preset['vert_err']):.3f}% "
              f"({'within' if preset['ok'] else 'outside'} 0.2 %)")
    if best is None:
        print("no candidate qualifies")
    else:
        print(f"chosen (cheapest within 0.2 %): {best['setting']}: {best['real_time_x']:.1f}x real time, "
              f"worst error {100 * max(best['tip_err'], best['vert_err']):.3f}%; goal >= {GOAL_REAL_TIME:g}x: "
              f"{'PASS' if best['real_time_x'] >= GOAL_REAL_TIME else 'FAIL'}"
              + (f"; {best['real_time_x'] / preset['real_time_x']:.1f}x the preset's speed" if preset else ""))
    print(f"[{time.perf_counter() - t_start:.0f} s]")
    if args.json:
        print(json.dumps({"reference": {"speeds_rad_s": SPEEDS, "tip_radius_m": ref_r.tolist(),
                                        "verticality_m": ref_v.tolist()},
                          "candidates": rows, "chosen": best["setting"] if best else None}))


if __name__ == "__main__":
    main()
