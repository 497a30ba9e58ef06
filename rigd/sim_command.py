"""The seam between rigd and the simulated rigs in sim/: nothing else in rigd imports sim.

`rigd sim`: serve a simulated rig on a pseudo-terminal (the only place rigd reaches sim/)."""
from __future__ import annotations

import signal
import sys

from rigd import _sim_import
from rigd.config import ConfigError

_sim_import.ensure()          # `sim` is rigd's simulated rigs, installed or in the checkout


def add_parser(sub) -> None:
    p = sub.add_parser("sim", help="serve a simulated rig on a pty")
    p.add_argument("--link", required=True, metavar="PATH", help="symlink to create, pointing at the pty")
    p.add_argument("--fil", action="store_true",
                   help="run the real firmware ELF in simavr (firmware-in-the-loop)")
    p.add_argument("--elf", help="firmware ELF for --fil (default: firmware/build/rig.elf)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="garbage=RATE, drop=RATE, unplug=AT_S:FOR_S, tach-dropout=AT_S:FOR_S, "
                        "stall=AT_S:FOR_S, sag=AT_S:FOR_S:VOLTS, estop=AT_S:FOR_S (e-stop input "
                        "open), reset=AT_S (MCU reset, as by USB DTR), misreport=PARAM (virtual "
                        "rig only: RIG_PARAM_VALUE for PARAM says value+1; PARAM is watchdog_ms, "
                        "telemetry_hz, min_edge_us, max_duty, pwm_hz, markers_per_rev or "
                        "overspeed_us). Times are simulated seconds since start (an MCU reset "
                        "does not set them back); repeatable")
    p.add_argument("--realtime", action="store_true",
                   help="throttle simulated time to the wall clock (default: as fast as the reader reads)")
    p.add_argument("--duration", type=float, help="stop after this much simulated time, s")
    p.add_argument("--firmware-version", default=None, metavar="X.Y.Z",
                   help="virtual rig only: the version its HEARTBEAT claims (to test refusal)")
    p.add_argument("--seed", type=int, default=1, help="seed of the fault and noise generators")
    p.set_defaults(func=cmd_sim)


def sim_motor_model():
    """The exact motor model of the simulated rigs' motor (tests and --sim runs)."""
    from rigd.control.model import MotorModel
    from sim.plant import MotorParams
    return MotorModel.from_plant_params(MotorParams())


def make_device(fil: bool, faults=(), elf=None, firmware_version=None, seed: int = 1,
                tether: tuple[str, list[str]] | None = None):
    """A simulated rig with the default plant (thesis motor, spiderwire tether load), and the
    parsed faults. With an estop or reset fault the device comes wrapped so that stepping it
    applies them (in-process lockstep); serving it on a pty does too. `tether` = (preset,
    overrides): the load is that MuJoCo tether in lockstep with the arm (what a rendered
    camera sees: `device.plant.load.twin`) instead of the steady table."""
    device, parsed = _make_device(fil, faults, elf, firmware_version, seed, tether)
    if parsed.estop or parsed.reset or parsed.mute:
        from sim.faults import FaultDriven
        device = FaultDriven(device, parsed)
    return device, parsed


def _make_device(fil: bool, faults, elf, firmware_version, seed: int, tether=None):
    from sim.faults import Faults
    from sim.plant import MotorPlant
    from sim.tether_load import SteadyTetherLoad, TwinTetherLoad
    try:
        parsed = Faults.parse(list(faults), seed=seed)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    plant = MotorPlant(load=SteadyTetherLoad() if tether is None else TwinTetherLoad(*tether))
    if fil:
        from sim.fil.harness import DEFAULT_ELF, FilError, FirmwareInTheLoop
        if firmware_version:
            raise ConfigError("--firmware-version: only the virtual rig can pretend; the ELF says its own")
        if parsed.misreport:
            raise ConfigError("--fault misreport: only the virtual rig can misreport; the ELF reports "
                              "what it holds (drop --fil, or the fault)")
        try:
            device = FirmwareInTheLoop(plant, elf or DEFAULT_ELF, faults=parsed)
        except FilError as exc:
            raise ConfigError(str(exc)) from None
        for fault, method in (("estop", "set_estop_input"), ("reset", "reset")):
            if getattr(parsed, fault) and not hasattr(device, method):
                device.close()
                raise ConfigError(f"--fault {fault}: this firmware-in-the-loop harness has no {method}()")
        return device, parsed
    from sim.virtual_rig import FIRMWARE_VERSION, VirtualRig
    version = FIRMWARE_VERSION
    if firmware_version:
        try:
            version = tuple(int(x) for x in firmware_version.split("."))
            assert len(version) == 3 and all(0 <= v < 256 for v in version)
        except (ValueError, AssertionError):
            raise ConfigError(f"--firmware-version {firmware_version}: expected X.Y.Z") from None
    return VirtualRig(plant, faults=parsed, firmware_version=version), parsed


def cmd_sim(args) -> int:
    from sim.pty_server import serve_pty
    device, faults = make_device(args.fil, args.fault, args.elf, args.firmware_version, args.seed)
    what = "firmware in the loop" if args.fil else "virtual rig"
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    signal.signal(signal.SIGINT, lambda *_: stopping.append(1))
    print(f"rigd sim: {what} on {args.link}", file=sys.stderr, flush=True)
    try:
        serve_pty(device, args.link, realtime=args.realtime, stop=lambda: bool(stopping),
                  duration_s=args.duration, faults=faults)
    finally:
        getattr(device, "close", lambda: None)()
    return 0
