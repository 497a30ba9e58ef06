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
Two more tests a live setting must pass (issue 24 items 2-3):
  - robust: it survives the hardest motion of tests/test_twin_robustness.py, 0 -> 30 rad/s at
    1000 rad/s^2 (four times the motor's full-duty acceleration from rest);
  - its spin-up stays near a fine reference (116 links at 0.5 ms): 0 -> 18 rad/s in 0.5 s, a
    hold, 18 -> 25 in 0.5 s, 8 s in all, tip radius every 20 ms; the worst difference as a
    fraction of the reference's final tip radius must be within SPINUP_TOL. (The rig's line
    has no jump at its cd 0.25, so this spin-up stands in for the issue's "through the jump".)
The cheapest qualifying candidate is printed with the preset's own setting beside it. Steps
past 1 ms are also tried with the bending damping tripled (a numerical damping: it exerts
nothing in steady whirl, but it slows the spin-up's transients).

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
from rigd.twin.errors import TwinUnstable
from rigd.twin.motion import ConstantSpeed, PiecewiseLinearSpeed
from rigd.twin.presets import load_twin_config

PRESET = "spiderwire-58in"
SPEEDS = (10.0, 14.0, 18.0, 22.0, 25.0)
TOL = 2e-3                      # the 0.2 %
GOAL_REAL_TIME = 150.0          # the item 5: the rig's live twin >= 150x real time
FAST = ("joint.kind=hinge2", "physics.integrator=implicitfast")
BALL = ("joint.kind=ball", "physics.integrator=implicit")
SPINUP_TOL = 0.05               # worst spin-up difference from the fine reference (29 links: 4.5 %)
SPINUP = PiecewiseLinearSpeed((0.0, 0.5, 4.0, 4.5), (0.0, 18.0, 18.0, 25.0))
SPINUP_T = np.arange(0.02, 8.0, 0.02)
FINE = ["tether.links=116", "physics.timestep=0.0005"]


def reference() -> tuple[np.ndarray, np.ndarray]:
    """Converged tip radius and verticality at SPEEDS (branch solver, 58 and 116 links)."""
    c = [model_curves(load_twin_config(PRESET, overrides=[f"tether.links={n}"]), np.array(SPEEDS))
         for n in (58, 116)]
    lim = {k: np.asarray(c[1][k]) + (np.asarray(c[1][k]) - np.asarray(c[0][k])) / 3
           for k in ("tip_radius_m", "verticality_m")}
    return lim["tip_radius_m"], lim["verticality_m"]


def overrides(links: int, fast: bool, dt: float, damping_x: float = 1.0) -> list[str]:
    ov = [f"tether.links={links}", f"physics.timestep={dt}"] + list(FAST if fast else BALL)
    if damping_x != 1.0:
        own = load_twin_config(PRESET).tether.bending_damping
        ov.append(f"tether.bending_damping={own * damping_x:.6g}")
    return ov


def spinup(ov: list[str]) -> np.ndarray:
    """Tip radius along SPINUP at SPINUP_T."""
    twin = Twin(load_twin_config(PRESET, overrides=ov))
    out = []
    for t in SPINUP_T:
        twin.follow(SPINUP, t)
        out.append(twin.observe().tip_radius_m)
    return np.asarray(out)


def survives_brisk_spinup(ov: list[str]) -> bool:
    twin = Twin(load_twin_config(PRESET, overrides=ov))
    try:
        twin.follow(PiecewiseLinearSpeed((0.0, 0.03), (0.0, 30.0)), 6.0)
    except TwinUnstable:
        return False
    return True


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


def label(links: int, fast: bool, dt: float, damping_x: float = 1.0) -> str:
    return (f"{links} links, {'hinge2/implicitfast' if fast else 'ball/implicit'}, {dt * 1e3:g} ms"
            + (f", damping x{damping_x:g}" if damping_x != 1.0 else ""))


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
    fine = spinup(FINE)
    link_counts = (29, 36) if args.quick else (29, 34, 36, 40)
    candidates = [(n, False, 1e-3, 1.0) for n in link_counts]
    steps = (1e-3, 2e-3, 4e-3) if args.quick else (1e-3, 2e-3, 4e-3, 8e-3)
    candidates += [(n, True, dt, x) for n in link_counts for dt in steps for x in ((1.0,) if dt <= 1e-3 else (1.0, 3.0))]
    rows = []
    print(f"\n{'setting':<50} {'worst tip err':>13} {'worst vert err':>14} {'brisk':>9} {'spin-up':>8}  qualifies")
    for links, fast, dt, x in candidates:
        ov = overrides(links, fast, dt, x)
        row = {"setting": label(links, fast, dt, x), "links": links, "fast": fast, "timestep_s": dt, "damping_x": x}
        try:
            got = [steady(ov, w) for w in SPEEDS]
            spin_err = float(np.max(np.abs(spinup(ov) - fine)) / fine[-1])
        except TwinUnstable:
            row.update(ok=False, note="diverged")
            print(f"{row['setting']:<50} {row['note']}")
            rows.append(row)
            continue
        er = np.array([g[0] for g in got]) / ref_r - 1
        ev = np.array([g[1] for g in got]) / ref_v - 1
        steady_ok = max(g[2] for g in got) < 1e-3
        brisk = survives_brisk_spinup(ov)
        row.update(tip_err=float(np.max(np.abs(er))), vert_err=float(np.max(np.abs(ev))), survives=brisk,
                   spinup_err=spin_err,
                   ok=bool(steady_ok and np.max(np.abs(er)) < TOL and np.max(np.abs(ev)) < TOL and brisk
                           and spin_err <= SPINUP_TOL))
        if not steady_ok:
            row["note"] = "not steady"
        print(f"{row['setting']:<50} {100 * row['tip_err']:12.3f}% {100 * row['vert_err']:13.3f}% "
              f"{'survives' if brisk else 'DIVERGES':>9} {100 * spin_err:7.2f}%  "
              f"{'yes' if row['ok'] else 'no'}{' (' + row['note'] + ')' if 'note' in row else ''}")
        rows.append(row)
    # time every steady candidate side by side, interleaved
    timed = [r for r in rows if "tip_err" in r]
    seconds = 2.0 if args.quick else 5.0
    samples = {r["setting"]: [] for r in timed}
    for _ in range(args.rounds):
        for r in timed:
            samples[r["setting"]].append(cost(overrides(r["links"], r["fast"], r["timestep_s"], r["damping_x"]),
                                              seconds))
    print(f"\ncost at 25 rad/s, medians of {args.rounds} interleaved rounds of {seconds:g} simulated s:")
    for r in timed:
        r["wall_per_sim_s"] = statistics.median(samples[r["setting"]])
        r["real_time_x"] = 1 / r["wall_per_sim_s"]
        print(f"  {r['setting']:<50} {r['real_time_x']:7.1f}x real time  {'qualifies' if r['ok'] else ''}")
    own = load_twin_config(PRESET)
    preset = next((r for r in timed if r["links"] == own.tether.links and r["fast"] == (own.joint.kind == "hinge2")
                   and r["timestep_s"] == own.physics.timestep and r["damping_x"] == 1.0), None)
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
