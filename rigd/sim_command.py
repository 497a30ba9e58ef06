"""`rigd sim`: serve a simulated rig on a pseudo-terminal (the only place rigd reaches sim/)."""
from __future__ import annotations

import signal
import sys

from rigd.config import ConfigError


def add_parser(sub) -> None:
    p = sub.add_parser("sim", help="serve a simulated rig on a pty")
    p.add_argument("--link", required=True, metavar="PATH", help="symlink to create, pointing at the pty")
    p.add_argument("--fil", action="store_true",
                   help="run the real firmware ELF in simavr (firmware-in-the-loop)")
    p.add_argument("--elf", help="firmware ELF for --fil (default: firmware/build/rig.elf)")
    p.add_argument("--realtime", action="store_true",
                   help="throttle simulated time to the wall clock (default: as fast as the reader reads)")
    p.add_argument("--duration", type=float, help="stop after this much simulated time, s")
    p.set_defaults(func=cmd_sim)


def cmd_sim(args) -> int:
    if not args.fil:
        raise ConfigError("rigd sim: the virtual rig (without --fil) is not built yet; use --fil")
    from sim.fil.harness import DEFAULT_ELF, FilError, FirmwareInTheLoop
    from sim.plant import MotorPlant
    try:
        fil = FirmwareInTheLoop(MotorPlant(), args.elf or DEFAULT_ELF)
    except FilError as exc:
        raise ConfigError(str(exc)) from None
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    signal.signal(signal.SIGINT, lambda *_: stopping.append(1))
    print(f"rigd sim: firmware in the loop on {args.link}", file=sys.stderr, flush=True)
    try:
        fil.serve(args.link, realtime=args.realtime, stop=lambda: bool(stopping), duration_s=args.duration)
    finally:
        fil.close()
    return 0
