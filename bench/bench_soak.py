"""Soak: the daemon's service (rigd.service.scheduler.RigService, its loop thread, as
`rigd serve` runs it) in virtual time for hours with recording on: run folder, segmented
.rrd + .tlog under a disk budget, and the live view served over gRPC. Each virtual hour one
job (a schedule of ramps and holds, 12..25 rad/s, ~45 min), a stop, then idle until the
hour is up. RSS is sampled every virtual minute; printed at each hour, with the spread
(max - min) after the first hour. Goal (issue 11 item 8): flat within 50 MB.

The control loop keeps an hour of Samples and edges (`ControlLoop.samples` / `.edges`,
bounded deques since c5d96fd; unbounded lists before, ~125 MB an hour): that history fills
in the first hour and is part of the plateau. `--trim` empties them between jobs instead
(no segment reads them there), to see the rest alone.

Run: python bench/bench_soak.py [--hours 6] [--budget-mb 256] [--twin russell-anderson-1977]
"""
from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

from rigd.control.loop import LoopSettings
from rigd.control.model import MotorModel
from rigd.record.run_folder import RunFolder, recording_files, recordings_bytes
from rigd.service.recorded import RecordedRun
from rigd.service.runner import SimSession
from rigd.service.scheduler import RigService
from rigd.sim_command import make_device
from sim.plant import MotorParams


def job_schedule(minutes: float) -> str:
    speeds = (12, 15, 18, 21, 25)
    hold_s = minutes * 60 / len(speeds) - 5
    body = 'name = "soak job"\nmax_speed_rad_s = 30\n'
    for w in speeds:
        body += (f'[[segment]]\nkind = "ramp"\nto_rad_s = {w}\nduration_s = 5\n'
                 f'[[segment]]\nkind = "hold"\nspeed_rad_s = {w}\nduration_s = {hold_s:g}\n'
                 f'[[segment]]\nkind = "mark"\ntext = "{w} rad/s held"\n')
    return body


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hours", type=float, default=6.0, help="virtual hours (default 6)")
    ap.add_argument("--job-minutes", type=float, default=45.0, help="job length each hour (default 45)")
    ap.add_argument("--budget-mb", type=float, default=256.0, help="recording budget (default 256)")
    ap.add_argument("--twin", default=None, help="a lockstep twin preset (default none: ~4x slower)")
    ap.add_argument("--no-serve", action="store_true", help="no gRPC live view")
    ap.add_argument("--trim", action="store_true", help="empty ControlLoop.samples/.edges between jobs")
    ap.add_argument("--dir", help="keep the run folder here (default: a temporary directory)")
    ap.add_argument("--json", action="store_true", help='also print {"hours": [{"hour", "rss_mb", '
                    '"hold_rms_rad_s", ...}], ...} with the goals, as the last line')
    args = ap.parse_args()

    root = Path(args.dir or tempfile.mkdtemp(prefix="rigd-soak-"))
    proc = psutil.Process()
    rss = lambda: proc.memory_info().rss / 2 ** 20          # noqa: E731
    print(f"soak: {args.hours:g} h virtual, job {args.job_minutes:g} min/h, budget {args.budget_mb:g} MB, "
          f"twin {args.twin or 'none'}, live view {'off' if args.no_serve else 'on'}, "
          f"loop history {'trimmed between jobs' if args.trim else 'kept (bounded by the loop)'}; RSS at start {rss():.1f} MB",
          flush=True)
    folder = RunFolder(root, "soak", {"bench": "soak"})
    device, _ = make_device(False)
    session = SimSession(device, tlog=folder.tlog)                 # speedup None: as fast as it goes
    twin = None
    if args.twin:
        from rigd.twin.lockstep import LockstepTwin
        from rigd.twin.presets import load_twin_config
        twin = LockstepTwin(load_twin_config(args.twin), threaded=False)
    recorded = RecordedRun(folder, twin, None if args.no_serve else free_port(), link_summary=session.link.summary)
    recorded.budget_mb = args.budget_mb
    settings = LoopSettings(model=MotorModel.from_plant_params(MotorParams()))
    service = RigService(session, settings, recorded)              # threaded: the daemon's loop thread
    service.job_wait_s = 1e6
    loop_thread = threading.Thread(target=service.run, name="rigd-loop", daemon=True)
    loop_thread.start()

    samples: list[tuple[float, float]] = []                        # (virtual h, RSS MB)
    stop_sampling = threading.Event()

    def sampler():
        next_t = 0.0
        while not stop_sampling.is_set():
            t = session.clock() / 3600
            if t >= next_t:
                samples.append((t, rss()))
                next_t = t + 1 / 60
            time.sleep(0.05)

    threading.Thread(target=sampler, daemon=True).start()
    sched = job_schedule(args.job_minutes)
    wall0 = time.perf_counter()
    hours = int(round(args.hours))
    per_hour: list[dict] = []
    for hour in range(hours):
        t_hour = session.clock()
        reply = service.handle({"cmd": "run", "schedule": sched})
        if not reply.get("ok"):
            print(f"hour {hour + 1}: job failed: {reply.get('error')}", file=sys.stderr)
            return 1
        stop = service.handle({"cmd": "stop"})
        if not stop.get("ok"):
            print(f"hour {hour + 1}: stop failed: {stop}", file=sys.stderr)
            return 1
        if args.trim:
            service.loop.samples.clear()                          # no segment is running now
            service.loop.edges.clear()
        while session.clock() - t_hour < 3600:                     # idle to the hour
            time.sleep(0.05)
        seg = reply["segments"][1]
        per_hour.append({"hour": hour + 1, "rss_mb": round(rss(), 1),
                         "hold_rms_rad_s": seg["true_rms_error_rad_s"],
                         "recordings_mb": round(recordings_bytes(folder.path) / 2 ** 20, 1),
                         "status_ms": status_ms(service)})
        print(f"hour {hour + 1}: RSS {rss():6.1f} MB  recordings {recordings_bytes(folder.path) / 2 ** 20:6.1f} MB "
              f"in {len(recording_files(folder.path))} .rrd  hold {seg['setpoint_rad_s']:g} rad/s true RMS "
              f"{seg['true_rms_error_rad_s']:.2e}  wall {time.perf_counter() - wall0:6.0f} s", flush=True)
    stop_sampling.set()
    service.shutdown()
    loop_thread.join(30)
    recorded.close("completed")
    meta = json.loads((folder.path / "run.json").read_text())
    after = [m for t, m in samples if t >= min(1.0, args.hours / 2)]
    print(f"RSS after hour 1: min {min(after):.1f} max {max(after):.1f} MB, max-min {max(after) - min(after):.1f} MB "
          f"(goal <= 50); over the whole soak {min(m for _, m in samples):.1f}..{max(m for _, m in samples):.1f} MB")
    first = per_hour[0]["hold_rms_rad_s"]
    worst = max(h["hold_rms_rad_s"] for h in per_hour)
    spread = max(after) - min(after)
    print(f"hold RMS: hour 1 {first:.3e}, worst {worst:.3e} rad/s ({worst / first:.2f}x; goal <= 1.5x); "
          f"status answered in at most {max(h['status_ms'] for h in per_hour):.1f} ms (goal <= 100)")
    print(f"recordings: {meta['recordings_mb']} MB kept in {len(meta['segments'])} segments, "
          f"{meta['segments_removed']} removed (budget {args.budget_mb:g} MB); dropped samples "
          f"{meta['recording_dropped']}; folder {folder.path}")
    if args.json:
        print(json.dumps({"hours": per_hour, "rss_spread_after_hour_1_mb": round(spread, 1),
                          "hold_rms_ratio_worst_to_hour_1": round(worst / first, 3),
                          "recordings_mb": meta["recordings_mb"], "budget_mb": args.budget_mb,
                          "goals": {"rss_spread_mb": 50, "hold_rms_ratio": 1.5, "status_ms": 100}}))
    return 0


def status_ms(service) -> float:
    """The slowest of 20 `status` calls, ms (from this thread, as a client's handler asks)."""
    worst = 0.0
    for _ in range(20):
        t0 = time.perf_counter()
        service.status()
        worst = max(worst, time.perf_counter() - t0)
    return round(worst * 1e3, 2)


if __name__ == "__main__":
    sys.exit(main())
