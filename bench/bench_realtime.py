"""The real-time port path, measured: the 100 Hz control loop of this process over a pty
to a simulated rig served by another process in real time (`sim.pty_server.serve_pty`, as
`rigd sim --realtime` does), for the virtual rig and for the firmware in simavr (FIL).
Printed, in one run:

  (a) edge-to-command latency, MCU clock, p50/p99/max: for each tach edge, the MCU time at
      which the first SET_DUTY computed from telemetry carrying that edge arrived at the
      device, minus the edge's own time (telemetry last_edge_ticks). The device process
      wraps the device's write() and logs each RIG_COMMAND's arrival on the device clock;
      this process logs which telemetry (edge count, edge time) each command came from.
  (b) loop jitter: the host's tick period (wake-up to wake-up), p50/p99/max.
  (c) true RMS speed error of holds at 12, 18 and 25 rad/s (each after a settle within
      0.5 % for 3 s), from the plant's own speed logged by the device process, beside the
      same holds in virtual time (lockstep SimSession, in process), with the ratio.
      Goal (issue 11): real time within 2x of virtual time.

Needs the FIL built: make -C firmware PYTHON=.venv/bin/python && make -C sim/fil
Run: python bench/bench_realtime.py [--quick] [--hold-s 25] [--no-fil]
(--serve-device is the device process's own entry point.)
"""
from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rigd.control.loop import ControlLoop, LoopSettings, RunAborted
from rigd.control.model import MotorModel
from rigd.link import rigd_mavlink as mav
from rigd.link.link import LinkError
from rigd.schedule.model import Hold, Settle
from rigd.service.runner import PortSession, SimSession

SPEEDS = (12.0, 18.0, 25.0)
TICKS_PER_S = 2e6                        # telemetry last_edge_ticks (both devices)


# ------------------------------------------------------------------ the device process
def serve_device(kind: str, link: str, log: str) -> int:
    from rigd.sim_command import make_device
    from sim.pty_server import serve_pty
    device, _ = make_device(kind == "fil")
    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    commands: list[tuple[int, float]] = []      # (seq, device time at arrival) of each SET_DUTY
    speeds: list[tuple[float, float]] = []      # (device time, plant speed) every 10 ms
    tel_offsets: list[float] = []               # device time at read-out minus telemetry time_us
    out_parser = mav.MAVLink(None)
    out_parser.robust_parsing = True
    write, slice_, read = device.write, device.slice, device.read
    n = [0]

    def logged_write(data: bytes) -> None:
        t = device.time_s
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == "RIG_COMMAND" and m.command == mav.RIG_CMD_SET_DUTY:
                commands.append((m.seq, t))
        write(data)

    def logged_slice() -> None:
        slice_()
        n[0] += 1
        if n[0] % 10 == 0:
            speeds.append((device.time_s, device.plant.omega_rad_s))

    def logged_read() -> bytes:
        out = read()
        if out and len(tel_offsets) < 5000:
            for m in out_parser.parse_buffer(out) or []:
                if m.get_type() == "RIG_TELEMETRY":
                    tel_offsets.append(device.time_s - m.time_us / 1e6)
        return out

    device.write, device.slice, device.read = logged_write, logged_slice, logged_read
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    try:
        serve_pty(device, link, realtime=True, stop=lambda: bool(stopping))
    finally:
        Path(log).write_text(json.dumps({"commands": commands, "speeds": speeds, "tel_offsets": tel_offsets}))
        getattr(device, "close", lambda: None)()
    return 0


# ------------------------------------------------------------------ this process
class TimedPortSession(PortSession):
    def __init__(self, port):
        super().__init__(port)
        self.wakeups: list[float] = []

    def advance(self, dt):
        super().advance(dt)
        self.wakeups.append(time.perf_counter())


def settings() -> LoopSettings:
    from sim.plant import MotorParams
    return LoopSettings(model=MotorModel.from_plant_params(MotorParams()))


def run_holds(loop: ControlLoop, hold_s: float) -> list[dict]:
    """Settle then hold at each speed; the hold's window on the MCU clock and its samples."""
    out = []
    for i, w in enumerate(SPEEDS):
        loop.run_segment(2 * i, f"{i}.settle", Settle(kind="settle", speed_rad_s=w, tolerance_frac=0.005,
                                                       min_s=3, timeout_s=60))
        held: list = []
        loop.on_sample, t0 = held.append, loop.est.t
        loop.run_segment(2 * i + 1, f"{i}.hold", Hold(kind="hold", speed_rad_s=w, duration_s=hold_s))
        loop.on_sample = None
        out.append({"speed": w, "t0": t0, "t1": loop.est.t, "samples": held})
    return out


def rms(values, sp) -> float:
    v = np.asarray(values, dtype=float)
    return float(np.sqrt(np.mean((v - sp) ** 2)))


def virtual_time(fil: bool, hold_s: float) -> list[float]:
    from rigd.sim_command import make_device
    device, _ = make_device(fil)
    session = SimSession(device)
    loop = ControlLoop(session, settings())
    try:
        loop.start()
        holds = run_holds(loop, hold_s)
        loop.stop("done")
    finally:
        session.close()
    return [rms([s.true for s in h["samples"]], h["speed"]) for h in holds]


def real_time(kind: str, hold_s: float, tmp: Path) -> dict:
    link, log = tmp / f"{kind}.pty", tmp / f"{kind}.json"
    server = subprocess.Popen([sys.executable, __file__, "--serve-device", kind, "--link", str(link),
                               "--log", str(log)], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while not link.exists():
            if server.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"{kind}: the device process did not serve: {server.stderr.read()}")
            time.sleep(0.05)
        session = TimedPortSession(str(link))
        loop = ControlLoop(session, settings())
        sent: list[tuple[int, int, int]] = []         # (seq, edge_count, last_edge_ticks) of each SET_DUTY
        send = session.link.send_command

        def logged_send(command, *a, **kw):
            seq = send(command, *a, **kw)
            tel = loop._last_tel                       # the telemetry this tick's duty came from
            if command == mav.RIG_CMD_SET_DUTY and tel is not None:
                sent.append((seq, tel.edge_count, tel.last_edge_ticks))
            return seq

        session.link.send_command = logged_send
        try:
            loop.start()
            i0 = len(session.wakeups)
            holds = run_holds(loop, hold_s)
            periods = np.diff(session.wakeups[i0:]) * 1e3
            loop.stop("done")
        finally:
            session.close()
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(20)
        except subprocess.TimeoutExpired:
            server.kill()
    dev = json.loads(log.read_text())
    arrival = {}
    for seq, t in dev["commands"]:
        arrival.setdefault(seq, t)                     # a seq reused after 2^n wraps: first one
    lat, seen = [], set()
    for seq, count, ticks in sent:                     # send order
        if count and count not in seen and seq in arrival:
            seen.add(count)
            lat.append((arrival[seq] - ticks / TICKS_PER_S) * 1e3)
    speeds = np.asarray(dev["speeds"])
    rt_rms = []
    for h in holds:
        m = (speeds[:, 0] >= h["t0"]) & (speeds[:, 0] <= h["t1"])
        rt_rms.append(rms(speeds[m, 1], h["speed"]))
    lat = np.asarray(lat)
    return {"latency_ms": lat, "periods_ms": periods, "rms": rt_rms, "edges": len(lat),
            "clock_offset_ms": float(np.median(dev["tel_offsets"]) * 1e3) if dev["tel_offsets"] else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hold-s", type=float, default=25.0)
    ap.add_argument("--quick", action="store_true", help="5 s holds")
    ap.add_argument("--no-fil", action="store_true")
    ap.add_argument("--serve-device", choices=("virtual", "fil"), help=argparse.SUPPRESS)
    ap.add_argument("--link", help=argparse.SUPPRESS)
    ap.add_argument("--log", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve_device:
        return serve_device(args.serve_device, args.link, args.log)
    hold_s = 5.0 if args.quick else args.hold_s
    tmp = Path(tempfile.mkdtemp(prefix="rigd-bench-rt-"))
    kinds = ("virtual",) if args.no_fil else ("virtual", "fil")
    print(f"real-time port path, holds of {hold_s:g} s at {', '.join(f'{w:g}' for w in SPEEDS)} rad/s "
          f"(each after a settle within 0.5 % for 3 s)", flush=True)
    for kind in kinds:
        name = "virtual rig" if kind == "virtual" else "FIL (firmware in simavr)"
        w0 = time.perf_counter()
        vt = virtual_time(kind == "fil", hold_s)
        w1 = time.perf_counter()
        for attempt in range(1, 4):        # a busy shared machine can starve the loop into a trip
            try:
                rt = real_time(kind, hold_s, tmp)
                break
            except (RunAborted, LinkError) as exc:
                print(f"{name}: real-time try {attempt} tripped: {exc}", flush=True)
        else:
            print(f"{name}: no real-time figures (tripped 3 times)")
            continue
        w2 = time.perf_counter()
        lat, per = rt["latency_ms"], rt["periods_ms"]
        print(f"\n== {name}  (virtual time {w1 - w0:.0f} s wall, real time {w2 - w1:.0f} s wall)")
        if len(lat):
            print(f"edge-to-command latency (MCU clock): p50 {np.percentile(lat, 50):.2f} ms  p99 "
                  f"{np.percentile(lat, 99):.2f} ms  max {lat.max():.2f} ms  min {lat.min():.2f} ms  "
                  f"over {rt['edges']} edges (device clock - telemetry clock {rt['clock_offset_ms']:.3f} ms)")
        print(f"loop period (host): p50 {np.percentile(per, 50):.3f} ms  p99 {np.percentile(per, 99):.3f} ms  "
              f"max {per.max():.3f} ms  (jitter p99 {np.percentile(np.abs(per - 10.0), 99):.3f} ms)")
        print("hold      true RMS error: virtual time    real time     ratio")
        for w, v, r in zip(SPEEDS, vt, rt["rms"]):
            print(f"{w:5.1f} rad/s         {v:.3e} ({v / w * 100:.4f} %)  {r:.3e} ({r / w * 100:.4f} %)  "
                  f"{r / v:5.2f}x{'' if r <= 2 * v else '  (over the 2x goal)'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
