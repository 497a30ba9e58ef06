"""`rigd run`'s memory over a long schedule (issue 22 item 2): the real command, as a
subprocess, in virtual time (`--sim --speedup max`), recording and the default twin on, on a
schedule of --hours of ramps (30 s) and holds (--hold-min, 12..25 rad/s and back). Its RSS
(/proc/PID/status VmRSS) is sampled every --every s of wall time; the schedule's virtual time
is read from the segment lines rigd prints ("| elapsed ..."). Printed: RSS after the first
segment and at each quarter of the schedule, the growth after the first quarter (the most
RSS between the first quarter and the schedule's end, minus RSS at the first quarter) beside
the goal, and the peak including the close. With --json also one JSON object.

Goal: <= 50 MB of growth after the first quarter of an hour; flat over 24 virtual hours.

Run: python bench/bench_run_memory.py [--hours 1] [--hold-min 4.5] [--twin-preset NAME] [--json]
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

GOAL_MB = 50.0
SPEEDS = (12, 15, 18, 21, 25, 22, 19, 16, 13)
RAMP_S = 30.0
ELAPSED = re.compile(r"\| elapsed (?:(\d+) min )?([\d.]+) s")


def schedule(hours: float, hold_min: float) -> str:
    """Ramps and holds, up and down 12..25 rad/s, to `hours` in all."""
    total, t, i = hours * 3600.0, 0.0, 0
    body = f'name = "memory bench {hours:g} h"\nmax_speed_rad_s = 30\n'
    while total - t > 1.0:
        w = SPEEDS[i % len(SPEEDS)]
        i += 1
        ramp = min(RAMP_S, total - t)
        body += f'[[segment]]\nkind = "ramp"\nto_rad_s = {w}\nduration_s = {ramp:g}\n'
        t += ramp
        hold = min(hold_min * 60.0, total - t)
        if hold >= 1.0:
            body += f'[[segment]]\nkind = "hold"\nspeed_rad_s = {w}\nduration_s = {hold:g}\n'
            t += hold
    return body


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (FileNotFoundError, ProcessLookupError):
        pass
    return None


def rigd_command() -> str:
    beside = Path(sys.executable).with_name("rigd")      # the venv's entry point
    return str(beside) if beside.exists() else "rigd"


def at_wall(progress: list[tuple[float, float]], virtual_s: float) -> float | None:
    """The wall time (s since start) at which the schedule reached `virtual_s`, interpolated
    between the segment lines' (wall, elapsed) points."""
    prev = (0.0, 0.0)
    for wall, virt in progress:
        if virt >= virtual_s:
            w0, v0 = prev
            return w0 + (wall - w0) * (virtual_s - v0) / max(virt - v0, 1e-9)
        prev = (wall, virt)
    return None


def rss_at(samples: list[tuple[float, float]], wall: float) -> float:
    """The first RSS sample at or after `wall` (else the last)."""
    return next((r for w, r in samples if w >= wall), samples[-1][1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hours", type=float, default=1.0, help="virtual hours of schedule (default 1)")
    ap.add_argument("--hold-min", type=float, default=4.5, help="each hold's minutes (default 4.5)")
    ap.add_argument("--twin-preset", help="rigd run's --twin-preset (default: rigd run's own default)")
    ap.add_argument("--every", type=float, default=2.0, help="RSS sample period, wall s (default 2)")
    ap.add_argument("--runs-dir", help="keep the run folder here (default: a temporary directory)")
    ap.add_argument("--json", action="store_true", help="also print one JSON object")
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="rigd-run-memory-"))
    sched = tmp / "schedule.toml"
    sched.write_text(schedule(args.hours, args.hold_min))
    total_s = args.hours * 3600.0
    cmd = [rigd_command(), "run", str(sched), "--sim", "--speedup", "max", "--json",
           "--runs-dir", args.runs_dir or str(tmp / "runs")]
    if args.twin_preset:
        cmd += ["--twin-preset", args.twin_preset]
    print(f"run memory: {args.hours:g} h of ramps and holds ({args.hold_min:g} min), "
          f"twin {args.twin_preset or 'default'}: {' '.join(cmd)}", flush=True)

    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    progress: list[tuple[float, float]] = []          # (wall s, schedule elapsed s) per segment
    err_tail: list[str] = []

    def read_stderr():
        for line in proc.stderr:
            m = ELAPSED.search(line)
            if m:
                progress.append((time.monotonic() - t0, 60.0 * int(m.group(1) or 0) + float(m.group(2))))
            err_tail[:] = (err_tail + [line.rstrip()])[-5:]

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    out: list[str] = []
    writer = threading.Thread(target=lambda: out.append(proc.stdout.read()), daemon=True)
    writer.start()
    samples: list[tuple[float, float]] = []
    next_print = 0.25
    while proc.poll() is None:
        r = rss_mb(proc.pid)
        if r is not None:
            samples.append((time.monotonic() - t0, r))
        done = progress[-1][1] / total_s if progress else 0.0
        while samples and done >= next_print - 1e-3:
            print(f"  {next_print:4.0%} of the schedule, {samples[-1][0]:6.0f} s wall: RSS {samples[-1][1]:.1f} MB",
                  flush=True)
            next_print += 0.25
        time.sleep(args.every)
    reader.join(5)
    writer.join(5)
    wall = time.monotonic() - t0
    if proc.returncode != 0 or not samples:
        print(f"rigd run exited {proc.returncode}: {' | '.join(err_tail)}", file=sys.stderr)
        return 1
    try:
        result = json.loads(out[0]) if out else {}
    except json.JSONDecodeError:
        result = {}

    quarters = {}
    for q in (0.25, 0.5, 0.75, 1.0):
        w = at_wall(progress, q * total_s - 1.0)
        quarters[f"{q:.0%}"] = round(rss_at(samples, w), 1) if w is not None else None
    w1, wend = at_wall(progress, 0.25 * total_s - 1.0), at_wall(progress, total_s - 1.0) or wall
    after = [r for w, r in samples if w1 is not None and w1 <= w <= wend]
    growth = round(max(after) - rss_at(samples, w1), 1) if after else None
    peak = round(max(r for _, r in samples), 1)
    rrd = Path(result["run_folder"]) / "run.rrd" if result.get("run_folder") else None
    report = {"hours": args.hours, "hold_min": args.hold_min, "twin_preset": args.twin_preset or "default",
              "wall_s": round(wall, 1), "status": result.get("status"),
              "rss_first_segment_mb": round(rss_at(samples, progress[0][0]), 1) if progress else None,
              "rss_quarters_mb": quarters, "growth_after_first_quarter_mb": growth, "goal_mb": GOAL_MB,
              "within_goal": growth is not None and growth <= GOAL_MB, "rss_peak_with_close_mb": peak,
              "rrd_mb": round(rrd.stat().st_size / 2 ** 20, 1) if rrd and rrd.exists() else None,
              "samples": len(samples)}
    print(f"RSS: {report['rss_first_segment_mb']} MB after the first segment; " +
          ", ".join(f"{k} {v} MB" for k, v in quarters.items()) + f" of the schedule; peak {peak} MB with the close")
    print(f"growth after the first quarter: {growth} MB (goal <= {GOAL_MB:g} MB: "
          f"{'met' if report['within_goal'] else 'NOT met'}); {wall:.0f} s wall, run {report['status']}, "
          f"run.rrd {report['rrd_mb']} MB")
    if args.json:
        print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
