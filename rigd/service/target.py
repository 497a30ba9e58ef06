"""What a command runs on, from its command line: the settings (--config, --set), the motor
model, the session (an in-process simulated rig or a serial port), the cameras and the run
folder with its recording and lockstep twin. `rigd run`, `rigd identify` and `rigd serve`
build theirs here; each is checked before anything is written or moves."""
from __future__ import annotations

import math
import sys

from rigd.config import ConfigError


def speedup(text: str):
    if text == "max":
        return None
    try:
        v = float(text)
        assert v > 0
        return v
    except (ValueError, AssertionError):
        raise ConfigError(f"--speedup {text}: expected a positive number or max") from None


def add_target_options(p) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--sim", action="store_true", help="an in-process simulated rig, in virtual time")
    g.add_argument("--port", help="the rig's serial port (or a `rigd sim` pty), in real time")
    p.add_argument("--fil", action="store_true", help="with --sim: the real firmware in simavr")
    p.add_argument("--speedup", default="max", help="with --sim: N times real time, or max (default)")
    p.add_argument("--fault", action="append", default=[], help="with --sim: as `rigd sim --fault`")
    p.add_argument("--config", help="rigd settings TOML ([link], [control]); unknown keys rejected")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one setting, e.g. control.kp=0.05 (repeatable)")


def add_camera_options(p) -> None:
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


def camera_plan(args):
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


def session_with_cameras(args, tlog, tether, recorded, settings, cameras):
    """The session, with the prepared cameras attached to the recording; on a failure the
    cameras (and the session, if it opened) are closed before the error goes on."""
    try:
        session = open_session(args, tlog, tether)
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
            clock = McuClock(min_delay_s=serial_frame_s(TELEMETRY_FRAME_BYTES, settings_of(args).link.baud))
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


def settings_of(args):
    from rigd.config import load_rigd_config
    return load_rigd_config(args.config, args.overrides)


def loop_settings(args, model):
    from rigd.control.loop import LoopSettings
    cfg = settings_of(args)
    control = cfg.control
    if control.twin_feedforward and model.duty_per_nm is None:
        raise ConfigError("control.twin_feedforward: the motor model has no duty_per_nm (add it to "
                          "motor.toml from the motor's data: R / (k V))")
    return LoopSettings.from_config(control, model, cfg.link)


TWIN_ACCURATE_HELP = ("the lockstep twin at its preset's accurate setting (its [accurate] table: for the rig's "
                      "line 116 links at 0.5 ms, about 0.4x real time here); with --sim only: in step with "
                      "virtual time it slows the run, and it could not keep up with a rig in real time")


def twin_config(args):
    if args.twin_accurate:
        _check_twin_accurate(args)
    if args.no_record or args.twin_preset == "none":
        return None
    from rigd.twin.presets import load_twin_config
    return load_twin_config(args.twin_preset, accurate=args.twin_accurate, option="--twin-accurate")


def _check_twin_accurate(args) -> None:
    # in real time the twin's process would be handed ever longer stretches to catch up
    # (each 2.8x the last at 0.36x real time) until one took over its 2 s answer limit: a
    # restart every few seconds, not a lagging twin
    if args.port:
        raise ConfigError("--twin-accurate: the accurate twin steps at about 0.4x real time and cannot follow "
                          "a rig in real time (--port); use it with --sim, or `rigd twin run --accurate` afterwards")
    if args.no_record or args.twin_preset == "none":
        raise ConfigError("--twin-accurate: this run has no twin (--no-record or --twin-preset none)")


def open_record(args, name: str, schedule: dict, settings, twin_cfg, cameras=()):
    """The run folder, recording and lockstep twin (None when --no-record)."""
    if args.no_record:
        return None, None
    from rigd.record.run_folder import DEFAULT_ROOT, RunFolder
    from rigd.service.recorded import RecordedRun
    from rigd.twin.lockstep import LockstepTwin
    meta = {"schedule": schedule, "target": "port " + args.port if args.port else
            ("sim (firmware in simavr)" if args.fil else "sim (virtual rig)"),
            "config": settings_of(args).model_dump(), "motor_model": settings.model.model_dump(),
            "twin": twin_cfg.model_dump() if twin_cfg else None,
            "twin_preset": args.twin_preset if twin_cfg else None,
            "twin_accurate": args.twin_accurate if twin_cfg else None}
    root = args.runs_dir or DEFAULT_ROOT
    try:
        folder = RunFolder(root, name, meta)
    except OSError as exc:                      # a full or read-only disk at the start: nothing moved
        raise ConfigError(f"--runs-dir {root}: cannot start a run folder there ({exc.strerror or exc}); "
                          "free the disk or give another --runs-dir, or --no-record") from None
    twin = None
    if twin_cfg and args.port:               # real time: the physics in a process of its own
        from rigd.twin.twin_process import TwinProcess
        twin = LockstepTwin(twin_cfg, threaded=True, twin=TwinProcess(twin_cfg))
    elif twin_cfg:                           # virtual time: in process, deterministic
        twin = LockstepTwin(twin_cfg, threaded=False)
    return RecordedRun(folder, twin, args.serve_port, cameras=tuple(cameras)), folder.tlog


def check_sim_faults(args) -> None:
    """--fault for --sim: each one parses, and none is a fault of a serial line it has not."""
    if not args.sim or not args.fault:
        return
    port_only = [f for f in args.fault if f.partition("=")[0] in ("garbage", "drop", "unplug")]
    if port_only:
        raise ConfigError(f"--fault {port_only[0]}: a fault of the serial line; --sim has none (run "
                          "`rigd sim --realtime --link PTY --fault ...` and `--port PTY`)")
    from sim.faults import Faults
    try:
        Faults.parse(list(args.fault))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def open_session(args, tlog=None, tether=None):
    from rigd.service.runner import PortSession, SimSession
    if args.port:
        from rigd.link.link import LinkError
        if args.port == "auto":
            from rigd.link.ports import resolve
            args.port = resolve("auto")
        link_cfg = settings_of(args).link.model_copy(update={"port": args.port, "tlog": str(tlog) if tlog else None})
        try:
            return PortSession(args.port, link_cfg)
        except LinkError as exc:
            raise ConfigError(str(exc)) from None
        except (OSError, ValueError) as exc:     # pyserial's SerialException is an OSError
            hint = "" if "rigd link list" in str(exc) else " (`rigd link list` shows the ports there are)"
            raise ConfigError(f"--port {args.port}: cannot open it as a serial port: {exc}{hint}") from None
    check_sim_faults(args)
    from rigd.sim_command import make_device
    device, _ = make_device(args.fil, args.fault, tether=tether)
    return SimSession(device, speedup(args.speedup), tlog=tlog)


def motor_model(args):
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
