"""Issue 16's capture goal: two 640x480 streams at 30 fps, each captured and run through
detection, take at most one core, and the 10 ms control loop's jitter does not get worse with
them on, measured side by side in one run.

The streams are ReplayCamera in real time on two generated MJPG videos (a light backdrop, a
dark thin line hanging from a point, a red bead at its end going round a circle-ish path),
each in a CaptureThread with rigd.camera.detect.detect (a placeholder of comparable cv2 work
where detect.py is missing). The control loop is PortSession.advance's: sleep to 0.8 ms
short of the tick, then spin with time.sleep(0), plus a little Python work per tick; its
lateness is the wake-up's delay after the tick's due time.

Cameras off and on alternate in blocks (off, on, off, on, ...) so that load from elsewhere on
the machine falls on both alike. The cameras' CPU is measured on its own (the main thread
asleep), so the loop's spinning is not counted to them; `--process` runs each camera in a
process of its own instead of a thread, for the comparison the choice of a thread rests on.

Measured on this machine (2 CPUs shared with other sessions, load average 1.5-2):
capture + detection of both streams 0.55-0.6 cores (~9.5 ms CPU a frame: 2 ms MJPG decode,
7-8 ms detect), all 60 frames/s kept; the loop's median lateness unchanged (0.03-0.04 ms),
its p99 up from 1.5-4 ms to 4-5.5 ms with cameras on, in threads and processes alike
(CPU contention on 2 cores; see rigd/camera/capture.py for the figures behind its choices).

Run: PYTHONPATH=. .venv/bin/python bench/bench_camera.py [--seconds 10] [--process]"""
from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

W, H, FPS = 640, 480, 30.0
TICK = 0.01
SPIN_S = 0.0008
NICE = [10]                              # --nice, for the camera threads and processes


def make_video(path: Path, seconds: float, phase: float) -> Path:
    import cv2
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (W, H))
    rng = np.random.default_rng(int(phase * 100))
    top = (W // 2, 40)
    for i in range(int(seconds * FPS)):
        a = phase + 2 * math.pi * 0.5 * i / FPS            # 0.5 rev/s in the image
        r = 150 + 20 * math.sin(3 * a)                     # circle-ish
        tip = (int(W / 2 + r * math.cos(a)), int(300 + 60 * math.sin(a)))
        img = np.full((H, W, 3), 215, np.uint8)
        img += rng.integers(0, 12, (H, W, 1), dtype=np.uint8)          # sensor noise, some texture
        mid = ((top[0] + tip[0]) // 2 + 15, (top[1] + tip[1]) // 2)     # a sagging line
        cv2.polylines(img, [np.array([top, mid, tip], np.int32)], False, (40, 40, 40), 2, cv2.LINE_AA)
        cv2.circle(img, tip, 7, (30, 30, 220), -1, cv2.LINE_AA)
        vw.write(img)
    vw.release()
    return path


def detector():
    try:
        from rigd.camera.detect import detect
        return (lambda frame: detect(frame.image)), "rigd.camera.detect.detect"
    except ImportError:
        return placeholder, "placeholder (threshold, morphology, components, HSV inRange)"


def placeholder(frame):
    import cv2
    img = frame.image
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    _, dark = cv2.threshold(gray, float(np.median(gray)) * 0.65, 255, cv2.THRESH_BINARY_INV)
    dark = cv2.morphologyEx(dark, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, _, stats, cents = cv2.connectedComponentsWithStats(dark)
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    bead = cv2.inRange(hsv, (0, 120, 70), (10, 255, 255)) | cv2.inRange(hsv, (170, 120, 70), (180, 255, 255))
    m = cv2.moments(bead, True)
    return (m["m10"] / m["m00"], m["m01"] / m["m00"]) if m["m00"] else None


# ---------------------------------------------------------------- cameras: threads or processes
class ThreadCams:
    def __init__(self, videos, process):
        from rigd.camera.capture import CaptureThread
        from rigd.camera.sources import ReplayCamera
        self.caps = [CaptureThread(ReplayCamera(f"cam{i}", v, realtime=True, loop=True), process=process,
                                   nice=NICE[0], cv_threads=None)
                     for i, v in enumerate(videos)]

    def drain(self):
        return sum(len(c.get_all()) for c in self.caps)

    def frames(self):
        return sum(c.frames for c in self.caps)

    def stop(self):
        for c in self.caps:
            c.stop()
        return [c.stats() for c in self.caps]


def _child(video, q, stop):
    from rigd.camera.sources import ReplayCamera
    os.nice(NICE[0])                                       # as CaptureThread does
    process, _ = detector()
    cam = ReplayCamera("cam", video, realtime=True, loop=True)
    n = 0
    while not stop.is_set():
        f = cam.read()
        r = process(f)
        tip = getattr(r, "tip_px", r)
        q.put((f.index, f.host_s, tip))                    # the small result, not the image
        n += 1
    cam.close()


class ProcessCams:
    def __init__(self, videos, process):
        ctx = mp.get_context("fork")
        self.stop_ev = ctx.Event()
        self.q = ctx.Queue()
        self.procs = [ctx.Process(target=_child, args=(str(v), self.q, self.stop_ev), daemon=True) for v in videos]
        for p in self.procs:
            p.start()
        self.n = 0

    def drain(self):
        k = 0
        while True:
            try:
                self.q.get_nowait()
                k += 1
            except Exception:
                break
        self.n += k
        return k

    def frames(self):
        self.drain()
        return self.n

    def cpu_s(self):
        tot = 0.0
        for p in self.procs:
            try:
                f = Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()
                tot += (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
            except (OSError, IndexError):
                pass
        return tot

    def stop(self):
        self.stop_ev.set()
        self.drain()
        for p in self.procs:
            p.join(2)
            if p.is_alive():
                p.terminate()
        return [{"frames": self.n}]


class RunCams:
    """The whole path a run takes (--camera-run): rigd.camera.run.CameraRun with its capture
    threads, fed each tick with telemetry of an arm at 12 rad/s and the clock mapping, so the
    tick also drains, maps, fits the running phase (on its worker) and records."""

    class _Tel:
        def __init__(self, t, count, ticks):
            self.time_us, self.edge_count, self.last_edge_ticks = int(t * 1e6), count, ticks

    class _Recording:                                      # the recording's queue, not its disk
        def camera(self, *a):
            pass

    def __init__(self, videos, process):
        from rigd.camera.clock import McuClock
        from rigd.camera.render import side_view
        from rigd.camera.run import CameraChannel, CameraRun
        from rigd.camera.sources import ReplayCamera
        cal = side_view(0.2286, 1.4732).calibration("cam")
        channels = [CameraChannel(f"cam{i}", ReplayCamera(f"cam{i}", v, realtime=True, loop=True), cal)
                    for i, v in enumerate(videos)]
        self.run = CameraRun(channels, realtime=True, recording=self._Recording(), mcu_clock=McuClock())
        self.run.start()
        self.t0 = time.monotonic()
        self.n = 0

    def drain(self):
        now = time.monotonic()
        t = now - self.t0
        count = int(t * 12.0 / (2 * math.pi))              # a marker a turn at 12 rad/s
        tel = self._Tel(t, count, int(count * 2 * math.pi / 12.0 * 2e6))
        self.run.on_tick(t, tel, 12.0 * t, now)
        return 0

    def frames(self):
        return sum(ch.capture.frames for ch in self.run.channels)

    def stop(self):
        out = self.run.close()
        return [dict(v, name=k, skipped=v.get("skipped"), fps=v.get("fps"), process_ms=v.get("process_ms"),
                     process_errors=v.get("process_errors")) for k, v in out.items()]


# ---------------------------------------------------------------- the control loop
def control_loop(seconds: float, cams=None) -> np.ndarray:
    """PortSession.advance's tick for `seconds`; each tick also drains the camera queues (as
    the run would) and does a little Python work. Returns each tick's lateness (s)."""
    n = int(seconds / TICK)
    late = np.empty(n)
    acc = 0.0
    nxt = time.perf_counter()
    for i in range(n):
        nxt += TICK
        delay = nxt - time.perf_counter()
        if delay <= 0:
            late[i] = -delay
            nxt = time.perf_counter()
        else:
            if delay > SPIN_S:
                time.sleep(delay - SPIN_S)
            while time.perf_counter() < nxt:
                time.sleep(0)
            late[i] = time.perf_counter() - nxt
        for k in range(200):                               # the controller's own Python work
            acc += k * 1e-9
        if cams is not None:
            cams.drain()
    return late


def cpu_now() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def fmt(late) -> str:
    ms = 1e3 * np.asarray(late)
    return f"median {np.median(ms):.3f} ms, p99 {np.percentile(ms, 99):.3f} ms, max {ms.max():.3f} ms"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0, help="of the loop with cameras on (and as long off)")
    ap.add_argument("--blocks", type=int, default=10, help="alternating off/on blocks each")
    ap.add_argument("--process", action="store_true", help="a process per camera instead of a thread")
    ap.add_argument("--camera-run", action="store_true",
                    help="the cameras as a run has them (rigd.camera.run.CameraRun: drain, clock, running fit)")
    ap.add_argument("--cv-threads", type=int, default=1, help="cv2.setNumThreads (CaptureThread's is 1)")
    ap.add_argument("--nice", type=int, default=10, help="the camera threads' niceness (CaptureThread's is 10)")
    ap.add_argument("--switch-ms", type=float, default=None,
                    help="sys.setswitchinterval: how long a thread that wants the GIL waits (Python: 5 ms)")
    args = ap.parse_args()
    import sys
    import cv2
    if args.switch_ms is not None:
        sys.setswitchinterval(args.switch_ms / 1e3)
    cv2.setNumThreads(args.cv_threads)
    NICE[0] = args.nice
    process, what = detector()
    Cams = ProcessCams if args.process else RunCams if args.camera_run else ThreadCams
    print(f"{os.cpu_count()} CPUs (load average {os.getloadavg()[0]:.2f}), "
          f"cv2 {cv2.__version__} with {cv2.getNumThreads()} threads, "
          f"detection: {what}, cameras in {'processes' if args.process else 'threads'}"
          f"{' (the run path: CameraRun)' if args.camera_run else ''}, "
          f"GIL switch interval {sys.getswitchinterval() * 1e3:g} ms, cameras at nice {args.nice}")
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        videos = [make_video(Path(tmp) / f"cam{i}.avi", 8.0, phase=i * 1.7) for i in range(2)]
        print(f"two {W}x{H} MJPG videos of 8 s at {FPS:g} fps, looped, made in {time.perf_counter() - t:.1f} s")

        # the cameras' own CPU, the main thread asleep
        cams = Cams(videos, process)
        time.sleep(0.5)
        c0, w0, p0 = cpu_now(), time.perf_counter(), getattr(cams, "cpu_s", lambda: 0.0)()
        f0 = cams.frames()
        time.sleep(min(args.seconds, 5.0))
        n = cams.frames() - f0
        cpu = cpu_now() - c0 + getattr(cams, "cpu_s", lambda: 0.0)() - p0
        wall = time.perf_counter() - w0
        stats = cams.stop()
        print(f"capture + detection, 2 streams: {cpu / wall:.3f} cores ({n / wall:.1f} frames/s of "
              f"{2 * FPS:g}; {1e3 * cpu / max(n, 1):.2f} ms CPU a frame)")
        if not args.process:
            for s in stats:                                # (nothing drains meanwhile: drops expected)
                print(f"  {s['name']}: {s['frames']} frames, dropped {s['dropped']}, skipped {s['skipped']}, "
                      f"fps {s['fps']}, process {s['process_ms']} ms/frame, errors {s['process_errors']}")

        off, on = [], []
        block = args.seconds / args.blocks
        cpu_loop = {"off": 0.0, "on": 0.0}
        for b in range(args.blocks):
            c0 = cpu_now()
            off.append(control_loop(block))
            cpu_loop["off"] += cpu_now() - c0
            cams = Cams(videos, process)
            time.sleep(0.3)
            c0, p0 = cpu_now(), getattr(cams, "cpu_s", lambda: 0.0)()
            on.append(control_loop(block, cams))
            cpu_loop["on"] += cpu_now() - c0 + getattr(cams, "cpu_s", lambda: 0.0)() - p0
            cams.stop()
        off, on = np.concatenate(off), np.concatenate(on)
        print(f"control loop ({TICK * 1e3:g} ms tick, {len(off)} ticks each, {args.blocks} alternating blocks), "
              f"tick lateness:")
        print(f"  cameras off: {fmt(off)}   ({cpu_loop['off'] / args.seconds:.2f} cores, the spin included)")
        print(f"  cameras on:  {fmt(on)}   ({cpu_loop['on'] / args.seconds:.2f} cores)")
        ratio = lambda f: f(on) / max(f(off), 1e-9)
        print(f"  on / off: median {ratio(np.median):.2f}, p99 {ratio(lambda x: np.percentile(x, 99)):.2f}, "
              f"max {ratio(np.max):.2f}; ticks > 1 ms late: off {int((off > 1e-3).sum())}, on {int((on > 1e-3).sum())}")


if __name__ == "__main__":
    main()
