"""Soak in REAL time (issue 22 item 5): the daemon exactly as the lab runs it, `rigd serve
--port PTY --runs-dir DIR --model MOTOR.toml` (recording on, the default live twin), against
the firmware in simavr (FIL) served on a pty in real time by bench/bench_realtime.py's device
process (`--serve-device fil`: it logs the plant's TRUE speed every 10 ms of the MCU clock),
for --minutes of wall time. A bench, not a test; run quiet (no added load).

A separate script rather than a mode of bench/bench_soak.py: that one runs the daemon's
service in this process in virtual time; this one drives two processes in real time through
the daemon's socket (the FIL plumbing is bench/bench_load.py's, reused). Its printed shape
follows bench_soak's (`--json`: {"windows": [...], ...} as bench_soak's {"hours": [...]}).

What it does, each --window-minutes (default 10):
  - one job through the daemon's socket (rigd.service.servers.Client, as `rigd run` without
    --port): for 12, 18, 25 rad/s a 5 s ramp, a settle within 0.1 % for 5 s, a mark, a hold
    of --hold-s (default 60 s); end = stop; then idle to the window's end;
  - `status` every --status-every-s (default 2 s) on a fresh connection (as `rigd status`
    does), each answer timed (connect + round trip);
  - the daemon's RSS every 10 s (its process, and with any children it started).
Printed per window, beside the goals: RSS, status latency p50/p99/max, the job's outcome
(completed / trip cause), each hold's RMS speed error, TRUE (the device log's plant speed
over the hold's window: from the mark's MCU time `t_s` for the hold's `duration_s`; the
daemon's loop clock is the telemetry's time_us, the MCU's, which the FIL's device clock
counts too; a hold whose true mean is not within 2 % of its setpoint is reported with the
tach's RMS instead, said so) and the tach's, the job's tick lateness p99/max (the reply's
`tick_lateness`), the recordings' size on disk, the machine's load average.

Goals: status answered <= 100 ms (every answer), RSS flat within 50 MB after the first
window, each hold's RMS within 1.5x of the first window's, every job completed.
Fails loudly (a FAILED line, exit 1) if the daemon or the device process dies.

Needs the FIL built (the bench builds it as bench_load does).
Run: python bench/bench_soak_fil.py [--minutes 60] [--window-minutes 10] [--hold-s 60] [--json]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

from bench_load import Children, build_fil, rigd_command, serve_rig, write_model

SPEEDS = (12.0, 18.0, 25.0)
SETTLE = dict(tolerance_frac=0.001, min_s=5, timeout_s=60)   # tight: a hold starts settled, its RMS is the hold's
STATUS_GOAL_MS = 100.0
RSS_SPREAD_GOAL_MB = 50.0
RMS_RATIO_GOAL = 1.5
TRUE_MEAN_FRAC = 0.02             # a hold's true mean within this of its setpoint: the window is aligned
RSS_EVERY_S = 10.0
START_S = 90.0                    # the daemon up, connected and answering within this


def say(*args) -> None:
    print(*args, file=sys.stderr, flush=True)


class Died(RuntimeError):
    """The daemon or the device process ended on its own."""


def job_toml(hold_s: float) -> str:
    out = [f'name = "soak-fil job"', "max_speed_rad_s = 30"]
    for w in SPEEDS:
        out += ["[[segment]]", 'kind = "ramp"', f"to_rad_s = {w:g}", "duration_s = 5",
                "[[segment]]", 'kind = "settle"', f"speed_rad_s = {w:g}",
                *(f"{k} = {v:g}" for k, v in SETTLE.items()),
                "[[segment]]", 'kind = "mark"', f'text = "hold {w:g}"',
                "[[segment]]", 'kind = "hold"', f"speed_rad_s = {w:g}", f"duration_s = {hold_s:g}"]
    return "\n".join(out) + "\n"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def connect(sock: Path, timeout: float):
    from rigd.service.servers import Client
    return Client(sock, timeout=timeout)


def ask_status(sock: Path) -> tuple[float, dict]:
    """(ms, reply) of one `status` on a fresh connection, as `rigd status` asks it."""
    t0 = time.perf_counter()
    c = connect(sock, 10.0)
    try:
        reply = c.call("status")
    finally:
        c.close()
    return (time.perf_counter() - t0) * 1e3, reply


def tree_rss_mb(pid: int) -> tuple[float, float]:
    """(the process's RSS, with its children's) MB."""
    p = psutil.Process(pid)
    own = p.memory_info().rss
    kids = 0
    for c in p.children(recursive=True):
        try:
            kids += c.memory_info().rss
        except psutil.Error:
            pass
    return own / 2 ** 20, (own + kids) / 2 ** 20


class Sampler:
    """Status every `every_s` and the daemon's RSS every RSS_EVERY_S, on their own thread,
    stamped with the wall time since the soak's start."""

    def __init__(self, sock: Path, pid: int, every_s: float, t0: float):
        self.sock, self.pid, self.every_s, self.t0 = sock, pid, every_s, t0
        self.status: list[tuple[float, float | None, str | None]] = []     # (t, ms or None, error)
        self.rss: list[tuple[float, float, float]] = []                    # (t, own MB, tree MB)
        self.run_folder: str | None = None
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="sampler", daemon=True)

    def _run(self) -> None:
        next_rss = 0.0
        while not self.stop.is_set():
            t = time.monotonic() - self.t0
            try:
                ms, reply = ask_status(self.sock)
                err = None if reply.get("ok") else str(reply.get("error"))
                self.run_folder = reply.get("run_folder") or self.run_folder
            except (OSError, ValueError) as exc:          # counted: no answer is a failed goal
                ms, err = None, f"{type(exc).__name__}: {exc}"
            self.status.append((t, ms, err))
            if t >= next_rss:
                try:
                    self.rss.append((t, *tree_rss_mb(self.pid)))
                except psutil.Error:
                    pass                                  # the daemon is gone: main says so
                next_rss = t + RSS_EVERY_S
            self.stop.wait(self.every_s)


def start_daemon(children: Children, work: Path, link: Path, model: Path, sock: Path) -> subprocess.Popen:
    cmd = [*rigd_command(), "serve", "--port", link, "--runs-dir", work / "runs", "--model", model,
           "--socket", sock, "--serve-port", free_port()]
    say("bench_soak_fil: " + " ".join(map(str, cmd)))
    env = os.environ | {"PYTHONFAULTHANDLER": "1"}           # a crash's stacks on its stderr
    return children.start(cmd, polite=signal.SIGINT, stdin=subprocess.DEVNULL,
                          stdout=open(work / "rigd.stdout", "w"), stderr=open(work / "rigd.stderr", "w"), env=env)


def tail(path: Path, n: int = 12) -> str:
    try:
        return "\n".join("    " + x for x in path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "    (none)"


def check_alive(procs: dict[str, subprocess.Popen], work: Path) -> None:
    for name, p in procs.items():
        if p.poll() is not None:
            log = work / ("rigd.stderr" if name == "daemon" else "device.stderr")
            raise Died(f"the {name} (pid {p.pid}) died: exit {p.returncode}; its stderr, last lines:\n{tail(log)}")


def wait_ready(sock: Path, procs, work: Path) -> dict:
    deadline = time.monotonic() + START_S
    last = "no answer"
    while time.monotonic() < deadline:
        check_alive(procs, work)
        if sock.exists():
            try:
                _, st = ask_status(sock)
                if st.get("ok") and st.get("connected") and st.get("limits_pushed"):
                    return st
                last = json.dumps({k: st.get(k) for k in ("ok", "connected", "limits_pushed", "error")})
            except (OSError, ValueError) as exc:
                last = str(exc)
        time.sleep(0.5)
    raise Died(f"the daemon was not connected and answering within {START_S:g} s ({last}); its stderr:\n"
               f"{tail(work / 'rigd.stderr')}")


def run_job(sock: Path, text: str, out: dict) -> None:
    """One job through the socket (its own connection, as `rigd run` makes); the reply into out."""
    try:
        c = connect(sock, None)
        try:
            out["reply"] = c.call("run", schedule=text)
        finally:
            c.close()
    except (OSError, ValueError) as exc:
        out["error"] = f"{type(exc).__name__}: {exc}"


def job_summary(reply: dict | None, error: str | None) -> dict:
    if reply is None:
        return {"outcome": f"no reply: {error}", "completed": False, "holds": [], "tick_lateness": None}
    segs = reply.get("segments") or []
    holds, mark_t = [], None
    for s in segs:
        if s.get("kind") == "mark":
            mark_t = s.get("t_s")
        elif s.get("kind") == "hold":
            holds.append({"setpoint_rad_s": s["setpoint_rad_s"], "t0_mcu_s": mark_t, "duration_s": s["duration_s"],
                          "tach_rms_rad_s": s.get("rms_error_rad_s")})
    completed = bool(reply.get("ok")) and reply.get("status") == "completed"
    outcome = "completed" if completed else f"NOT completed: {reply.get('error') or reply.get('ended')}"
    return {"outcome": outcome, "completed": completed, "holds": holds,
            "tick_lateness": reply.get("tick_lateness"), "stopped": reply.get("stopped")}


def rearm_after_trip(sock: Path) -> str:
    """A trip latches until `arm`: re-arm and stop, so the next window's job can run (said)."""
    words = []
    for cmd in ("arm", "stop"):
        try:
            c = connect(sock, 30.0)
            try:
                r = c.call(cmd)
            finally:
                c.close()
            words.append(f"{cmd}: {r.get('text') or r.get('error')}")
        except (OSError, ValueError) as exc:
            words.append(f"{cmd}: {exc}")
    return "; ".join(words)


def true_rms(holds: list[dict], speeds: np.ndarray) -> None:
    """Each hold's true RMS from the device log over its MCU-clock window (in place)."""
    for h in holds:
        h["true_rms_rad_s"], h["true_mean_rad_s"] = None, None
        if h["t0_mcu_s"] is None or not len(speeds):
            h["alignment"] = "no mark time"
            continue
        a, b = h["t0_mcu_s"], h["t0_mcu_s"] + h["duration_s"]
        w = speeds[(speeds[:, 0] >= a) & (speeds[:, 0] <= b), 1]
        sp = h["setpoint_rad_s"]
        if len(w) < 10 or abs(w.mean() - sp) > TRUE_MEAN_FRAC * sp:
            h["alignment"] = f"the device log over the window does not look like the hold ({len(w)} samples)"
            continue
        h["true_rms_rad_s"], h["true_mean_rad_s"], h["alignment"] = (
            float(np.sqrt(np.mean((w - sp) ** 2))), float(w.mean()), "aligned")


def pct(values, q) -> float | None:
    return round(float(np.percentile(values, q)), 2) if len(values) else None


def window_figures(i: int, span: tuple[float, float], sampler: Sampler, job: dict, load: tuple,
                   rec_mb: float | None) -> dict:
    a, b = span
    st = [(ms, err) for t, ms, err in sampler.status if a <= t < b]
    ms = [m for m, _ in st if m is not None]
    rss = [(own, tree) for t, own, tree in sampler.rss if a <= t < b]
    return {"window": i + 1, "minutes": [round(a / 60, 1), round(b / 60, 1)],
            "rss_mb": round(rss[-1][0], 1) if rss else None, "rss_tree_mb": round(rss[-1][1], 1) if rss else None,
            "status_n": len(st), "status_failed": sum(1 for m, _ in st if m is None),
            "status_p50_ms": pct(ms, 50), "status_p99_ms": pct(ms, 99),
            "status_max_ms": round(max(ms), 2) if ms else None,
            "job": job, "recordings_mb": rec_mb, "load_average": [round(x, 2) for x in load]}


def recordings_mb(folder: str | None) -> float | None:
    if not folder:
        return None
    from rigd.record.run_folder import recordings_bytes
    return round(recordings_bytes(Path(folder)) / 2 ** 20, 1)


def rms_of(h: dict) -> float | None:
    return h.get("true_rms_rad_s") if h.get("true_rms_rad_s") is not None else h.get("tach_rms_rad_s")


def judge(windows: list[dict], sampler: Sampler, t_first_end: float) -> dict:
    ms = [m for _, m, _ in sampler.status if m is not None]
    failed = sum(1 for _, m, _ in sampler.status if m is None)
    after = [own for t, own, _ in sampler.rss if t >= t_first_end]
    after_tree = [tree for t, _, tree in sampler.rss if t >= t_first_end]
    first = {h["setpoint_rad_s"]: rms_of(h) for h in windows[0]["job"]["holds"]} if windows else {}
    ratios = []
    for w in windows:
        for h in w["job"]["holds"]:
            base, mine = first.get(h["setpoint_rad_s"]), rms_of(h)
            h["ratio_to_first"] = round(mine / base, 3) if base and mine is not None else None
            if h["ratio_to_first"] is not None:
                ratios.append(h["ratio_to_first"])
    spread = round(max(after) - min(after), 1) if after else None
    out = {"status_max_ms": round(max(ms), 2) if ms else None, "status_p99_ms": pct(ms, 99),
           "status_p50_ms": pct(ms, 50), "status_n": len(ms) + failed, "status_failed": failed,
           "rss_spread_after_window_1_mb": spread,
           "rss_tree_spread_after_window_1_mb": round(max(after_tree) - min(after_tree), 1) if after_tree else None,
           "hold_rms_ratio_worst_to_window_1": max(ratios) if ratios else None,
           "jobs_completed": sum(w["job"]["completed"] for w in windows), "jobs": len(windows)}
    out["goals_met"] = {
        "status_le_100_ms": bool(ms) and failed == 0 and max(ms) <= STATUS_GOAL_MS,
        "rss_flat_within_50_mb": spread is not None and spread <= RSS_SPREAD_GOAL_MB,
        "hold_rms_within_1_5x": bool(ratios) and max(ratios) <= RMS_RATIO_GOAL,
        "every_job_completed": bool(windows) and out["jobs_completed"] == len(windows)}
    return out


def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def report(windows: list[dict], verdict: dict, note: dict) -> None:
    print(f"bench_soak_fil: rigd serve over a pty to the FIL (firmware in simavr) in real time, "
          f"{note['minutes']:g} min, a job every {note['window_minutes']:g} min (holds of {note['hold_s']:g} s at "
          f"{', '.join(f'{w:g}' for w in SPEEDS)} rad/s), status every {note['status_every_s']:g} s; "
          f"recording on, twin {note['twin']}; {os.cpu_count()} CPUs, quiet (no added load)")
    print(f"{'win':>3} {'min':>9} {'RSS MB':>7} {'tree MB':>7} {'status p50/p99/max ms':>22} {'job':<12} "
          f"{'true RMS 12/18/25 rad/s':<26} {'tach RMS 12/18/25':<22} {'lateness p99/max ms':>19} "
          f"{'rec MB':>6} {'load':>5}")
    for w in windows:
        j = w["job"]
        true = "/".join(_f(h.get("true_rms_rad_s"), "{:.4f}") for h in j["holds"]) or "-"
        tach = "/".join(_f(h.get("tach_rms_rad_s"), "{:.4f}") for h in j["holds"]) or "-"
        lat = j.get("tick_lateness") or {}
        print(f"{w['window']:>3} {w['minutes'][0]:>4g}-{w['minutes'][1]:<4g} {_f(w['rss_mb'], '{:.1f}'):>7} "
              f"{_f(w['rss_tree_mb'], '{:.1f}'):>7} "
              f"{_f(w['status_p50_ms'], '{:.1f}') + '/' + _f(w['status_p99_ms'], '{:.1f}') + '/' + _f(w['status_max_ms'], '{:.1f}'):>22} "
              f"{'completed' if j['completed'] else 'NOT':<12} {true:<26} {tach:<22} "
              f"{_f(lat.get('p99_ms'), '{:.1f}') + '/' + _f(lat.get('max_ms'), '{:.1f}'):>19} "
              f"{_f(w['recordings_mb'], '{:.1f}'):>6} {w['load_average'][0]:>5.2f}")
    for w in windows:
        j = w["job"]
        if not j["completed"]:
            print(f"window {w['window']}: {j['outcome']}" + (f" ({j['rearmed']})" if j.get("rearmed") else ""))
        for h in j["holds"]:
            if h.get("true_rms_rad_s") is None:
                print(f"window {w['window']}: hold {h['setpoint_rad_s']:g} rad/s: tach RMS used ({h.get('alignment')})")
    g = verdict["goals_met"]
    yes = lambda ok: "met" if ok else "NOT met"           # noqa: E731
    print(f"status: {verdict['status_n']} answers, {verdict['status_failed']} failed, p50 "
          f"{_f(verdict['status_p50_ms'])} p99 {_f(verdict['status_p99_ms'])} max {_f(verdict['status_max_ms'])} ms "
          f"(goal <= {STATUS_GOAL_MS:g}: {yes(g['status_le_100_ms'])})")
    print(f"RSS after window 1: spread {_f(verdict['rss_spread_after_window_1_mb'], '{:.1f}')} MB, with children "
          f"{_f(verdict['rss_tree_spread_after_window_1_mb'], '{:.1f}')} MB (goal <= {RSS_SPREAD_GOAL_MB:g}: "
          f"{yes(g['rss_flat_within_50_mb'])})")
    print(f"hold RMS: worst {_f(verdict['hold_rms_ratio_worst_to_window_1'], '{:.2f}')}x window 1's "
          f"(goal <= {RMS_RATIO_GOAL:g}x: {yes(g['hold_rms_within_1_5x'])})")
    print(f"jobs: {verdict['jobs_completed']} of {verdict['jobs']} completed ({yes(g['every_job_completed'])})")
    print(f"daemon: exit {note['daemon_exit']}; 'host late' warnings on its stderr: {note['host_late_warnings']}; "
          f"trips: {note['trips']}; run folder {note['run_folder']}")
    print(f"twin: restarts {note.get('twin_resets')} (warned on stderr: {note['twin_restart_warnings']}), "
          f"restarted at rest after an idle gap {note.get('twin_resyncs_after_idle')}, lag p99/max "
          f"{note.get('twin_lag_p99_s')}/{note.get('twin_lag_max_s')} s (run.json at the daemon's close)")


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=60.0, help="real minutes (default %(default)s)")
    ap.add_argument("--window-minutes", type=float, default=10.0, help="a job each (default %(default)s)")
    ap.add_argument("--hold-s", type=float, default=60.0, help="each hold (default %(default)s)")
    ap.add_argument("--status-every-s", type=float, default=2.0, help="(default %(default)s)")
    ap.add_argument("--json", action="store_true", help='also print {"windows": [...], ...} as the last line')
    ap.add_argument("--keep", action="store_true", help="keep the work folder (run folder, device log)")
    args = ap.parse_args()
    if not (args.minutes > 0 and args.window_minutes > 0 and args.hold_s > 0 and args.status_every_s > 0):
        ap.error("--minutes, --window-minutes, --hold-s and --status-every-s must be > 0")
    nominal = len(SPEEDS) * (5 + SETTLE["min_s"] + args.hold_s)     # a slow settle runs the window over: waited
    if nominal > args.window_minutes * 60:
        ap.error(f"--window-minutes {args.window_minutes:g}: a job takes at least {nominal:.0f} s; give more, "
                 "or a shorter --hold-s")
    return args


def soak(args, work: Path, children: Children) -> int:
    model = write_model(work / "motor.toml")
    device, link, log = serve_rig(children, work)
    sock = work / "rigd.sock"
    daemon = start_daemon(children, work, link, model, sock)
    procs = {"daemon": daemon, "device process": device}
    st = wait_ready(sock, procs, work)
    twin = (st.get("twin") or {}).get("preset") or "none"
    say(f"bench_soak_fil: daemon up (pid {daemon.pid}), twin {twin}, recording in {st.get('run_folder')}")
    text = job_toml(args.hold_s)
    t0 = time.monotonic()
    sampler = Sampler(sock, daemon.pid, args.status_every_s, t0)
    sampler.run_folder = st.get("run_folder")
    sampler.thread.start()
    windows: list[dict] = []
    n = max(1, int(round(args.minutes / args.window_minutes)))
    trips = 0
    try:
        for i in range(n):
            a = i * args.window_minutes * 60
            b = min((i + 1) * args.window_minutes * 60, args.minutes * 60)
            out: dict = {}
            job = threading.Thread(target=run_job, args=(sock, text, out), daemon=True)
            job.start()
            while job.is_alive() or time.monotonic() - t0 < b:
                check_alive(procs, work)
                time.sleep(0.5)
            summary = job_summary(out.get("reply"), out.get("error"))
            if not summary["completed"]:
                trips += 1
                summary["rearmed"] = rearm_after_trip(sock)
            windows.append(window_figures(i, (a, time.monotonic() - t0), sampler, summary, os.getloadavg(),
                                          recordings_mb(sampler.run_folder)))
            w = windows[-1]
            lat = summary.get("tick_lateness") or {}
            say(f"bench_soak_fil: window {i + 1}/{n} ({time.monotonic() - t0:.0f} s): job {summary['outcome']}; "
                f"tach RMS {', '.join(_f(h['tach_rms_rad_s'], '{:.4f}') for h in summary['holds'])} rad/s; "
                f"lateness p99/max {lat.get('p99_ms')}/{lat.get('max_ms')} ms; RSS {w['rss_mb']} MB; status max "
                f"{w['status_max_ms']} ms; recordings {w['recordings_mb']} MB; load {w['load_average'][0]}")
    finally:
        sampler.stop.set()
        sampler.thread.join(15)
    t_first_end = windows[0]["minutes"][1] * 60 if windows else 0.0
    check_alive(procs, work)
    children.end(daemon, signal.SIGINT, wait_s=60)             # Ctrl-C, as a user stops it
    children.end(device, signal.SIGTERM, wait_s=60)            # writes its log
    if daemon.returncode != 0:
        raise Died(f"the daemon ended with exit {daemon.returncode} on Ctrl-C; its stderr:\n{tail(work / 'rigd.stderr')}")
    dev = json.loads(log.read_text()) if log.exists() else None
    if dev is None:
        raise Died(f"the device process wrote no log (exit {device.returncode}):\n{tail(work / 'device.stderr')}")
    speeds = np.asarray(dev["speeds"], dtype=float).reshape(-1, 2)
    for w in windows:
        true_rms(w["job"]["holds"], speeds)
    verdict = judge(windows, sampler, t_first_end)
    stderr = (work / "rigd.stderr").read_text(errors="replace").splitlines()
    note = {"minutes": args.minutes, "window_minutes": args.window_minutes, "hold_s": args.hold_s,
            "status_every_s": args.status_every_s, "twin": twin, "daemon_exit": daemon.returncode,
            "host_late_warnings": sum("host late" in x for x in stderr), "trips": trips,
            "daemon_stderr_trips": [x for x in stderr if "trip" in x][:10],
            "run_folder": sampler.run_folder, "cpus": os.cpu_count(),
            "twin_restart_warnings": sum("live twin restarted" in x for x in stderr),
            **twin_figures(sampler.run_folder)}
    report(windows, verdict, note)
    if args.json:
        print(json.dumps({"windows": windows, **verdict, "run": note,
                          "goals": {"status_ms": STATUS_GOAL_MS, "rss_spread_mb": RSS_SPREAD_GOAL_MB,
                                    "hold_rms_ratio": RMS_RATIO_GOAL, "every_job_completed": True}}))
    return 0 if all(verdict["goals_met"].values()) else 1


def twin_figures(run_folder: str | None) -> dict:
    """The live twin's restarts, idle-gap restarts and lag from the daemon's final run.json
    (read before the work folder is removed); {} where there is none."""
    try:
        meta = json.loads((Path(run_folder) / "run.json").read_text())
    except (TypeError, OSError, ValueError):
        return {}
    lag = meta.get("twin_lag") or {}
    return {"twin_resets": meta.get("twin_resets"), "twin_resyncs_after_idle": meta.get("twin_resyncs_after_idle"),
            "twin_lag_p99_s": lag.get("p99_s"), "twin_lag_max_s": lag.get("max_s")}


def main() -> int:
    args = parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))      # finally blocks end the children
    build_fil()
    work = Path(tempfile.mkdtemp(prefix="rigd-soak-fil-"))
    children = Children()
    try:
        return soak(args, work, children)
    except Died as exc:
        msg = f"bench_soak_fil: FAILED: {exc}"
        print(msg, flush=True)
        say(msg)
        return 1
    finally:
        children.close()
        if args.keep:
            say(f"bench_soak_fil: work folder kept: {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        say("bench_soak_fil: interrupted; every process it started has been ended")
        sys.exit(130)
