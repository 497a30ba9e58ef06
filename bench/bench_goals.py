"""Issue 24, item 5: the live twin's and the simulated rig's goals, measured side by side in
one run, each figure printed with its goal.

- twin step / bare `mj_step` at the presets' own settings (bench_twin_step.measure); goal <= 1.2
- the rig's live twin (spiderwire-58in as the preset has it) in real-time multiples; goal >= 150x
- the main job (examples/thesis-experiment.toml, --sim --speedup max) three ways, interleaved
  round by round: with the live twin and recording, recording without a twin, neither
  (`--no-record`); goal: twin and recording within 1.5x of neither
- the bare virtual rig with its regulator (the main job with neither): schedule seconds per wall
  second; goal >= 80x

Run: python bench/bench_goals.py [--rounds N] [--steps N]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_twin_step import measure  # noqa: E402


ROOT = Path(__file__).resolve().parents[1]
JOB = ROOT / "examples" / "thesis-experiment.toml"
WAYS = {"twin + recording": [], "recording, no twin": ["--twin-preset", "none"], "neither": ["--no-record"]}


def job_wall_s(extra: list[str]) -> tuple[float, float]:
    """Wall seconds of the main job on the simulated rig in virtual time, as a user runs it,
    and the device seconds it ran (its segments' elapsed time: settles end when settled)."""
    with tempfile.TemporaryDirectory(prefix="rigd-goals-") as tmp:
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, "-m", "rigd.cli", "run", str(JOB), "--sim", "--speedup", "max",
                              "--runs-dir", tmp, "--json", *extra], check=True, capture_output=True,
                             text=True, cwd=ROOT)
        wall = time.perf_counter() - t0
    return wall, float(json.loads(out.stdout)["segments"][-1]["elapsed_s"])


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds of the main job (default 2)")
    ap.add_argument("--steps", type=int, default=3000, help="steps per twin-step sample (default 3000)")
    args = ap.parse_args()
    t_start = time.perf_counter()
    walls, ran = {name: [] for name in WAYS}, []
    for _ in range(args.rounds):
        for name, extra in WAYS.items():
            wall, device_s = job_wall_s(extra)
            walls[name].append(wall)
            ran.append(device_s)
    schedule_s = statistics.median(ran)
    med = {k: statistics.median(v) for k, v in walls.items()}
    steps = {p: measure(p, args.steps, 5) for p in ("russell-anderson-1977", "spiderwire-58in")}

    print(f"main job ({JOB.name}, {schedule_s:.0f} s of schedule), medians of {args.rounds} interleaved rounds:")
    for name in WAYS:
        print(f"  {name:<20} {med[name]:7.1f} s wall  ({schedule_s / med[name]:6.1f}x real time)")
    ratio = med["twin + recording"] / med["neither"]
    print(f"twin and recording / neither:        {ratio:6.2f}   goal <= 1.5   {verdict(ratio <= 1.5)}")
    bare = schedule_s / med["neither"]
    print(f"bare virtual rig and regulator:      {bare:6.1f}x  goal >= 80x  {verdict(bare >= 80)}")
    for preset, r in steps.items():
        q = r["twin"] / r["bare"]
        print(f"twin / bare step, {preset:<22} {q:5.2f}   goal <= 1.2   {verdict(q <= 1.2)}")
    live = steps["spiderwire-58in"]["dt"] / steps["spiderwire-58in"]["twin"]
    print(f"the rig's live twin (spiderwire-58in): {live:5.1f}x  goal >= 150x {verdict(live >= 150)}")
    print(f"[{time.perf_counter() - t_start:.0f} s; load average {os.getloadavg()[0]:.1f}]")


if __name__ == "__main__":
    main()
