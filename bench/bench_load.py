"""The real-time path under CPU load (issue 22 item 3): `rigd run` exactly as a lab user runs
it, beside N busy loops, against the real firmware in simavr (FIL) on a pty in real time.

What runs, per load N:
  - N busy loops (`python -c 'while 1: pass'`, normal priority), killed when the bench ends
    however it ends (Ctrl-C, an exception, SIGTERM; PR_SET_PDEATHSIG even if it is killed);
  - the rig: the FIL served on a pty in real time by bench/bench_realtime.py's device process
    (`--serve-device fil`), which logs the plant's true speed every 10 ms of the device clock
    and every SET_DUTY's arrival;
  - rigd: `rigd run SCHEDULE --port PTY --runs-dir DIR --model MOTOR.toml --camera cam=FOLDER
    --camera-cal cam=CAL`, recording on with the default live twin (spiderwire-58in), and a
    camera: a replayed image folder (640x480 JPEG at 30 fps, the side view of the twin's steady
    whirl rendered by rigd.camera.render, frames linked over and over), so its decode, detect
    and measure work runs in rigd's process as a live camera's would. (The replayed whirl is
    not in step with the rig's arm, so the holds' camera fits are flagged poor: the work is
    what is measured here, not the camera's figures.)
  - the schedule: M minutes (default 10) of holds, a third each at 12, 18 and 25 rad/s, each
    after a settle within 0.5 % for 3 s.

What is measured, from DIR/*/run.json and the device log:
  - completed, or the trip's cause (run.json `status`, `ended`);
  - the loop's tick lateness p99 and max (run.json `tick_lateness`), the ticks over its 50 ms
    warning, and rigd's "host late" warnings on stderr;
  - each hold's RMS speed error: TRUE (the plant's speed from the device log over the hold's
    window) and the tach's (run.json `rms_error_rad_s`). The windows are on the MCU clock:
    run.json's segments end `elapsed_s` after the run's start, which is the first ARMED
    telemetry's time_us in the run's link.tlog (to within a telemetry period: the loop may
    start from the one before it); the FIL's device clock is the MCU's (both count simavr's
    cycles). Checked: the first SET_DUTY must reach the device -0.05..0.2 s from that start
    and each hold's true mean must be within 2 % of its setpoint, else the true figures are
    dropped and the tach's stand (said in the output);
  - how rigd ended: its exit code, and if it died of a signal, faulthandler's stacks (rigd
    is started with PYTHONFAULTHANDLER=1; nothing else differs from a user's command);
  - the scheduling that rigd's and the rig's threads got (read from /proc while they run:
    `rigd run` does not write it into run.json), and the machine's load average.

Goals (issue 22 item 3): the run completes without a trip, p99 tick lateness <= 5 ms, every
hold's RMS within 2x of the quiet run's (--quiet-baseline runs load 0 first).

Needs the FIL built; the bench builds it (rigd.build, as `rigd sim --fil` does) and says
what to install if it cannot (Debian: gcc-avr binutils-avr avr-libc simavr libsimavr-dev),
or by hand: make -C firmware PYTHON=$PWD/.venv/bin/python && make -C sim/fil

Run: python bench/bench_load.py --load N [--minutes M] [--quiet-baseline] [--json]
     python bench/bench_load.py --sweep 0,2,4,6,8 [--minutes M] [--json]   (one run per load)
--json prints one JSON object with every figure on stdout (progress goes to stderr).
"""
from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:                  # sim/ (the plant's parameters) from a checkout
    sys.path.insert(0, str(ROOT))
SPEEDS = (12.0, 18.0, 25.0)
SETTLE = dict(tolerance_frac=0.005, min_s=3, timeout_s=60)
P99_GOAL_MS = 5.0
RMS_RATIO_GOAL = 2.0
CAMERA = "cam"
CAMERA_FPS = 30.0
CAMERA_FRAMES = 10                 # distinct rendered frames (one turn), replayed over and over
ALIGN_S = (-0.05, 0.2)             # the first SET_DUTY's arrival after the run's start: within
TRUE_MEAN_FRAC = 0.02              # a hold's true mean within this of its setpoint: aligned
STDERR_LINES = 8
QUIET_LOAD_AVG = 1.0               # above this before the quiet run: the machine was not quiet
POLICIES = {os.SCHED_OTHER: "normal", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR",
            getattr(os, "SCHED_BATCH", 3): "SCHED_BATCH", getattr(os, "SCHED_IDLE", 5): "SCHED_IDLE"}


def say(*args) -> None:
    print(*args, file=sys.stderr, flush=True)


# ------------------------------------------------------------------ children
_LIBC = ctypes.CDLL(None, use_errno=True)
PR_SET_PDEATHSIG = 1


def _dies_with_us(sig: int):
    """preexec_fn: the child gets `sig` when this process dies, even by SIGKILL."""
    return lambda: _LIBC.prctl(PR_SET_PDEATHSIG, int(sig))


class Children:
    """Every process the bench starts; `close()` ends each (busy loops killed, rigd
    interrupted as a Ctrl-C would, the device process asked to write its log)."""

    def __init__(self):
        self.procs: list[tuple[subprocess.Popen, int]] = []      # (process, polite signal)

    def start(self, cmd, polite=signal.SIGKILL, **kw) -> subprocess.Popen:
        p = subprocess.Popen(list(map(str, cmd)), cwd=ROOT, preexec_fn=_dies_with_us(polite), **kw)
        self.procs.append((p, polite))
        return p

    def end(self, p: subprocess.Popen, polite: int, wait_s: float = 20.0) -> None:
        if p.poll() is None:
            p.send_signal(polite)
            try:
                p.wait(wait_s if polite != signal.SIGKILL else 5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        self.procs = [(q, s) for q, s in self.procs if q is not p]

    def close(self) -> None:
        for p, polite in list(reversed(self.procs)):
            self.end(p, polite)


def start_busy_loops(children: Children, n: int) -> list[subprocess.Popen]:
    return [children.start([sys.executable, "-c", "while 1: pass"], stdin=subprocess.DEVNULL,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(n)]


def rigd_command() -> list[str]:
    """The `rigd` a lab user runs: the script beside this interpreter, else `-m rigd.cli`."""
    script = Path(sys.executable).parent / "rigd"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "rigd.cli"]


# ------------------------------------------------------------------ inputs
def build_fil() -> None:
    from rigd.build import BuildError, prepare_fil
    try:
        prepare_fil(elf_given=False)
    except BuildError as exc:
        sys.exit(f"bench_load: the FIL cannot be built: {exc}\n(by hand: make -C firmware "
                 f"PYTHON=$PWD/.venv/bin/python && make -C sim/fil)")


def write_model(path: Path) -> Path:
    from rigd.control.model import MotorModel
    from sim.plant import MotorParams
    path.write_text(MotorModel.from_plant_params(MotorParams()).to_toml())
    return path


def schedule_toml(minutes: float) -> str:
    hold_s = minutes * 60 / len(SPEEDS)
    out = [f'name = "bench-load {minutes:g} min"']
    for w in SPEEDS:
        out += ["[[segment]]", 'kind = "settle"', f"speed_rad_s = {w:g}",
                *(f"{k} = {v:g}" for k, v in SETTLE.items()),
                "[[segment]]", 'kind = "hold"', f"speed_rad_s = {w:g}", f"duration_s = {hold_s:g}"]
    return "\n".join(out) + "\n"


def longest_run_s(minutes: float) -> float:
    return minutes * 60 + len(SPEEDS) * SETTLE["timeout_s"]


def render_camera(folder: Path, seconds: float) -> tuple[Path, Path]:
    """A replayed camera: CAMERA_FRAMES JPEGs of the side view of the twin's steady whirl over
    one turn (18.85 rad/s at CAMERA_FPS), linked in order for `seconds` at CAMERA_FPS; and
    the side view's exact calibration. Returns (image folder, calibration file)."""
    import cv2
    from rigd.camera.render import Scene, side_view, steady_polyline
    from rigd.twin.presets import load_twin_config
    cfg = load_twin_config("spiderwire-58in", None, [])
    pose = side_view(cfg.tow_radius, cfg.tether.length, fps=CAMERA_FPS)
    omega = 2 * math.pi / CAMERA_FRAMES * CAMERA_FPS
    _, angle, line = steady_polyline(cfg, omega, settle_s=3.0)
    line = np.asarray(line)
    distinct = folder / "distinct"
    distinct.mkdir(parents=True)
    with Scene(pose) as scene:
        for k in range(CAMERA_FRAMES):
            d = 2 * math.pi * k / CAMERA_FRAMES
            c, s = math.cos(d), math.sin(d)
            turned = line @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
            cv2.imwrite(str(distinct / f"{k:02d}.jpg"), scene.render(turned, angle + d),
                        [cv2.IMWRITE_JPEG_QUALITY, 90])
    images = folder / "frames"
    images.mkdir()
    for i in range(int(seconds * CAMERA_FPS)):
        (images / f"f{i:06d}.jpg").symlink_to(distinct / f"{i % CAMERA_FRAMES:02d}.jpg")
    cal = folder / "cam.toml"
    pose.calibration(CAMERA).save(cal)
    return images, cal


# ------------------------------------------------------------------ one run
def thread_scheduling(pid: int) -> dict[int, str]:
    """{thread id: its scheduling in words} of a running process (empty once it is gone)."""
    out = {}
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return out
    for tid in tids:
        try:
            policy = os.sched_getscheduler(tid)
            prio = os.sched_getparam(tid).sched_priority
            nice = os.getpriority(os.PRIO_PROCESS, tid)
        except OSError:
            continue
        name = POLICIES.get(policy, f"policy {policy}")
        out[tid] = f"{name} {prio}" if prio else (name if nice == 0 else f"{name} nice {nice}")
    return out


def keep_raised(seen: dict[int, str], now: dict[int, str]) -> None:
    """Merge a sample in, keeping what each thread was raised to (a loop thread goes back to
    normal as it stops)."""
    for tid, what in now.items():
        if seen.get(tid, "normal") == "normal":
            seen[tid] = what


def summarize_scheduling(seen: dict[int, str]) -> str:
    counts: dict[str, int] = {}
    for what in seen.values():
        counts[what] = counts.get(what, 0) + 1
    return ", ".join(f"{n} {what}" for what, n in sorted(counts.items(), key=lambda kv: kv[0] == "normal")) or "unseen"


def serve_rig(children: Children, tmp: Path) -> tuple[subprocess.Popen, Path, Path]:
    link, log = tmp / "rig.pty", tmp / "device.json"
    err = open(tmp / "device.stderr", "w")
    device = children.start([sys.executable, ROOT / "bench" / "bench_realtime.py", "--serve-device", "fil",
                             "--link", link, "--log", log], polite=signal.SIGTERM,
                            stdout=err, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 30
    while not link.exists():
        if device.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"the device process did not serve: {(tmp / 'device.stderr').read_text()[-500:]}")
        time.sleep(0.05)
    return device, link, log


def run_rigd(children: Children, tmp: Path, link: Path, model: Path, schedule: Path, camera,
             minutes: float, device: subprocess.Popen) -> dict:
    """rigd run to its end; its exit code, stderr and the scheduling its threads got."""
    cmd = [*rigd_command(), "run", schedule, "--port", link, "--runs-dir", tmp / "runs", "--model", model]
    if camera is not None:
        cmd += ["--camera", f"{CAMERA}={camera[0]}", "--camera-cal", f"{CAMERA}={camera[1]}"]
    out, err = open(tmp / "rigd.stdout", "w"), open(tmp / "rigd.stderr", "w")
    env = os.environ | {"PYTHONFAULTHANDLER": "1"}          # a crash's stacks on its stderr
    rigd = children.start(cmd, polite=signal.SIGINT, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=env)
    rigd_threads: dict[int, str] = {}
    device_threads: dict[int, str] = {}
    deadline = time.monotonic() + longest_run_s(minutes) + 120
    while rigd.poll() is None:
        if time.monotonic() > deadline:
            say("bench_load: rigd ran past the schedule's longest: interrupted")
            children.end(rigd, signal.SIGINT)
            break
        keep_raised(rigd_threads, thread_scheduling(rigd.pid))
        keep_raised(device_threads, thread_scheduling(device.pid))
        time.sleep(1.0)
    out.close(), err.close()
    stderr = (tmp / "rigd.stderr").read_text(errors="replace").splitlines()
    return {"exit_code": rigd.returncode, "stderr": stderr,
            "scheduling": {"rigd": summarize_scheduling(rigd_threads),
                           "rig": summarize_scheduling(device_threads)}}


def read_tlog(path: Path):
    """(host time s, message) of every frame in a .tlog (8-byte big-endian us, then a frame)."""
    from rigd.link import rigd_mavlink as mav
    data = path.read_bytes()
    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    p = 0
    while p + 10 <= len(data):
        us, magic = struct.unpack(">Q", data[p:p + 8])[0], data[p + 8]
        if magic == 0xFD:
            n = 12 + data[p + 9] + (13 if data[p + 10] & 1 else 0)
        elif magic == 0xFE:
            n = 8 + data[p + 9]
        else:
            return                                   # not a frame: the log is cut here
        for m in parser.parse_buffer(data[p + 8:p + 8 + n]) or []:
            yield us / 1e6, m
        p += 8 + n


def run_start_mcu(tlog: Path) -> float | None:
    """The run's start on the MCU clock: the first ARMED telemetry's time (the loop's
    estimate starts there at arming, from the latest telemetry when the arm is confirmed,
    and run.json's elapsed_s counts from it; that may be the telemetry just before)."""
    from rigd.link import rigd_mavlink as mav
    for _, m in read_tlog(tlog):
        if m.get_type() == "RIG_TELEMETRY" and m.state == mav.RIG_STATE_ARMED:
            return m.time_us / 1e6
    return None


def true_holds(run: dict, folder: Path, device_log: dict) -> tuple[list[dict], str]:
    """Each hold's true RMS error from the device log's plant speeds over its window, and how
    the clocks were aligned (or why the true figures were dropped)."""
    holds = [s for s in run.get("segments", []) if s.get("kind") == "hold"]
    t0 = run_start_mcu(folder / "link.tlog") if (folder / "link.tlog").exists() else None
    if t0 is None:
        return [], "no ARMED telemetry in the run's link.tlog: true RMS not aligned (tach RMS used)"
    arrivals = [t for _, t in device_log["commands"] if t >= t0 - 1.0]
    lag = (min(arrivals) - t0) if arrivals else math.inf
    if not ALIGN_S[0] <= lag <= ALIGN_S[1]:
        return [], (f"the first SET_DUTY reached the rig {lag:.3f} s after the run's start: clocks not "
                    f"aligned (tach RMS used)")
    speeds = np.asarray(device_log["speeds"], dtype=float)
    out = []
    for s in holds:
        a, b = t0 + s["elapsed_s"] - s["duration_s"], t0 + s["elapsed_s"]
        w = speeds[(speeds[:, 0] >= a) & (speeds[:, 0] <= b), 1]
        sp = s["setpoint_rad_s"]
        if len(w) < 10 or abs(w.mean() - sp) > TRUE_MEAN_FRAC * sp:
            return [], (f"hold at {sp:g} rad/s: the device log's speed over its window does not look like "
                        f"the hold: clocks not aligned (tach RMS used)")
        out.append({"rms": float(np.sqrt(np.mean((w - sp) ** 2))), "mean": float(w.mean()), "samples": len(w)})
    return out, (f"aligned on the MCU clock: run start = first ARMED telemetry (tlog); first SET_DUTY "
                 f"reached the rig {lag * 1e3:+.1f} ms from it")


def crash_report(stderr: list[str]) -> list[str] | None:
    """The fatal error's report on rigd's stderr (faulthandler's stacks), if it died of one."""
    at = next((i for i, line in enumerate(stderr) if line.startswith("Fatal Python error")), None)
    return None if at is None else stderr[at:at + 60]


def camera_figures(cam: dict, run: dict) -> dict:
    """A camera's counts, and the frames a second it got through over the run (a replay
    that falls behind is paced on from where it is: it drops nothing, it slows)."""
    out = {f: cam.get(f) for f in ("frames", "detected", "dropped", "error")}
    run_s = max((s.get("elapsed_s") or 0.0 for s in run.get("segments", [])), default=0.0)
    out["fps"] = round(cam["frames"] / run_s, 1) if run_s and cam.get("frames") is not None else None
    return out


def figures(load: int, run: dict | None, folder: Path | None, device_log: dict | None, rigd: dict,
            load_avg: tuple) -> dict:
    """One run's figures."""
    stderr = rigd["stderr"]
    out = {"load": load, "exit_code": rigd["exit_code"], "load_average_before": [round(x, 2) for x in load_avg],
           "scheduling": rigd["scheduling"],
           "host_late_warnings": sum("warning: host late" in line for line in stderr),
           "stderr_tail": stderr[-STDERR_LINES:], "crash": crash_report(stderr)}
    if run is None:
        return out | {"status": None, "ended": "no run.json", "completed": False, "holds": []}
    lat = run.get("tick_lateness") or {}
    true, alignment = true_holds(run, folder, device_log) if device_log else ([], "no device log")
    holds = []
    for i, s in enumerate(x for x in run.get("segments", []) if x.get("kind") == "hold"):
        holds.append({"setpoint_rad_s": s["setpoint_rad_s"], "duration_s": s["duration_s"],
                      "tach_rms_rad_s": s.get("rms_error_rad_s"),
                      "true_rms_rad_s": true[i]["rms"] if true else None,
                      "true_mean_rad_s": true[i]["mean"] if true else None})
    cams = run.get("cameras") or {}
    completed = run.get("status") == "completed" and rigd["exit_code"] == 0
    return out | {"status": run.get("status"), "ended": run.get("ended"), "completed": completed,
                  "tick_lateness": lat, "holds": holds, "alignment": alignment,
                  "settles": [{"setpoint_rad_s": s["setpoint_rad_s"], "settled": s.get("settled"),
                               "duration_s": s["duration_s"]} for s in run.get("segments", []) if s.get("kind") == "settle"],
                  "twin_lag": run.get("twin_lag"), "twin_skipped_posts": run.get("twin_skipped_posts"),
                  "camera": {k: camera_figures(v, run) for k, v in cams.items()},
                  "recording_dropped": run.get("recording_dropped")}


def one_run(load: int, minutes: float, work: Path, model: Path, schedule: Path, camera) -> dict:
    tmp = work / f"load{load}"
    tmp.mkdir()
    children = Children()
    try:
        load_avg = os.getloadavg()
        start_busy_loops(children, load)
        device, link, log = serve_rig(children, tmp)
        rigd = run_rigd(children, tmp, link, model, schedule, camera, minutes, device)
        children.end(device, signal.SIGTERM)
    finally:
        children.close()
    device_log = json.loads(log.read_text()) if log.exists() else None
    runs = sorted((tmp / "runs").glob("*/run.json"))
    run = json.loads(runs[-1].read_text()) if runs else None
    return figures(load, run, runs[-1].parent if runs else None, device_log, rigd, load_avg)


# ------------------------------------------------------------------ goals and report
def rms_of(hold: dict) -> float | None:
    return hold["true_rms_rad_s"] if hold["true_rms_rad_s"] is not None else hold["tach_rms_rad_s"]


def outcome(r: dict) -> str:
    """The run's end in a few words: completed, the trip's cause, or how rigd died."""
    code = r["exit_code"]
    died = f"rigd died of {signal.Signals(-code).name}" if code is not None and code < 0 else f"rigd exit {code}"
    if r["status"] == "completed":
        return "completed" if code == 0 else f"completed, then {died}"
    if r["status"] is None:
        return f"no run.json ({died})"
    return f"TRIP: {(r['ended'] or r['status']).split(':')[0]}"


def judge(results: list[dict]) -> None:
    """Each run's goals against the first quiet run (load 0), hold by hold where it has the
    hold (a quiet run that tripped leaves the later holds unjudged)."""
    quiet = next((r for r in results if r["load"] == 0), None)
    for r in results:
        p99 = (r.get("tick_lateness") or {}).get("p99_ms")
        ratios = []
        for i, h in enumerate(r["holds"]):
            q = quiet["holds"][i] if quiet and i < len(quiet["holds"]) else None
            mine, base = rms_of(h), (rms_of(q) if q else None)
            h["ratio_to_quiet"] = mine / base if mine is not None and base else None
            if h["ratio_to_quiet"] is not None:
                ratios.append(h["ratio_to_quiet"])
        rms_ok = all(x <= RMS_RATIO_GOAL for x in ratios) if ratios else None
        r["outcome"] = outcome(r)
        r["goals"] = {"completes": r["completed"], "p99_tick_lateness": p99 is not None and p99 <= P99_GOAL_MS,
                      "hold_rms_within_2x_quiet": rms_ok}
        r["meets_goals"] = r["completed"] and all(v is not False for v in r["goals"].values())


def _f(x, fmt="{:.2f}", none="-") -> str:
    return none if x is None else fmt.format(x)


def report(results: list[dict], minutes: float, camera_note: str) -> None:
    print(f"bench_load: rigd run over a pty to the FIL (firmware in simavr) in real time, {minutes:g} min of holds "
          f"at {', '.join(f'{w:g}' for w in SPEEDS)} rad/s; recording + live twin; {camera_note}")
    print(f"machine: {os.cpu_count()} CPUs; load average before each run: "
          + "; ".join(f"load {r['load']}: {r['load_average_before'][0]:.1f}" for r in results))
    quiet = next((r for r in results if r["load"] == 0), None)
    if quiet and quiet["load_average_before"][0] > QUIET_LOAD_AVG:
        print(f"NOTE: the machine was not quiet (load average {quiet['load_average_before'][0]:.1f} before the "
              "quiet run, from other programs): their load is in every figure, the quiet run's too")
    rows = [("busy loops", [str(r["load"]) for r in results], "goal"),
            ("result", [r["outcome"] for r in results], "no trip"),
            ("tick lateness p99 ms", [_f((r.get("tick_lateness") or {}).get("p99_ms"), "{:.1f}") for r in results],
             f"<= {P99_GOAL_MS:g}"),
            ("tick lateness max ms", [_f((r.get("tick_lateness") or {}).get("max_ms"), "{:.1f}") for r in results], ""),
            ("ticks over 50 ms", [_f((r.get("tick_lateness") or {}).get("ticks_over_warn"), "{}") for r in results], ""),
            ("'host late' warnings", [str(r["host_late_warnings"]) for r in results], "")]
    for i, w in enumerate(SPEEDS):
        cells = []
        for r in results:
            h = r["holds"][i] if i < len(r["holds"]) else None
            if h is None:
                cells.append("-")
                continue
            kind = "true" if h["true_rms_rad_s"] is not None else "tach"
            ratio = f" {h['ratio_to_quiet']:.2f}x" if h.get("ratio_to_quiet") is not None else ""
            cells.append(f"{rms_of(h):.4f} {kind}{ratio}")
        rows.append((f"hold {w:g} rad/s RMS rad/s", cells, f"<= {RMS_RATIO_GOAL:g}x quiet"))
    rows.append(("tach RMS (for reference)", [" ".join(_f(h["tach_rms_rad_s"], "{:.4f}") for h in r["holds"]) or "-"
                                              for r in results], ""))
    rows.append(("twin lag p99/max s", [(f"{r['twin_lag']['p99_s']:.3f}/{r['twin_lag']['max_s']:.3f}"
                                         if r.get("twin_lag") else "-") for r in results], ""))
    for name in sorted({k for r in results for k in (r.get("camera") or {})}):
        rows.append((f"camera {name} fps/frames/det.",
                     [(lambda c: f"{_f(c['fps'], '{:.1f}')}/{c['frames']}/{c['detected']}" if c else "-")(
                         (r.get("camera") or {}).get(name)) for r in results], f"of {CAMERA_FPS:g} fps"))
    rows.append(("meets the goals", [("yes" if r["meets_goals"] else "NO") for r in results], ""))
    col = max(len(c) for _, cells, _ in rows for c in cells) + 2
    for label, cells, goal in rows:
        print(f"{label:<30}" + "".join(f"{c:<{col}}" for c in cells) + goal)
    for r in results:
        print(f"\nload {r['load']}: rigd exit {r['exit_code']}, status {r['status']}: {r['ended']}")
        print(f"  scheduling got: rigd's threads {r['scheduling']['rigd']}; the rig's {r['scheduling']['rig']}")
        if r.get("alignment"):
            print(f"  true RMS: {r['alignment']}")
        unsettled = [s["setpoint_rad_s"] for s in r.get("settles", []) if s.get("settled") is False]
        if unsettled:
            print(f"  settles that timed out: {', '.join(f'{w:g}' for w in unsettled)} rad/s")
        if r["goals"]["hold_rms_within_2x_quiet"] is None:
            print("  hold RMS goal not judged: no quiet run with these holds (--quiet-baseline)")
        for cam, c in (r.get("camera") or {}).items():
            if c.get("error"):
                print(f"  camera {cam}: {c['error']}")
        if r.get("crash"):
            print("  rigd's fatal error (faulthandler):")
            for line in r["crash"]:
                print(f"    {line}")
        print("  rigd stderr, last lines:")
        for line in r["stderr_tail"]:
            print(f"    {line}")
    failing = [r["load"] for r in results if not r["meets_goals"]]
    if len(results) > 1:
        print("\n" + (f"first load that fails a goal: {min(failing)} busy loops" if failing
                      else "every load met the goals"))


def first_failing_load(results: list[dict]) -> int | None:
    failing = [r["load"] for r in results if not r["meets_goals"]]
    return min(failing) if failing else None


# ------------------------------------------------------------------ main
def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--load", type=int, help="busy loops beside the run")
    ap.add_argument("--sweep", help="comma-separated loads, one run each (e.g. 0,2,4,6,8)")
    ap.add_argument("--minutes", type=float, default=10.0, help="minutes of holds (default %(default)s)")
    ap.add_argument("--quiet-baseline", action="store_true", help="run with load 0 first, for the RMS ratios")
    ap.add_argument("--no-camera", action="store_true", help="without the replayed camera")
    ap.add_argument("--json", action="store_true", help="one JSON object with every figure on stdout")
    ap.add_argument("--keep", action="store_true", help="keep the work folder (run folders, device logs)")
    args = ap.parse_args()
    if (args.load is None) == (args.sweep is None):
        ap.error("give --load N or --sweep N,N,...")
    loads = [args.load] if args.sweep is None else [int(x) for x in args.sweep.split(",") if x.strip()]
    if args.quiet_baseline and 0 not in loads:
        loads = [0] + loads
    if any(n < 0 for n in loads) or not args.minutes > 0:
        ap.error("loads must be >= 0 and --minutes > 0")
    args.loads = loads
    return args


def main() -> int:
    args = parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))      # finally blocks end the children
    build_fil()
    work = Path(tempfile.mkdtemp(prefix="rigd-bench-load-"))
    try:
        model = write_model(work / "motor.toml")
        schedule = work / "schedule.toml"
        schedule.write_text(schedule_toml(args.minutes))
        camera, camera_note = None, "no camera (--no-camera)"
        if not args.no_camera:
            say("bench_load: rendering the replayed camera's frames ...")
            camera = render_camera(work / "camera", longest_run_s(args.minutes) + 60)
            camera_note = (f"camera {CAMERA}: a replayed image folder, 640x480 JPEG at {CAMERA_FPS:g} fps "
                           "(decoded, detected and measured in rigd)")
        results = []
        for load in args.loads:
            say(f"bench_load: load {load}: {args.minutes:g} min of holds (up to "
                f"{longest_run_s(args.minutes) / 60:.0f} min) ...")
            results.append(one_run(load, args.minutes, work, model, schedule, camera))
            r = results[-1]
            say(f"bench_load: load {load}: {r['status']}, p99 tick lateness "
                f"{_f((r.get('tick_lateness') or {}).get('p99_ms'), '{:.1f}')} ms")
        judge(results)
        if args.json:
            print(json.dumps({"minutes": args.minutes, "speeds_rad_s": SPEEDS, "camera": camera_note,
                              "cpus": os.cpu_count(),
                              "goals": {"completes": True, "p99_tick_lateness_ms": P99_GOAL_MS,
                                        "hold_rms_ratio_to_quiet": RMS_RATIO_GOAL},
                              "runs": results, "first_failing_load": first_failing_load(results)}, indent=1))
        else:
            report(results, args.minutes, camera_note)
        return 0 if all(r["meets_goals"] for r in results) else 1
    finally:
        if args.keep:
            say(f"bench_load: work folder kept: {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        say("bench_load: interrupted; every process it started has been ended")
        sys.exit(130)
