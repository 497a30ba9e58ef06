"""`rigd run` and `rigd identify` (contracts in README)."""
from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from rigd.config import ConfigError
from rigd.service.ending import conclude
from rigd.service.lines import RunProgress, lead_in_text, print_plan, print_table, say
from rigd.service.target import (add_camera_options, add_target_options, camera_plan, check_sim_faults, loop_settings,
                                 motor_model, open_record, open_session, session_with_cameras, twin_config)


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="run a speed schedule")
    p.add_argument("schedule", help="schedule TOML")
    add_target_options(p)
    p.add_argument("--model", help="identified motor model (rigd identify); default: the sim motor's")
    p.add_argument("--dry-run", action="store_true", help="print the setpoint profile; move nothing")
    p.add_argument("--from", dest="from_segment", metavar="SEGMENT",
                   help="start at this segment (its path as the run and --dry-run print it), after a settle to "
                        "the setpoint it starts from")
    p.add_argument("--resume", metavar="RUN", help="continue after the last segment the run folder RUN "
                   "completed (its path, its name, or latest, under --runs-dir); the same schedule")
    from rigd.display_units import add_option
    add_option(p)                                 # --units for the final table
    p.add_argument("--json", action="store_true")
    p.add_argument("--runs-dir", help="root of run folders (default ~/.local/share/rigd/runs)")
    p.add_argument("--no-record", action="store_true", help="no run folder")
    p.add_argument("--twin-preset", default="spiderwire-58in", action=_Given,
                   help="the lockstep twin: a preset, or 'none' (default: %(default)s, the rig's own line)")
    p.set_defaults(twin_preset_given=False)
    from rigd.service.target import TWIN_ACCURATE_HELP
    p.add_argument("--twin-accurate", action="store_true", help=TWIN_ACCURATE_HELP)
    p.add_argument("--serve-port", type=int, help="serve the Rerun stream on this port for a viewer")
    from rigd.service.serve_cli import SOCKET_HELP
    p.add_argument("--socket", metavar="PATH", help="without --sim/--port: " + SOCKET_HELP)
    add_camera_options(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("view", help="open a run folder's recording in the Rerun viewer")
    from rigd.record.run_names import add_run_argument
    add_run_argument(p)                   # RUN_DIR: a path, a name or latest
    p.add_argument("--web", action="store_true", help="serve Rerun's web viewer on loopback; print the URL")
    p.add_argument("--web-port", type=int, default=9090)
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("export", help="a run folder's scalar channels as one CSV, its segments as another")
    add_run_argument(p)
    p.add_argument("--csv", help="the scalar channels on the control ticks ('-': stdout)")
    p.add_argument("--segments", metavar="CSV", help="one row per segment: the report's statistics, and "
                                                    "tip radius and verticality of each hold ('-': stdout)")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("identify", help="staircase test: identify the duty-to-speed model")
    add_target_options(p)
    p.add_argument("-o", "--output", required=True, help="motor.toml to write")
    p.add_argument("--json", action="store_true", help="the model, its stairs and the stop as one JSON document "
                                                       "(default: in words)")
    p.set_defaults(func=cmd_identify)


def cmd_view(args) -> int:
    import os
    import shutil
    rrd = Path(args.run_dir) / "run.rrd"
    if not rrd.exists():
        raise ConfigError(f"{args.run_dir}: no run.rrd (is it a run folder?)")
    if not args.web and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # the native viewer would only fail in winit with a stack of its own log lines
        raise ConfigError(f"no display ($DISPLAY and $WAYLAND_DISPLAY are unset) for the native viewer: "
                          f"`rigd view {args.run_dir} --web` serves it to a browser")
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
        # its gRPC server (for SDKs to log into) binds 0.0.0.0 unless told; --port auto: a
        # viewer of its own, rather than pushing the files into whatever holds 9876 (a live run's server)
        cmd = [viewer, "--bind", "127.0.0.1", "--port", "auto", *parts] + \
            ([str(bp)] if bp.exists() and len(parts) > 1 else [])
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


class _Given(argparse.Action):
    """Stores the value and that it was given (`DEST_given`): a daemon's job says this side's
    --twin-preset is not used only where the user gave one."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        setattr(namespace, f"{self.dest}_given", True)


def _start_point(args, schedule):
    """Where the run starts: --resume RUN (after the last segment it completed), --from
    SEGMENT, else None (the beginning). One line for anything wrong, before anything moves."""
    from rigd.service.resume import ResumePoint, latest_of, resume_point
    for flag, value in (("--resume", args.resume), ("--from", args.from_segment)):
        if value is not None and not value.strip():       # an empty "$RUN" must not run it all
            raise ConfigError(f"{flag}: empty; give {'a run folder, its name or latest' if flag == '--resume' else 'a segment path'}")
    if args.from_segment is not None and args.resume is not None:
        raise ConfigError("--from and --resume: give one (--resume works out the segment itself)")
    # a daemon's job: the daemon plans its shape segments on its own twin, so their parts here
    # could differ; a shape segment is named to it by its number (it starts it from its path)
    planned = not (schedule.shapes() and not (args.dry_run or args.sim or args.port))
    if args.resume is not None:
        from rigd.record.run_names import resolve, runs_root
        if args.resume == "latest":                        # the newest run of this schedule
            return resume_point(latest_of(runs_root(args.runs_dir), schedule), schedule, planned)
        return resume_point(resolve(args.resume, args.runs_dir), schedule, planned)
    if args.from_segment is not None and not planned:
        top = args.from_segment.split(".")[0]
        if top in {n for n, _ in schedule.shapes()}:
            return ResumePoint(top, -1, None, f"from shape segment {top} again from its start on the daemon's plan "
                                              "(its path lands the line on its branch)")
        return ResumePoint(args.from_segment, -1, None, f"from segment {args.from_segment}")
    if args.from_segment is not None:
        from rigd.service.engine import segment_index
        try:
            primitives = schedule.primitives()
            index = segment_index(primitives, args.from_segment)
        except ValueError as exc:
            raise ConfigError(f"--from {args.from_segment}: {args.schedule}: {exc}") from None
        path = primitives[index][0]
        again = "" if path == args.from_segment else f" (shape segment {primitives[index][1].shape_tag['segment']} " \
            "from its start: its path lands the line on its branch)"
        return ResumePoint(path, index, None, f"from segment {path}{again}")
    return None


def _resolve_shapes(args, schedule) -> None:
    """Shape segments inverted on the twin this run runs with (--twin-preset), within the
    schedule's and the rig's speed limit; one line (exit 2) for a shape that cannot be held.
    A job for the daemon is resolved again there, against the daemon's twin."""
    if not schedule.shapes():
        return
    from rigd.schedule.model import ScheduleError
    from rigd.schedule.shape import resolve, speed_limit
    from rigd.service.target import settings_of
    cfg = None
    if args.twin_preset != "none":
        from rigd.twin.presets import load_twin_config
        cfg = load_twin_config(args.twin_preset, accurate=args.twin_accurate, option="--twin-accurate")
    try:
        resolve(schedule, cfg, speed_limit(schedule, settings_of(args).control.max_speed_rad_s), args.twin_preset,
                str(args.schedule), cameras=bool(args.camera))
    except ScheduleError as exc:
        raise ConfigError(str(exc)) from None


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


def _refuse_too_fast(args, schedule, limit: float) -> None:
    """A speed above control.max_speed_rad_s, refused in one line naming where the file asks
    for it (the schedule's own max_speed_rad_s is checked as it loads): a dry run and a run alike."""
    refused = schedule.speed_refusal(args.schedule, limit)
    if refused:
        raise ConfigError(refused)


def cmd_run(args) -> int:
    from rigd.schedule.model import ScheduleError, load_schedule
    from rigd.schedule.profile import dry_run
    try:
        schedule = load_schedule(args.schedule)         # validated before anything moves
    except ScheduleError as exc:
        raise ConfigError(str(exc)) from None
    if args.dry_run or args.sim or args.port:           # a daemon's job: resolved there, on its own twin
        _resolve_shapes(args, schedule)                 # shape segments -> speeds, or refused in one line
    if args.resume and not (args.sim or args.port or args.runs_dir or args.dry_run):
        from rigd.service.serve_cli import daemon_runs_dir    # a daemon's runs are where it records
        args.runs_dir = daemon_runs_dir(args)
    start = _start_point(args, schedule)               # --from / --resume, checked before anything moves
    from rigd.display_units import chosen
    units = chosen(args)                               # a bad --units: one line, nothing moved
    if args.dry_run:
        from rigd.service.target import settings_of   # the run's limits, refused in the run's own line
        _refuse_too_fast(args, schedule, settings_of(args).control.max_speed_rad_s)
        for c in camera_plan(args)[0]:             # a dry run checks the whole command line
            c.close()
        plan = dry_run(schedule)
        from rigd.schedule.shape import plan_lines, plan_rows
        if schedule.shapes():
            plan["shapes"] = plan_rows(schedule)
        if start:                                  # what the run would run, and from where
            plan["starts_at"] = {"segment": start.segment, "index": start.index, "words": start.words}
            say(f"rigd: the run would start {start.words}, after a lead-in settle: segments before it are skipped")
        if args.json:
            print(json.dumps(plan, indent=2))
        else:
            print_plan(plan)
            for line in plan_lines(plan.get("shapes", [])):
                print(line)
        return 0
    if not args.sim and not args.port:
        given = [o for o, v in (("--camera", args.camera), ("--camera-cal", args.camera_cal),
                                ("--sim-tether", args.sim_tether)) if v]
        if given:
            raise ConfigError(f"{given[0]}: a job for the daemon uses the daemon's cameras (`rigd serve "
                              f"--camera ...`); give --sim or --port to run with cameras in this process")
        from rigd.service.serve_cli import run_on_daemon
        return run_on_daemon(args, start, shapes=bool(schedule.shapes()))
    from rigd.control.loop import ControlLoop
    model = motor_model(args)
    settings = loop_settings(args, model)        # validated before anything moves
    _refuse_too_fast(args, schedule, settings.max_speed_rad_s)
    twin_cfg = twin_config(args)
    _refuse_unrunnable(args, schedule, twin_cfg)
    latch = _refuse_latched(args)
    check_sim_faults(args)                        # before a run folder is made for nothing
    cameras, tether = camera_plan(args)
    try:
        recorded, tlog = open_record(args, schedule.name, schedule.model_dump(), settings, twin_cfg,
                                      [c.name for c in cameras])
    except BaseException:
        for c in cameras:
            c.close()
        raise
    if recorded and tether:
        recorded.folder.update(sim_tether={"preset": tether[0], "overrides": tether[1]})
    if recorded and start:
        recorded.folder.update(resumed=start.fields())
    try:
        session = session_with_cameras(args, tlog, tether, recorded, settings, cameras)
    except (ConfigError, KeyboardInterrupt) as exc:
        if recorded:
            why = str(exc) if isinstance(exc, ConfigError) else "interrupted while connecting"
            recorded.close(f"not started: {why}; the motor was not driven by this job", stop_confirmed=None,
                           status="interrupted" if isinstance(exc, KeyboardInterrupt) else "aborted")
        raise
    if recorded:
        recorded.link_summary = session.link.summary
    if recorded and recorded.recording.url:
        print(f"rigd: live view: rerun {recorded.recording.url}", file=sys.stderr, flush=True)
    loop = ControlLoop(session, settings, on_sample=recorded.on_sample if recorded else None,
                       on_event=recorded.on_event if recorded else None)
    loop.on_warning = lambda text: say(f"rigd: warning: {text}")
    if recorded and recorded.twin:
        loop.load_torque = recorded.twin.load_torque
    keys = KeyResume() if (schedule.has_pause() or schedule.end == "hold") and sys.stdin.isatty() else None
    progress = RunProgress(len(schedule.primitives()))
    hooks = {
        "on_segment": lambda stats: (recorded and recorded.camera_hold(stats, loop.time_s),
                                     progress.segment(stats)),
        "resume": keys,
        "twin": recorded.twin if recorded else None,
        "cameras": recorded.cameras if recorded else None,   # a shape hold's outer loop measures on them
        "on_pause": lambda what: (keys and keys.arm(), say(f"rigd: {what}: press Enter to resume")),
        "on_hold": lambda sp: (keys and keys.arm(), say(
            f"rigd: schedule done; holding {sp:g} rad/s (end = \"hold\"): "
            + ("Enter or " if keys else "") + "Ctrl-C stops the motor")),
        "from_segment": start.segment if start else None,
        "on_lead_in": lambda stats: say(lead_in_text(stats, start.segment)),
    }
    if start:
        say(f"rigd: resuming {start.words}")
    with StopOnSignals(loop) as signals:
        try:
            if recorded:
                say(f"rigd: run folder {recorded.folder.path}")
            try:
                outcome = _run(schedule, session, settings, loop, signals, **hooks)
            finally:
                progress.close()
            _latch_second_sigint(loop, signals, outcome, latch)
        except BaseException as exc:              # a bug: the run folder still ends truthfully
            outcome = getattr(exc, "ending", None) or conclude(loop, "aborted", f"{type(exc).__name__}: {exc}")
            _close_record(recorded, session, loop, outcome)
            session.close()
            raise
        _close_record(recorded, session, loop, outcome)
        if _latch_second_sigint(loop, signals, outcome, latch) and recorded:   # a second Ctrl-C while it closed
            recorded.folder.update(ended=outcome.ended, **outcome.fields())
        from rigd.service.pace import report
        report(session, args.speedup if args.sim else None)    # a --speedup not reached says so
        session.close()
    if outcome.exit_code:
        say(f"rigd: run {outcome.status}: {outcome.ended}" + (f"; {outcome.cut_text}" if outcome.cut else ""))
    folder = str(recorded.folder.path) if recorded else None
    if args.json:
        out = {"run_folder": folder, **outcome.fields(), "ended": outcome.ended, "segments": outcome.segments}
        if outcome.held:
            out["held"] = outcome.held
        print(json.dumps(out, indent=2))
    else:
        print_table(outcome.segments, units=units)
        from rigd.record.shape_results import cut_line, result_lines
        for line in result_lines(outcome.segments) + [x for x in [cut_line(outcome.cut)] if x]:
            print(line)
        print(outcome.line + (f"; {outcome.held}" if outcome.held else "")
              + (f"; run folder {folder}" if folder else ""))
    return outcome.exit_code


def _close_record(recorded, session, loop, outcome) -> None:
    """The run folder's end: run.json from the Ending (status, ended, stop_confirmed, exit code)."""
    if not recorded:
        return
    recorded.link_stats(loop.time_s, session.link.summary())
    recorded.close(outcome.ended, firmware_version=session.link.firmware_version,
                   segments=outcome.segments, **outcome.fields(),
                   rejected_edges=sum(s.get("rejected_edges") or 0 for s in outcome.segments),
                   **({"held": outcome.held} if outcome.held else {}))
    if recorded.folder.final_error:                # close() never raises: this is where it shows
        say(f"rigd: {recorded.folder.final_error}")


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
    if args.port == "auto":                       # the latch is the real port's
        from rigd.link.ports import resolve
        args.port = resolve("auto")
    latch = HostEstopLatch.for_port(args.port)
    if latch.latched:
        raise ConfigError(f"--port {args.port}: {latch.describe()}: nothing moves until `rigd clear-estop "
                          f"--port {args.port}` (then run again)")
    return latch


def _latch_second_sigint(loop, signals, outcome, latch=None) -> bool:
    """A second Ctrl-C latches the e-stop on the rig, and on the host's disk (`latch`); the
    ending then says what the rig said of that e-stop. True when it sent one now."""
    if signals.estop_requested and latch is not None and not latch.latched:
        unkept = latch.set("e-stop by a second SIGINT of rigd run")
        if unkept:                                # an MCU reset would then forget the e-stop
            say(f"rigd: {unkept}")
    done = outcome.stop is not None and outcome.stop.confirmed and outcome.stop.is_estop
    if signals.estop_requested and not (done and loop_estopped(loop)):
        conf = loop.estop("e-stop by a second SIGINT")
        say(f"rigd: {conf.text}")
        outcome.stop = conf
        if "a second SIGINT" not in outcome.cause:
            outcome.cause += "; e-stop by a second SIGINT"
        return True
    return False


def _run(schedule, session, settings, loop, signals, on_segment=None, **hooks):
    """The schedule run to its Ending through the one engine (rigd.service.engine); a bug
    comes back as the Ending's error, raised here once the motor is stopped."""
    from rigd.service.engine import run_schedule
    ending = run_schedule(schedule, session, settings, loop, on_segment, **hooks)
    ending.signum = signals.signal
    if ending.error is not None:              # what the motor did, before the bug's report
        say(f"rigd: {ending.line}")
        raise ending.error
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


def _check_model_output(path: str) -> None:
    """`rigd identify -o FILE`: a file that can be written, checked before the motor turns."""
    import os
    out = Path(path)
    if out.is_dir():
        raise ConfigError(f"-o {path}: a folder; give the motor model's file name (e.g. motor.toml)")
    folder = out.parent if str(out.parent) else Path(".")
    if not folder.is_dir():
        raise ConfigError(f"-o {path}: its folder {folder} does not exist")
    if not os.access(folder, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise ConfigError(f"-o {path}: not writable")


def cmd_identify(args) -> int:
    from rigd.control.loop import Preempted
    from rigd.service.identify import IdentifyLoop, identify
    from rigd.control.loop import RunAborted
    from rigd.sim_command import sim_motor_model
    if not args.sim and not args.port:
        raise ConfigError("give --sim or --port PATH")
    _check_model_output(args.output)              # before a minute of staircase, not after it
    # the loop's life cycle needs a model; identify's own safety checks do not use it
    settings = loop_settings(args, sim_motor_model())
    latch = _refuse_latched(args)                 # as `rigd run --port`: a latched rig moves for neither

    def progress(event: str, f: dict) -> None:    # a line per phase as it ends: a minute is long to wait
        if args.quiet:
            return
        if event == "probe":
            text = (f"probing: duty up {f['duty_per_s']:g} per s until {f['headroom']:.0%} of "
                    f"{f['limit_rad_s']:g} rad/s (at most {f['max_s']:.0f} s)")
        elif event == "probed":
            text = (f"{f['stairs']} stairs of {f['stair_s']:g} s, duty {f['low_duty']:.3f} to "
                    f"{f['top_duty']:.3f}")
        elif event == "stair":
            speed = "no steady speed" if f["omega_rad_s"] is None else f"{f['omega_rad_s']:.2f} rad/s"
            text = f"stair {f['index']}/{f['count']}: duty {f['duty']:.3f} -> {speed}"
        else:
            text = f"step: duty {f['from_duty']:.3f} -> {f['to_duty']:.3f} ({f['seconds']:g} s), for tau"
        say(f"rigd identify: {text}")

    session = open_session(args)
    loop = IdentifyLoop(session, settings)
    try:
        with StopOnSignals(loop) as signals:      # as `rigd run`: a signal stops, twice e-stops
            try:
                model, report = identify(session, settings, loop, progress)
            except (RunAborted, Preempted) as exc:
                interrupted = isinstance(exc, Preempted)
                ending = conclude(loop, "interrupted" if interrupted else "aborted",
                                  f"interrupted by {exc}" if interrupted else str(exc), signum=signals.signal)
                _latch_second_sigint(loop, signals, ending, latch)
                print(f"rigd: identify {ending.status}: {ending.ended}", file=sys.stderr)
                return ending.exit_code
            ending = conclude(loop, "completed", "identify completed")   # its stop, as the rig said
            _latch_second_sigint(loop, signals, ending, latch)
    finally:
        session.close()
    if ending.stop_confirmed is False:            # the model is good; the motor may not be stopped
        print(f"rigd: identify {ending.ended}", file=sys.stderr)
    try:
        Path(args.output).write_text(model.to_toml(model.suggested_gains()))
    except OSError as exc:                        # the folder went away meanwhile, the disk filled
        raise ConfigError(f"-o {args.output}: cannot write the model ({exc.strerror or exc})") from None
    if args.json:
        print(json.dumps({"model": model.model_dump(), **report, "stop": ending.fields()["stop"],
                          "output": str(Path(args.output).absolute())}, indent=2))
        return ending.exit_code
    m, gains, stairs = model, model.suggested_gains(), report["stairs"]
    print(f"motor model: a {m.a_duty_per_rad_s:.4g} duty per rad/s, b {m.b_duty:.4g} duty (friction), "
          f"tau {m.tau_s:.3g} s; full duty would turn it at about {(1 - m.b_duty) / m.a_duty_per_rad_s:.0f} rad/s")
    print(f"  {len(stairs)} stairs: duty {stairs[0]['duty']:.3f} to {stairs[-1]['duty']:.3f} gave "
          f"{stairs[0]['omega_rad_s']:.2f} to {stairs[-1]['omega_rad_s']:.2f} rad/s; step duty "
          f"{report['step']['from_duty']:.3f} -> {report['step']['to_duty']:.3f} for tau")
    print(f"  suggested gains: kp {gains['kp_duty_per_rad_s']:.4g} duty per rad/s, ki {gains['ki_duty_per_rad']:.4g} "
          f"duty per rad, observer gain {gains['observer_gain']:g}")
    print(f"  {ending.fields()['stop']}")
    print(f"wrote motor model to {args.output}")
    return ending.exit_code
