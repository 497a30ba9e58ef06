"""Live, in real time: the 100 Hz control loop over a pty to the simulated rig (a separate
`rigd sim --realtime` process), with the lockstep twin in its thread and the recording on.
Prints the loop-period jitter and the CPU use of the controlling process, for the 5-link
and the rig's line (36 links since issue 24; the goals were set for its 29). Goals (issue 6):
jitter p99 <= 1 ms; CPU <= 30 % of one core (5-link); the rig's line still real time (no lag
events, no restart) with at least 5x headroom (issue 12).
Run: python bench/bench_live.py [--seconds 20]
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rigd.control.loop import ControlLoop, LoopSettings
from rigd.control.model import MotorModel
from rigd.record.run_folder import RunFolder
from rigd.schedule.model import Hold, Ramp
from rigd.service.recorded import RecordedRun
from rigd.service.runner import PortSession
from rigd.twin.lockstep import LockstepTwin
from rigd.twin.presets import load_twin_config
from sim.plant import MotorParams


class TimedPortSession(PortSession):
    def __init__(self, port):
        super().__init__(port)
        self.wakeups: list[float] = []

    def advance(self, dt):
        super().advance(dt)
        self.wakeups.append(time.perf_counter())


def measure(preset: str, seconds: float, tmp: Path) -> dict:
    link = tmp / f"{preset}.pty"
    sim = subprocess.Popen([sys.executable, "-m", "rigd.cli", "sim", "--link", str(link), "--realtime"],
                           stderr=subprocess.DEVNULL)
    try:
        while not link.exists():
            time.sleep(0.05)
        session = TimedPortSession(str(link))
        cfg = load_twin_config(preset)
        twin = LockstepTwin(cfg, threaded=True)
        rec = RecordedRun(RunFolder(tmp / "runs", preset, {}), twin)
        loop = ControlLoop(session, LoopSettings(model=MotorModel.from_plant_params(MotorParams())),
                           on_sample=rec.on_sample, on_event=rec.on_event)
        loop.start()
        loop.run_segment(0, "1", Ramp(kind="ramp", to_rad_s=14.0, duration_s=3.0))
        session.wakeups.clear()
        cpu0, wall0, busy0 = time.process_time(), time.perf_counter(), twin.busy_s
        loop.run_segment(1, "2", Hold(kind="hold", speed_rad_s=14.0, duration_s=seconds))
        cpu, wall, busy = time.process_time() - cpu0, time.perf_counter() - wall0, twin.busy_s - busy0
        loop.stop("done")
        rec.close("completed")
        session.close()
    finally:
        sim.terminate()
        sim.wait(5)
    periods = np.diff(session.wakeups) * 1e3
    dev = np.abs(periods - 10.0)
    return {"preset": preset, "ticks": len(periods), "period_ms_mean": periods.mean(),
            "jitter_ms_p99": float(np.percentile(dev, 99)), "jitter_ms_max": float(dev.max()),
            "cpu_pct_of_one_core": 100 * cpu / wall, "twin_busy_pct": 100 * busy / wall,
            "twin_lag_events": twin.lag_events, "twin_resets": twin.resets}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    print(f"{'twin':24} {'ticks':>6} {'period ms':>9} {'jitter p99 ms':>13} {'max ms':>7} "
          f"{'CPU % core':>10} {'twin busy %':>11} {'headroom':>8} {'lag':>4} {'resets':>6}")
    for preset in ("russell-anderson-1977", "spiderwire-58in"):
        r = measure(preset, args.seconds, tmp)
        print(f"{r['preset']:24} {r['ticks']:6d} {r['period_ms_mean']:9.3f} {r['jitter_ms_p99']:13.3f} "
              f"{r['jitter_ms_max']:7.2f} {r['cpu_pct_of_one_core']:10.1f} {r['twin_busy_pct']:11.1f} "
              f"{100 / max(r['twin_busy_pct'], 1e-9):7.1f}x "
              f"{r['twin_lag_events']:4d} {r['twin_resets']:6d}")
    print("goals: jitter p99 <= 1 ms; CPU <= 30 % of one core with the 5-link twin; the rig's line: no lag, "
          "no restart, headroom (real time over the twin's busy share) >= 5x")


if __name__ == "__main__":
    main()
