"""Speed-control figures on the simulated rig (default noise and tether load, one tach
marker per revolution), against issue 5's goals:
  holds 12..25 rad/s: RMS speed error <= 0.1 % of setpoint (virtual time)
  step 12 -> 25 rad/s: settles within 2 % in <= 1.5 s, overshoot <= 2 % (virtual time)
  the same step with the real firmware in simavr, in real time
Speeds are judged on the plant's true speed; the tach's revolution averages are shown too.
Both the exact model of the simulated motor and the one `rigd identify` finds are used.
Run: python bench/bench_speed_control.py [--hold-s 25] [--no-fil]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rigd.control.loop import LoopSettings
from rigd.control.model import MotorModel
from rigd.schedule.model import load_schedule
from rigd.service.identify import identify
from rigd.service.engine import run_schedule
from rigd.service.runner import SimSession
from rigd.sim_command import make_device
from sim.plant import MotorParams


def schedule(text: str):
    f = Path(tempfile.mkdtemp()) / "s.toml"
    f.write_text(text)
    return load_schedule(f)


def holds(hold_s: float) -> str:
    body = 'name = "holds"\n'
    for w in range(12, 26):
        body += (f'[[segment]]\nkind = "settle"\nspeed_rad_s = {w}\ntolerance_frac = 0.005\nmin_s = 3\n'
                 f'timeout_s = 60\n[[segment]]\nkind = "hold"\nspeed_rad_s = {w}\nduration_s = {hold_s}\n')
    return body


STEP = ('name = "step"\n[[segment]]\nkind = "settle"\nspeed_rad_s = 12\ntolerance_frac = 0.005\nmin_s = 3\n'
        'timeout_s = 60\n[[segment]]\nkind = "hold"\nspeed_rad_s = 12\nduration_s = 3\n'
        '[[segment]]\nkind = "step"\nto_rad_s = 25\nduration_s = 6\n')


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hold-s", type=float, default=25.0)
    ap.add_argument("--no-fil", action="store_true")
    args = ap.parse_args()
    exact = MotorModel.from_plant_params(MotorParams())
    device, _ = make_device(False)
    identified, _ = identify(SimSession(device))
    print(f"identified model: A={identified.a_duty_per_rad_s:.5f} (exact {exact.a_duty_per_rad_s:.5f}), "
          f"B={identified.b_duty:.4f} ({exact.b_duty:.4f}), tau={identified.tau_s:.3f} s ({exact.tau_s:.3f})")
    for label, model in (("exact model", exact), ("identified model", identified)):
        device, _ = make_device(False)
        t0 = time.perf_counter()
        r = run_schedule(schedule(holds(args.hold_s)), SimSession(device), LoopSettings(model=model))
        wall = time.perf_counter() - t0
        worst = 0.0
        print(f"\nholds, virtual rig, {label} ({wall:.1f} s wall for {r['loop'].time_s:.0f} s):")
        print(f"{'rad/s':>6} {'true RMS %':>10} {'tach RMS %':>10}")
        for seg in r.segments:
            if seg["kind"] != "hold":
                continue
            sp = seg["setpoint_rad_s"]
            t, m = 100 * seg["true_rms_error_rad_s"] / sp, 100 * seg["rms_error_rad_s"] / sp
            worst = max(worst, t)
            print(f"{sp:6.0f} {t:10.4f} {m:10.4f}")
        print(f"worst true RMS {worst:.4f} % (goal <= 0.1 %)")
        device, _ = make_device(False)
        step = run_schedule(schedule(STEP), SimSession(device), LoopSettings(model=model)).segments[-1]
        print(f"step 12->25, virtual rig, {label}: settle {step['true_settle_s']:.2f} s (tach {step['settle_s']:.2f} s), "
              f"overshoot {100 * step['true_overshoot_frac']:.2f} % (goals <= 1.5 s, <= 2 %)")
    if not args.no_fil:
        device, _ = make_device(True)
        t0 = time.perf_counter()
        step = run_schedule(schedule(STEP), SimSession(device, speedup=1.0), LoopSettings(model=exact)).segments[-1]
        print(f"\nstep 12->25, firmware in simavr, real time ({time.perf_counter() - t0:.1f} s wall): settle "
              f"{step['true_settle_s']:.2f} s (tach {step['settle_s']:.2f} s), overshoot "
              f"{100 * step['true_overshoot_frac']:.2f} %, after settling true RMS "
              f"{100 * step['true_rms_error_rad_s'] / 25:.4f} %")


if __name__ == "__main__":
    main()
