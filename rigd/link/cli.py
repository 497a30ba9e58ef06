"""`rigd link monitor`: watch a rig's link (contract: the JSON keys below)."""
from __future__ import annotations

import json
import sys
import time

from rigd.config import ConfigError, LinkConfig


def add_parser(sub) -> None:
    link = sub.add_parser("link", help="the serial link to the rig")
    lsub = link.add_subparsers(dest="link_command", required=True)
    p = lsub.add_parser("monitor", help="connect, watch telemetry, print link statistics")
    p.add_argument("--port", required=True, help="device path or pyserial URL")
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--tlog", help="also write all traffic to this .tlog")
    p.add_argument("--json", action="store_true", help="one JSON object at the end")
    p.set_defaults(func=cmd_monitor)


def cmd_monitor(args) -> int:
    from rigd.link.link import LinkError, RigLink
    if args.seconds <= 0:
        raise ConfigError(f"--seconds {args.seconds}: must be > 0")
    link = RigLink(LinkConfig(port=args.port, tlog=args.tlog))
    try:
        link.open()
    except LinkError as exc:
        print(f"rigd: error: {exc}", file=sys.stderr)
        return 1
    try:
        end = time.monotonic() + args.seconds
        while time.monotonic() < end:
            time.sleep(0.25)
            if not args.json:
                s = link.summary()
                sys.stdout.write("\r" + "  ".join(f"{k}={v}" for k, v in s.items()) + "   ")
                sys.stdout.flush()
    finally:
        link.close()
    summary = link.summary()
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print()
    return 0
