"""`rigd run` and `rigd identify` (contracts in README)."""
from __future__ import annotations

import json
import math
import signal
import sys
from pathlib import Path

from rigd.config import ConfigError


def _speedup(text: str):
    if text == "max":
        return None
    try:
        v = float(text)
        assert v > 0
        return v
    except (ValueError, AssertionError):
        raise ConfigError(f"--speedup {text}: expected a positive number or max") from None


def _add_target(p) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--sim", action="store_true", help="an in-process simulated rig, in virtual time")
    g.add_argument("--port", help="the rig's serial port (or a `rigd sim` pty), in real time")
    p.add_argument("--fil", action="store_true", help="with --sim: the real firmware in simavr")
    p.add_argument("--speedup", default="max", help="with --sim: N times real time, or max (default)")
    p.add_argument("--fault", action="append", default=[], help="with --sim: as `rigd sim --fault`")
    p.add_argument("--config", help="rigd settings TOML ([link], [control]); unknown keys rejected")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one setting, e.g. control.kp=0.05 (repeatable)")


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="run a speed schedule")
    p.add_argument("schedule", help="schedule TOML")
    _add_target(p)
    p.add_argument("--model", help="identified motor model (rigd identify); default: the sim motor's")
    p.add_argument("--dry-run", action="store_true", help="print the setpoint profile; move nothing")
    p.add_argument("--json", action="store_true")
    p.add_argument("--runs-dir", help="root of run folders (default ~/.local/share/rigd/runs)")
    p.add_argument("--no-record", action="store_true", help="no run folder")
    p.add_argument("--twin-preset", default="spiderwire-58in",
                   help="the lockstep twin: a preset, or 'none' (default: %(default)s, the rig's own line)")
    p.add_argument("--serve-port", type=int, help="serve the Rerun stream on this port for a viewer")
    from rigd.service.serve_cli import SOCKET_HELP
    p.add_argument("--socket", metavar="PATH", help="without --sim/--port: " + SOCKET_HELP)
    _add_camera_options(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("view", help="open a run folder's recording in the Rerun viewer")
    p.add_argument("run_dir")
    p.add_argument("--web", action="store_true", help="serve Rerun's web viewer on loopback; print the URL")
    p.add_argument("--web-port", type=int, default=9090)
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("export", help="a run folder's scalar channels as one CSV, its segments as another")
    p.add_argument("run_dir")
    p.add_argument("--csv", help="the scalar channels on the control ticks ('-': stdout)")
    p.add_argument("--segments", metavar="CSV", help="one row per segment: the report's statistics, and "
                                                    "tip radius and verticality of each hold ('-': stdout)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("identify", help="staircase test: identify the duty-to-speed model")
    _add_target(p)
    p.add_argument("-o", "--output", required=True, help="motor.toml to write")
    p.set_defaults(func=cmd_identify)


def _add_camera_options(p) -> None:
    p.add_argument("--camera", action="append", default=[], metavar="NAME=DEVICE",
                   help="record a camera with the run and measure the tether with it: DEVICE is /dev/videoN, "
                        "a video file or image folder (replayed), or render:side|render:POSE.toml (--sim: "
                        "the simulated tether drawn by MuJoCo); repeat for two cameras")
    p.add_argument("--camera-cal", action="append", default=[], metavar="NAME=FILE",
                   help="the camera's calibration (rigd camera calibrate); a rendered camera without one "
                        "uses the exact pose it is drawn from")
    p.add_argument("--camera-image-hz", type=float, default=2.0,
                   help="camera images per second into the recording (JPEG); every frame is measured")
    p.add_argument("--sim-tether", action="append", default=[], metavar="KEY=VALUE",
                   help="with --sim: the simulated rig's tether is a MuJoCo line (the twin's preset) with "
                        "this change (e.g. drag.cd=0.3): what a fit of the twin to the cameras should find")


def _camera_plan(args):
    """(the cameras opened and checked, the virtual rig's MuJoCo tether as (preset, overrides)
    or None), before anything is written or moves; ([], None) without --camera."""
    from rigd.camera import setup
    from rigd.camera.frames import CameraError
    specs = setup.parse_pairs(getattr(args, "camera", []), "--camera")
    cals = setup.parse_pairs(getattr(args, "camera_cal", []), "--camera-cal")
    setup.check(specs, cals, bool(args.sim))
    if specs and args.no_record:
        raise ConfigError("--camera: the cameras' measurements go to the run folder; drop --no-record")
    if getattr(args, "sim_tether", []) and not args.sim:
        raise ConfigError("--sim-tether: the simulated rig's tether; only with --sim")
    if not math.isfinite(args.camera_image_hz) or args.camera_image_hz < 0:
        raise ConfigError(f"--camera-image-hz {args.camera_image_hz}: expected a number >= 0")
    tether = None
    if args.sim and (setup.rendered(specs) or args.sim_tether):
        tether = (args.twin_preset if args.twin_preset != "none" else "spiderwire-58in", list(args.sim_tether))
    tether_cfg = None
    if tether:
        from rigd.twin.presets import load_twin_config
        try:
            tether_cfg = load_twin_config(tether[0], overrides=tether[1])
        except ConfigError as exc:             # say which option it came from
            raise ConfigError(str(exc).replace("--set ", "--sim-tether ")) from None
    try:
        prepared = setup.prepare(specs, cals, bool(args.sim), tether_cfg)
    except CameraError as exc:                 # missing or busy: before anything moves
        raise ConfigError(str(exc)) from None
    return prepared, tether


def _session_with_cameras(args, tlog, tether, recorded, settings, cameras):
    """The session, with the prepared cameras attached to the recording; on a failure the
    cameras (and the session, if it opened) are closed before the error goes on."""
    try:
        session = _session(args, tlog, tether)
    except BaseException:
        for c in cameras:
            c.close()
        raise
    if cameras:
        try:
            _attach_cameras(args, recorded, session, settings, cameras)
        except Exception:
            session.close()
            raise
    return session


def _attach_cameras(args, recorded, session, settings, prepared) -> None:
    from rigd.camera.run import CameraRun
    from rigd.camera.setup import build_channels
    device = getattr(session, "device", None)
    try:
        channels = build_channels(prepared, device=device,
                                  load=getattr(getattr(device, "plant", None), "load", None))
        clock = None
        if args.port:
            from rigd.camera.clock import McuClock, serial_frame_s
            # a telemetry frame cannot arrive before it has crossed the wire (48 bytes): the
            # least delay one-way timing cannot see (rigd.camera.clock)
            clock = McuClock(min_delay_s=serial_frame_s(TELEMETRY_FRAME_BYTES, _settings(args).link.baud))
        def event(t, text):                     # in the recording, and said to the operator
            recorded.on_event(t, text)
            print(f"rigd: {text}", file=sys.stderr, flush=True)
        cameras = CameraRun(channels, realtime=bool(args.port), folder=recorded.folder.path,
                            markers=settings.estimator.markers, image_hz=args.camera_image_hz,
                            on_event=event, mcu_clock=clock)
        recorded.attach_cameras(cameras, session.link)
    except Exception:
        for p in prepared:
            p.close()
        raise
    uncal = [c.name for c in channels if c.calibration is None]
    if uncal:
        print(f"rigd: camera {', '.join(uncal)}: no --camera-cal: detections are recorded, "
              "tip radius and verticality are not measured", file=sys.stderr)


TELEMETRY_FRAME_BYTES = 48           # RIG_TELEMETRY on the wire, MAVLink 2 (header, payload, CRC)


def _settings(args):
    from rigd.config import load_rigd_config
    return load_rigd_config(args.config, args.overrides)


def _loop_settings(args, model):
    from rigd.control.loop import LoopSettings
    cfg = _settings(args)
    control = cfg.control
    if control.twin_feedforward and model.duty_per_nm is None:
        raise ConfigError("control.twin_feedforward: the motor model has no duty_per_nm (add it to "
                          "motor.toml from the motor's data: R / (k V))")
    return LoopSettings.from_config(control, model, cfg.link)


def _twin_config(args):
    if getattr(args, "no_record", True) or getattr(args, "twin_preset", "none") == "none":
        return None
    from rigd.twin.presets import load_twin_config
    return load_twin_config(args.twin_preset)


def _open_record(args, name: str, schedule: dict, settings, twin_cfg, cameras=()):
    """The run folder, recording and lockstep twin (None when --no-record)."""
    if args.no_record:
        return None, None
    from rigd.record.run_folder import DEFAULT_ROOT, RunFolder
    from rigd.service.recorded import RecordedRun
    from rigd.twin.lockstep import LockstepTwin
    meta = {"schedule": schedule, "target": "port " + args.port if args.port else
            ("sim (firmware in simavr)" if args.fil else "sim (virtual rig)"),
            "config": _settings(args).model_dump(), "motor_model": settings.model.model_dump(),
            "twin": twin_cfg.model_dump() if twin_cfg else None,
            "twin_preset": getattr(args, "twin_preset", None) if twin_cfg else None}
    folder = RunFolder(args.runs_dir or DEFAULT_ROOT, name, meta)
    twin = LockstepTwin(twin_cfg, threaded=bool(args.port)) if twin_cfg else None
    return RecordedRun(folder, twin, args.serve_port, cameras=tuple(cameras)), folder.tlog


def cmd_view(args) -> int:
    import os
    import shutil
    rrd = Path(args.run_dir) / "run.rrd"
    if not rrd.exists():
        raise ConfigError(f"{args.run_dir}: no run.rrd (is it a run folder?)")
    try:                                          # the viewer binary itself, not the Python
        import rerun_cli                          # wrapper (which would outlive a stop)
        viewer = str(Path(rerun_cli.__file__).parent / "rerun")
    except ImportError:
        viewer = shutil.which("rerun") or "rerun"
    if args.web:
        # loopback only: the web viewer binds all interfaces unless told otherwise
        grpc = args.web_port + 1
        cmd = [viewer, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(args.web_port),
               "--port", str(grpc), str(rrd)]
        print(f"rigd view: http://127.0.0.1:{args.web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}"
              f"%2Fproxy&renderer=webgl", file=sys.stderr, flush=True)
    else:
        # a daemon's recording comes in segments (run.0001.rrd ... then the live run.rrd), the
        # blueprint in the first and in blueprint.rbl
        parts = sorted(str(p) for p in Path(args.run_dir).glob("run.[0-9]*.rrd")) + [str(rrd)]
        bp = Path(args.run_dir) / "blueprint.rbl"
        cmd = [viewer, *parts] + ([str(bp)] if bp.exists() and len(parts) > 1 else [])
    sys.stderr.flush()
    os.execv(cmd[0], cmd)                         # become the viewer: stopping us stops it


def cmd_export(args) -> int:
    from rigd.record.export import export_csv
    if not args.csv and not args.segments:
        raise ConfigError("export: give --csv FILE, --segments FILE or both")
    if args.csv and args.segments and (args.csv == args.segments or
                                       (args.csv != "-" and Path(args.csv).resolve() == Path(args.segments).resolve())):
        raise ConfigError(f"--segments {args.segments}: the same as --csv; give each its own file")
    from rigd.plots.output import check_output
    for flag, path in (("--csv", args.csv), ("--segments", args.segments)):
        if path and path != "-":
            check_output(path, flag, run_dirs=[args.run_dir])
    try:
        if args.csv:
            rows = export_csv(Path(args.run_dir), Path(args.csv))
            print(f"{rows} rows to {args.csv}", file=sys.stderr)
        if args.segments:
            from rigd.plots.run_data import RunData
            from rigd.plots.tables import write_segments_csv
            rows = write_segments_csv(RunData.load(args.run_dir), args.segments)
            print(f"{rows} segments to {args.segments}", file=sys.stderr)
    except (OSError, ValueError) as exc:
        raise ConfigError(str(exc)) from None
    except RuntimeError as exc:            # rerun's reader on a damaged file
        raise ConfigError(f"{args.run_dir}: the recording cannot be read ({str(exc).splitlines()[0]})") from None
    return 0


def _session(args, tlog=None, tether=None):
    from rigd.service.runner import PortSession, SimSession
    if args.port:
        from rigd.link.link import LinkError
        if args.port == "auto":
            from rigd.link.ports import resolve
            args.port = resolve("auto")
        link_cfg = _settings(args).link.model_copy(update={"port": args.port, "tlog": str(tlog) if tlog else None})
        try:
            return PortSession(args.port, link_cfg)
        except LinkError as exc:
            raise ConfigError(str(exc)) from None
        except (OSError, ValueError) as exc:     # pyserial's SerialException is an OSError
            hint = "" if "rigd link list" in str(exc) else " (`rigd link list` shows the ports there are)"
            raise ConfigError(f"--port {args.port}: cannot open it as a serial port: {exc}{hint}") from None
    port_only = [f for f in args.fault if f.partition("=")[0] in ("garbage", "drop", "unplug")]
    if port_only:
        raise ConfigError(f"--fault {port_only[0]}: a fault of the serial line; --sim has none (run "
                          "`rigd sim --realtime --link PTY --fault ...` and `--port PTY`)")
    from rigd.sim_command import make_device
    device, _ = make_device(args.fil, args.fault, tether=tether)
    return SimSession(device, _speedup(args.speedup), tlog=tlog)


def _model(args):
    from pydantic import ValidationError

    from rigd.control.model import MotorModel
    if args.model:
        try:
            return MotorModel.load(args.model)
        except ValidationError as exc:
            err = exc.errors()[0]
            where = ".".join(str(p) for p in err["loc"]) or "(top level)"
            raise ConfigError(f"--model {args.model}: {where}: {err['msg']}") from None
        except (OSError, ValueError) as exc:
            raise ConfigError(f"--model {args.model}: {exc}") from None
    from rigd.sim_command import sim_motor_model
    if args.port:
        raise ConfigError("--model FILE is needed with --port: run `rigd identify --port PATH -o motor.toml`")
    return sim_motor_model()


def _print_plan(plan: dict) -> None:
    rpm = 60 / (2 * 3.141592653589793)
    print(f"{plan['name']}: {len(plan['segments'])} segments, end = {plan['end']}"
          + (f", abort {plan['abort']}" if plan.get("abort") else ""))
    print(f"{'#':>4} {'segment':>9} {'kind':<10} {'start s':>9} {'from rad/s':>11} {'to rad/s':>9} "
          f"{'to rpm':>8} {'duration s':>12}  note")
    for r in plan["segments"]:
        d = r["duration_s"]
        dur = f"{d[0]:g}..{d[1]:g}" if isinstance(d, list) else (f"{d:g}" if isinstance(d, (int, float)) else d)
        extra = []
        if r.get("text"):
            extra.append(repr(r["text"]))
        if r.get("stop"):
            extra.append("motor stopped")
        if r.get("rate_rad_s2"):
            extra.append(f"rate {r['rate_rad_s2']:g} rad/s^2 ({r['rate_rad_s2'] * rpm:.4g} rpm/s)")
        if r.get("abort"):
            extra.append(f"abort {r['abort']}")
        print(f"{r['index'] + 1:4d} {r['segment']:>9} {r['kind']:<10} {r['start_s']:9.2f} {r['from_rad_s']:11.4f} "
              f"{r['to_rad_s']:9.4f} {r['to_rpm']:8.2f} {dur:>12}  {'; '.join(extra)}")
    t = plan["total_s"]
    total = f"{t[0]:g} to {t[1]:g} s ({t[0] / 60:.1f} to {t[1] / 60:.1f} min)" if isinstance(t, list) else \
        f"{t:g} s ({t / 60:.1f} min)"
    pauses = f", plus {plan['pauses']} operator pause(s)" if plan.get("pauses") else ""
    print(f"total {total}{pauses}")


def _refuse_unrunnable(args, schedule, twin_cfg) -> None:
    """What a standalone run could never do, refused before anything moves."""
    if schedule.has_pause() and not sys.stdin.isatty():
        path = next(p for p, s in schedule.primitives() if s.kind == "pause")
        raise ConfigError(f"{args.schedule}: segment {path} (pause): a standalone run without a terminal "
                          "cannot be resumed (Enter resumes it in a terminal); run it from a terminal, or on "
                          "the daemon (`rigd serve ...`, `rigd run FILE`, then `rigd resume`)")
    where = schedule.needs_twin()
    if where and twin_cfg is None:
        why = "--no-record" if args.no_record else "--twin-preset none"
        raise ConfigError(f"{args.schedule}: {where}: tip radius and verticality come from the lockstep twin, "
                          f"and this run has none ({why}); give --twin-preset PRESET with a recording")


class KeyResume:
    """Enter on the terminal resumes a pause (and ends an `end = "hold"`): a thread reads
    stdin's lines; `resume()` is true once a line came after the pause began."""

    def __init__(self):
        import threading
        self._event = threading.Event()
        threading.Thread(target=self._read, name="rigd-stdin", daemon=True).start()

    def _read(self) -> None:
        for _ in sys.stdin:
            self._event.set()

    def arm(self) -> None:
        self._event.clear()

    def __call__(self) -> bool:
        return self._event.is_set()


def cmd_run(args) -> int:
    from rigd.schedule.model import ScheduleError, load_schedule
    from rigd.schedule.profile import dry_run
    try:
        schedule = load_schedule(args.schedule)         # validated before anything moves
    except ScheduleError as exc:
        raise ConfigError(str(exc)) from None
    if args.dry_run:
        for c in _camera_plan(args)[0]:             # a dry run checks the whole command line
            c.close()
        plan = dry_run(schedule)
        if args.json:
            print(json.dumps(plan, indent=2))
        else:
            _print_plan(plan)
        return 0
    if not args.sim and not args.port:
        given = [o for o, v in (("--camera", args.camera), ("--camera-cal", args.camera_cal),
                                ("--sim-tether", args.sim_tether)) if v]
        if given:
            raise ConfigError(f"{given[0]}: a job for the daemon uses the daemon's cameras (`rigd serve "
                              f"--camera ...`); give --sim or --port to run with cameras in this process")
        from rigd.service.serve_cli import run_on_daemon
        return run_on_daemon(args)
    from rigd.control.loop import ControlLoop
    model = _model(args)
    settings = _loop_settings(args, model)        # validated before anything moves
    over = schedule.first_speed_above(settings.max_speed_rad_s)
    if over:
        raise ConfigError(f"{args.schedule}: {over} exceeds control.max_speed_rad_s "
                          f"{settings.max_speed_rad_s:g}")
    twin_cfg = _twin_config(args)
    _refuse_unrunnable(args, schedule, twin_cfg)
    latch = _refuse_latched(args)
    cameras, tether = _camera_plan(args)
    try:
        recorded, tlog = _open_record(args, schedule.name, schedule.model_dump(), settings, twin_cfg,
                                      [c.name for c in cameras])
    except BaseException:
        for c in cameras:
            c.close()
        raise
    if recorded and tether:
        recorded.folder.update(sim_tether={"preset": tether[0], "overrides": tether[1]})
    try:
        session = _session_with_cameras(args, tlog, tether, recorded, settings, cameras)
    except (ConfigError, KeyboardInterrupt) as exc:
        if recorded:
            recorded.close(f"not started: {exc or 'interrupted'}")
        raise
    if recorded:
        recorded.link_summary = session.link.summary
    if recorded and recorded.recording.url:
        print(f"rigd: live view: rerun {recorded.recording.url}", file=sys.stderr, flush=True)
    loop = ControlLoop(session, settings, on_sample=recorded.on_sample if recorded else None,
                       on_event=recorded.on_event if recorded else None)
    if recorded and recorded.twin:
        loop.load_torque = recorded.twin.load_torque
    keys = KeyResume() if (schedule.has_pause() or schedule.end == "hold") and sys.stdin.isatty() else None
    n = len(schedule.primitives())
    hooks = {
        "on_segment": lambda stats: (recorded and recorded.camera_hold(stats, loop.time_s),
                                     _print_segment(stats, n)),
        "resume": keys,
        "twin": recorded.twin if recorded else None,
        "on_pause": lambda what: (keys and keys.arm(), print(
            f"rigd: {what}: press Enter to resume", file=sys.stderr, flush=True)),
        "on_hold": lambda sp: (keys and keys.arm(), print(
            f"rigd: schedule done; holding {sp:g} rad/s (end = \"hold\"): "
            + ("Enter or " if keys else "") + "Ctrl-C stops the motor", file=sys.stderr, flush=True)),
    }
    with StopOnSignals(loop) as signals:
        if recorded:
            print(f"rigd: run folder {recorded.folder.path}", file=sys.stderr, flush=True)
        outcome = _run(schedule, session, settings, loop, signals, **hooks)
        _latch_second_sigint(loop, signals, outcome, latch)
        if recorded:
            recorded.link_stats(loop.time_s, session.link.summary())
            recorded.close(outcome.ended, firmware_version=session.link.firmware_version,
                           segments=outcome.segments, **outcome.fields(),
                           rejected_edges=sum(s.get("rejected_edges") or 0 for s in outcome.segments),
                           **({"held": outcome.held} if outcome.held else {}))
        _latch_second_sigint(loop, signals, outcome, latch)   # a second Ctrl-C while it closed
        from rigd.service.pace import report
        report(session, args.speedup if args.sim else None)    # a --speedup not reached says so
        session.close()
    if outcome.exit_code:
        print(f"rigd: run {outcome.status}: {outcome.ended}", file=sys.stderr)
    folder = str(recorded.folder.path) if recorded else None
    if args.json:
        out = {"run_folder": folder, **outcome.fields(), "ended": outcome.ended, "segments": outcome.segments}
        if outcome.held:
            out["held"] = outcome.held
        print(json.dumps(out, indent=2))
    else:
        print_table(outcome.segments)
        print(outcome.line + (f"; {outcome.held}" if outcome.held else "")
              + (f"; run folder {folder}" if folder else ""))
    return outcome.exit_code


def _f(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def _hms(s: float) -> str:
    s = max(float(s), 0.0)
    return f"{s:.1f} s" if s < 120 else f"{int(s // 60)} min {s % 60:04.1f} s"


def _remaining(r) -> str:
    if r is None:
        return "?"
    if isinstance(r, list):
        return _hms(r[0]) if abs(r[1] - r[0]) < 0.05 else f"{_hms(r[0])} to {_hms(r[1])}"
    return _hms(r)


def _print_segment(stats: dict, total: int | None = None, file=None) -> None:
    """One progress line as a segment ends (stderr): what it was, how it went, and the
    schedule's elapsed and remaining time."""
    rpm = 60 / (2 * 3.141592653589793)
    n = f"[{stats.get('index', 0) + 1}/{total}] " if total else ""
    head = f"rigd: {n}segment {stats.get('segment')} {stats.get('kind')}"
    kind = stats.get("kind")
    if kind == "mark":
        body = f" {stats.get('text')!r}"
    elif kind == "pause":
        body = f" resumed after {stats.get('duration_s', 0):.1f} s" + (" (motor was stopped)" if stats.get("stop") else "")
    else:
        sp = stats.get("setpoint_rad_s") or 0.0
        body = (f" {sp:g} rad/s ({sp * rpm:.1f} rpm), {stats.get('duration_s', 0):.2f} s: mean "
                f"{_f(stats.get('mean_rad_s'), '.4f')} rad/s, RMS error {_f(stats.get('rms_error_rad_s'), '.2g')} rad/s, "
                f"settled after {_f(stats.get('settle_s'), '.2f')} s")
        if "settled" in stats:
            body += "" if stats["settled"] else " (NOT settled within timeout_s)"
    tail = ""
    if "elapsed_s" in stats:
        tail = f" | elapsed {_hms(stats['elapsed_s'])}, remaining {_remaining(stats.get('remaining_s'))}"
    print(head + body + tail, file=file or sys.stderr, flush=True)


def print_table(segments: list[dict], file=None) -> None:
    """The per-segment results as a table (after a run)."""
    out = file or sys.stdout
    print(f"{'#':>4} {'segment':>9} {'kind':<10} {'setpoint rad/s':>14} {'rpm':>7} {'duration s':>10} "
          f"{'mean rad/s':>11} {'RMS err rad/s':>13} {'settle s':>8}", file=out)
    rpm = 60 / (2 * 3.141592653589793)
    for s in segments:
        if s.get("kind") == "mark":
            print(f"{s['index'] + 1:4d} {s['segment']:>9} {'mark':<10} {s.get('text', '')!r}", file=out)
            continue
        sp = s.get("setpoint_rad_s") or 0.0
        flag = " not settled" if s.get("settled") is False else ""
        print(f"{s['index'] + 1:4d} {s['segment']:>9} {s['kind']:<10} {sp:14.4f} {sp * rpm:7.2f} "
              f"{s.get('duration_s', 0):10.2f} {_f(s.get('mean_rad_s'), '11.4f'):>11} "
              f"{_f(s.get('rms_error_rad_s'), '13.3g'):>13} {_f(s.get('settle_s'), '8.2f'):>8}{flag}", file=out)


def loop_estopped(loop) -> bool:
    from rigd.link import rigd_mavlink as mav
    tel = loop.link.telemetry
    return tel is not None and tel.state == mav.RIG_STATE_ESTOP


def _refuse_latched(args):
    """`rigd run --port` on a rig whose e-stop the host keeps latched (rigd.service.estop_latch):
    refused before the port opens; the latch, or None for --sim."""
    if not args.port:
        return None
    from rigd.service.estop_latch import HostEstopLatch
    latch = HostEstopLatch.for_port(args.port)
    if latch.latched:
        raise ConfigError(f"--port {args.port}: {latch.describe()}: nothing moves until `rigd clear-estop "
                          f"--port {args.port}` (then run again)")
    return latch


def _latch_second_sigint(loop, signals, outcome, latch=None) -> None:
    """A second Ctrl-C latches the e-stop on the rig, and on the host's disk (`latch`); the
    ending then says what the rig said of that e-stop."""
    if signals.estop_requested and latch is not None:
        latch.set("e-stop by a second SIGINT of rigd run")
    done = outcome.stop is not None and outcome.stop.confirmed and outcome.stop.text.startswith("e-stop")
    if signals.estop_requested and not (done and loop_estopped(loop)):
        conf = loop.estop("e-stop by a second SIGINT")
        print(f"rigd: {conf.text}", file=sys.stderr)
        outcome.stop = conf
        if "a second SIGINT" not in outcome.cause:
            outcome.cause += "; e-stop by a second SIGINT"


def _run(schedule, session, settings, loop, signals, on_segment=None, **hooks):
    """The schedule run to its Ending (rigd.service.ending): run_schedule ends every job."""
    from rigd.control.loop import Preempted
    from rigd.service.runner import RunAborted, run_schedule
    try:
        result = run_schedule(schedule, session, settings, loop, on_segment, **hooks)
    except (RunAborted, Preempted) as exc:
        ending = exc.ending
    else:
        ending = result["ending"]
    ending.signum = signals.signal
    return ending


class StopOnSignals:
    """While a run moves the motor: SIGINT, SIGTERM or SIGHUP (the terminal closed) ends the
    segment and stops the motor (confirmed), exit 130, 143 or 129; a second SIGINT latches the
    e-stop on the rig. The handler only sets flags: the loop acts on them at its next tick."""

    def __init__(self, loop):
        self.loop, self.signal, self.estop_requested = loop, None, False

    def _handle(self, signum, frame):
        if self.signal is not None and signum == signal.SIGINT:
            self.estop_requested = self.loop.escalate = True
            return
        self.signal = signum
        self.loop.preempt = signal.Signals(signum).name       # what the motor did: the ending says

    def __enter__(self):
        self._old = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def cmd_identify(args) -> int:
    from rigd.control.loop import Preempted
    from rigd.service.identify import IdentifyLoop, identify
    from rigd.service.ending import conclude
    from rigd.service.runner import RunAborted
    from rigd.sim_command import sim_motor_model
    if not args.sim and not args.port:
        raise ConfigError("give --sim or --port PATH")
    # the loop's life cycle needs a model; identify's own safety checks do not use it
    settings = _loop_settings(args, sim_motor_model())
    session = _session(args)
    loop = IdentifyLoop(session, settings)
    try:
        with StopOnSignals(loop) as signals:      # as `rigd run`: a signal stops, twice e-stops
            try:
                model, report = identify(session, settings, loop)
            except (RunAborted, Preempted) as exc:
                interrupted = isinstance(exc, Preempted)
                ending = conclude(loop, "interrupted" if interrupted else "aborted",
                                  f"interrupted by {exc}" if interrupted else str(exc), signum=signals.signal)
                _latch_second_sigint(loop, signals, ending)
                print(f"rigd: identify {ending.status}: {ending.ended}", file=sys.stderr)
                return ending.exit_code
    finally:
        session.close()
    Path(args.output).write_text(model.to_toml(model.suggested_gains()))
    print(json.dumps({"model": model.model_dump(), **report}, indent=2))
    return 0
