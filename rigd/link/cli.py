"""`rigd link monitor`: watch a rig's link (contract: the JSON keys below); `rigd link list`:
the serial ports, their USB identity and which of them answer as the rig."""
from __future__ import annotations

import json
import sys
import time

from rigd.config import ConfigError, LinkConfig


def add_parser(sub) -> None:
    link = sub.add_parser("link", help="the serial link to the rig")
    lsub = link.add_subparsers(dest="link_command", required=True)
    p = lsub.add_parser("monitor", help="connect, watch telemetry, print link statistics")
    p.add_argument("--port", required=True, help="device path, pyserial URL, or auto (the one rig)")
    p.add_argument("--seconds", type=float, default=5.0, metavar="S", help="watch this long, s")
    p.add_argument("--tlog", help="also write all traffic to this .tlog")
    p.add_argument("--json", action="store_true", help="one JSON object at the end (the link statistics)")
    p.set_defaults(func=cmd_monitor)
    p = lsub.add_parser("list", help="serial ports: USB VID:PID, serial number, rig firmware where it answers")
    p.add_argument("--no-probe", action="store_true",
                   help="do not open the ports (opening resets an Arduino) to ask for the firmware")
    p.add_argument("--all", action="store_true", help="probe every port, not only likely boards")
    p.add_argument("--timeout", type=float, default=3.0, metavar="S", help="wait this long for a HEARTBEAT, s")
    p.add_argument("--json", action="store_true", help="one JSON array, one object per port")
    p.set_defaults(func=cmd_list)


def cmd_list(args) -> int:
    from rigd.link.ports import candidates, list_ports, probe_all
    ports = list_ports()
    if not args.no_probe:
        probe_all(ports if args.all else candidates(ports), args.timeout)
    if args.json:
        print(json.dumps([p.to_json() for p in ports], indent=2))
        return 0
    if not ports:
        print("no serial ports (is the board plugged in? `rigd doctor` checks the setup)", file=sys.stderr)
        return 0
    rows = [("PORT", "USB", "SERIAL", "DESCRIPTION", "RIG")]
    for p in ports:
        name = p.name if p.name == p.device else f"{p.name} -> {p.device}"
        rows.append((name, p.usb_id or "-", p.serial_number or "-", p.board or p.description or "-",
                     p.firmware and f"firmware {p.firmware} (dialect {p.dialect})" or p.answer or "-"))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[4])
    return 0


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
        print(f"watched {args.port} for {args.seconds:g} s: {summary.get('frames', 0)} frames, "
              f"{summary.get('bad_crc', 0)} bad CRC, firmware {summary.get('firmware_version') or 'unknown'}")
    return 0
