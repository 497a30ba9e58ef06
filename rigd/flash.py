"""`rigd flash`: build the firmware if missing or stale, flash it through the Arduino
bootloader with avrdude, then confirm the running firmware's version and dialect by its
HEARTBEAT. Every failure is one line that says what to do."""
from __future__ import annotations

import logging
import re
import shutil
import subprocess
import sys
from pathlib import Path

from rigd.config import ConfigError

log = logging.getLogger("rigd.flash")

MCU = "m328p"
SIGNATURE = "0x1e950f"          # ATmega328P


class FlashError(ConfigError):
    pass


def add_parser(sub) -> None:
    p = sub.add_parser("flash", help="build and flash the rig firmware, then confirm it answers")
    p.add_argument("--port", default="auto", help="the board's serial port, or auto (the one board; default)")
    p.add_argument("--hex", help="flash this Intel HEX instead of building firmware/build/rig.hex "
                                 "(what an installed rigd without its source tree needs)")
    p.add_argument("--no-build", action="store_true", help="flash the built HEX as it is")
    p.add_argument("--baud", type=int, default=115200,
                   help="the bootloader's baud rate (Uno/Optiboot 115200; an old Nano bootloader 57600)")
    p.add_argument("--programmer", default="arduino", help="avrdude -c (default arduino: the bootloader)")
    p.add_argument("--avrdude", default="avrdude", help="the avrdude program (default: from PATH)")
    p.add_argument("--timeout", type=float, default=5.0, help="wait this long for the new firmware's HEARTBEAT, s")
    p.add_argument("--no-confirm", action="store_true", help="do not open the port afterwards")
    p.set_defaults(func=cmd_flash, port_auto_self=True)


def _image(args) -> tuple[Path, tuple | None]:
    """(the HEX to flash, the ((major, minor, patch), dialect) it must answer with, if known)."""
    from rigd import build
    if args.hex:
        path = Path(args.hex)
        if not path.is_file():
            raise FlashError(f"--hex {path}: no such file")
        return path, None
    if build.source_tree() is None:
        raise FlashError("rigd flash builds firmware/ from rigd's source tree, which an installed wheel does "
                         "not carry: give --hex FILE, or run it from a checkout (`pip install -e .`)")
    path = build.firmware_hex() if args.no_build else build.build_firmware()
    if not path.is_file():
        raise FlashError(f"{path}: not built (drop --no-build, or `make -C firmware`)")
    return path, build.firmware_source_version()


def _check_port(port: str) -> None:
    """The port exists, we may open it and nobody else has it (exclusive open)."""
    import serial

    from rigd.link.ports import describe_open_error, open_exclusive
    try:
        open_exclusive(port).close()
    except (OSError, serial.SerialException) as exc:
        raise FlashError(describe_open_error(port, exc)) from None


def explain_avrdude(port: str, baud: int, code: int, output: str) -> str:
    """One line from avrdude's output."""
    text = output.replace("\r", "")
    sig = re.search(r"[Dd]evice signature\s*=\s*(0x[0-9a-fA-F]+)", text)
    if "double check chip" in text or "Expected signature" in text or \
            (sig is not None and sig.group(1).lower() != SIGNATURE):
        got = sig.group(1).lower() if sig else "another chip's"
        return (f"{port}: wrong board: its chip signature is {got}, an ATmega328P's (Arduino Uno/Nano) is "
                f"{SIGNATURE}; the rig firmware runs only on that")
    if re.search(r"not in sync|not responding|stk500_recv|stk500_getsync", text):
        return (f"{port}: the bootloader did not answer at {baud} baud: not an Arduino Uno/Nano bootloader on "
                "this port (`rigd link list`), or an old Nano bootloader (--baud 57600)")
    if re.search(r"[Pp]ermission denied", text):
        from rigd.link.ports import group_hint
        return f"{port}: permission denied: {group_hint(port)}"
    if re.search(r"busy|[Rr]esource temporarily unavailable", text):
        return f"{port}: busy: another program has it open; stop it first"
    if re.search(r"can't open device|No such file", text):
        return f"{port}: avrdude cannot open it (is the board plugged in? `rigd link list`)"
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return f"avrdude failed (exit {code}): {lines[-1] if lines else 'no output'}"


def cmd_flash(args) -> int:
    from rigd.link.ports import resolve
    avrdude = shutil.which(args.avrdude)
    if avrdude is None:
        raise FlashError(f"{args.avrdude}: not found: sudo apt-get install avrdude")
    image, expected = _image(args)
    port = resolve(args.port, purpose="board")
    _check_port(port)
    cmd = [avrdude, "-p", MCU, "-c", args.programmer, "-P", port, "-b", str(args.baud), "-D",
           "-U", f"flash:w:{image}:i"]
    log.info("flashing %s to %s: %s", image, port, " ".join(cmd))
    print(f"rigd flash: {image} -> {port}", file=sys.stderr, flush=True)
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired:
        raise FlashError(f"{port}: avrdude did not finish within 120 s (a board that does not reset? "
                         "press its reset button as avrdude starts)") from None
    log.debug("avrdude output:\n%s%s", r.stdout, r.stderr)
    if r.returncode:
        raise FlashError(explain_avrdude(port, args.baud, r.returncode, r.stdout + r.stderr))
    if args.no_confirm:
        print(f"rigd flash: {port}: flashed (not confirmed)")
        return 0
    version, dialect = confirm(port, expected, args.timeout)
    print(f"rigd flash: {port}: firmware {version}, dialect {dialect} running")
    return 0


def confirm(port: str, expected: tuple | None, timeout_s: float) -> tuple[str, int]:
    """Open the port, wait for the HEARTBEAT and check it: rigd's accepted range always, and
    the flashed image's exact version when it is known."""
    from rigd.config import LinkConfig
    from rigd.link.link import FirmwareMismatch, LinkError, RigLink, version_text
    cfg = LinkConfig(port=port, heartbeat_timeout_s=timeout_s)
    link = RigLink(cfg)
    try:
        link.open()
    except FirmwareMismatch:
        # the link's own advice (reflash) is what was just done: say what would fix it instead
        cm = link.heartbeat.custom_mode
        version, dialect = version_text(cm), cm >> 24
        accepted = (f"this rigd accepts firmware {cfg.firmware_major}.{cfg.firmware_min_minor} or newer within "
                    f"major {cfg.firmware_major}, dialect {cfg.dialect_version}")
        if expected is None:
            raise FlashError(f"{port}: flashed, but the board answers firmware {version} (dialect {dialect}) and "
                             f"{accepted}: that HEX is not this rigd's firmware; flash the one built from rigd's "
                             "source tree (drop --hex, in a checkout)") from None
        want = ".".join(str(v) for v in expected[0])
        if (version, dialect) != (want, expected[1]):
            raise FlashError(f"{port}: flashed firmware {want} (dialect {expected[1]}) but the board answers "
                             f"{version} (dialect {dialect}), and {accepted}: is this the board avrdude wrote to? "
                             "`rigd link list` shows each board's port and version; `rigd flash --port PORT` "
                             "with the rig's") from None
        raise FlashError(f"{port}: flashed, but the firmware built from firmware/ is {want} (dialect "
                         f"{expected[1]}) and {accepted}: this rigd is not the checkout's; install rigd from "
                         "the same checkout (`pip install -e .` there), then `rigd flash`") from None
    except LinkError as exc:
        raise FlashError(f"flashed, but {exc}") from None
    try:
        cm = link.heartbeat.custom_mode
    finally:
        link.close()
    version, dialect = version_text(cm), cm >> 24
    if expected is not None:
        want = ".".join(str(v) for v in expected[0])
        if (version, dialect) != (want, expected[1]):
            raise FlashError(f"{port}: flashed firmware {want} (dialect {expected[1]}) but the board answers "
                             f"{version} (dialect {dialect}): is this the board avrdude wrote to?")
    return version, dialect
