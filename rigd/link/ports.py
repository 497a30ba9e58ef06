"""Finding the rig: serial ports with their USB identity, which of them answer as the rig
firmware, and `--port auto`.

Ports come from pyserial's `list_ports.comports()`, plus the stable names `rigd install udev`
makes (/dev/rigd, /dev/rigd-SERIAL) and any paths matching the globs in $RIGD_PORTS
(os.pathsep-separated; e.g. the ptys of `rigd sim --link`). Every open is exclusive: a
port another program holds reads as busy, not as a silent second reader."""
from __future__ import annotations

import errno
import glob
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field

import serial

from rigd.config import ConfigError

log = logging.getLogger("rigd.link.ports")

# USB ids of the boards the firmware runs on (Uno/Nano and their clones' USB-serial chips)
BOARD_USB_IDS = {
    (0x2341, None): "Arduino",
    (0x2A03, None): "Arduino (arduino.org)",
    (0x1A86, 0x7523): "CH340 USB-serial (Nano clone)",
    (0x0403, 0x6001): "FTDI FT232R USB-serial (Nano)",
    (0x10C4, 0xEA60): "CP210x USB-serial",
}
STABLE_GLOB = "/dev/rigd*"
BY_ID_GLOB = "/dev/serial/by-id/*"
ENV_PORTS = "RIGD_PORTS"


class PortError(ConfigError):
    """No port, several, or one that cannot be opened; the message lists what was seen."""


def board_kind(vid: int | None, pid: int | None) -> str | None:
    if vid is None:
        return None
    return BOARD_USB_IDS.get((vid, pid)) or BOARD_USB_IDS.get((vid, None))


@dataclass
class Port:
    device: str
    vid: int | None = None
    pid: int | None = None
    serial_number: str | None = None
    description: str = ""
    links: list[str] = field(default_factory=list)   # stable names pointing at it
    extra: bool = False                             # from $RIGD_PORTS (a pty, a test double)
    firmware: str | None = None                     # "0.2.0" when a rig HEARTBEAT came
    dialect: int | None = None
    answer: str | None = None                       # what the probe saw, in words

    @property
    def usb_id(self) -> str:
        return f"{self.vid:04x}:{self.pid:04x}" if self.vid is not None and self.pid is not None else ""

    @property
    def board(self) -> str | None:
        return board_kind(self.vid, self.pid)

    @property
    def name(self) -> str:
        """The steadiest name: /dev/rigd* (udev rule), else /dev/serial/by-id, else the device."""
        for prefix in (STABLE_GLOB.rstrip("*"), BY_ID_GLOB.rstrip("*")):
            for link in self.links:
                if link.startswith(prefix):
                    return link
        return self.device

    def to_json(self) -> dict:
        d = asdict(self)
        d.update(usb_id=self.usb_id, board=self.board, name=self.name)
        return d

    def describe(self) -> str:
        bits = [self.name]
        if self.name != self.device:
            bits.append(f"({self.device})")
        if self.usb_id:
            bits.append(self.usb_id)
        if self.serial_number:
            bits.append(f"serial {self.serial_number}")
        if self.answer:
            bits.append(f"[{self.answer}]")
        return " ".join(bits)


def _extra_globs() -> list[str]:
    return [g for g in os.environ.get(ENV_PORTS, "").split(os.pathsep) if g]


def list_ports(comports=None, extra_globs: list[str] | None = None) -> list[Port]:
    """Every serial port seen, with the stable names that point at it. `comports` stands in
    for pyserial's (tests pass a fake list)."""
    if comports is None:
        from serial.tools.list_ports import comports
    ports: dict[str, Port] = {}
    for info in comports():
        dev = getattr(info, "device", None)
        if not dev:
            continue
        ports[os.path.realpath(dev)] = Port(
            device=dev, vid=getattr(info, "vid", None), pid=getattr(info, "pid", None),
            serial_number=getattr(info, "serial_number", None),
            description=_text(getattr(info, "description", None)) or _text(getattr(info, "product", None)))
    for pattern in (extra_globs if extra_globs is not None else _extra_globs()):
        for path in sorted(glob.glob(pattern)):
            real = os.path.realpath(path)
            if real in ports:
                ports[real].links.append(path)
            elif os.path.exists(real):
                ports[real] = Port(device=path, description="from $RIGD_PORTS", extra=True)
    for link in sorted(glob.glob(STABLE_GLOB)) + sorted(glob.glob(BY_ID_GLOB)):
        real = os.path.realpath(link)
        if real in ports and link not in ports[real].links:
            ports[real].links.append(link)
    return list(ports.values())


def describe_open_error(device: str, exc: BaseException) -> str:
    """One line: why `device` could not be opened and what to do."""
    code = getattr(exc, "errno", None)
    text = str(exc)
    if code in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY) or "exclusively lock" in text:
        return (f"{device}: busy: another program has it open (a running `rigd serve`? avrdude? a serial "
                "monitor?); stop that program first")
    if code == errno.EACCES or "Permission denied" in text:
        return f"{device}: permission denied: {group_hint(device)}"
    if code == errno.ENOENT or "No such file" in text:
        return f"{device}: no such port (is the board plugged in?); {ports_here()}"
    return f"{device}: cannot open: {text}"


def ports_here(limit: int = 8) -> str:
    """The serial ports that exist, in a few words, for an error about one that does not."""
    try:
        ports = list_ports()
    except Exception as exc:                      # never let the hint hide the error
        return f"could not list the ports ({exc}); `rigd link list` shows them"
    if not ports:
        return "no serial ports here at all (`rigd doctor` checks the setup)"
    names = [p.name + (f" ({p.board})" if p.board else "") for p in ports[:limit]]
    more = f" and {len(ports) - limit} more" if len(ports) > limit else ""
    return f"ports here: {', '.join(names)}{more} (`rigd link list` for details)"


def group_hint(device: str) -> str:
    import grp
    try:
        gid = os.stat(device).st_gid
        group = grp.getgrgid(gid).gr_name
    except (OSError, KeyError):
        return "add yourself to the port's group (usually dialout), then log out and in"
    user = os.environ.get("USER") or os.environ.get("LOGNAME") or "$USER"
    listed = user in grp.getgrgid(gid).gr_mem
    if listed:
        return f"you are in group {group} but this session is not yet: log out and in (or `newgrp {group}`)"
    return f"the port belongs to group {group}: sudo usermod -aG {group} {user}, then log out and in"


# a frame takes 2 ms at 250000 baud; a loaded PC's pty or USB stack may take a few hundred
# (seen: 50 ms was too short beside a second test process); past the rig's 250 ms watchdog
# the rig has stopped on its own anyway
WRITE_TIMEOUT_S = 0.5


def open_exclusive(device: str, baud: int = 250000, timeout: float = 0.05):
    """An exclusive pyserial port (URLs such as socket:// open as pyserial allows). Writes
    time out (SerialTimeoutException, a SerialException): a USB bridge that stops draining
    is a link fault for the caller, never a control tick blocked in write()."""
    kw = {} if "://" in device else {"exclusive": True}
    return serial.serial_for_url(device, baudrate=baud, timeout=timeout, write_timeout=WRITE_TIMEOUT_S, **kw)


def probe(port: Port, timeout_s: float = 3.0, baud: int = 250000) -> Port:
    """Open the port and wait up to `timeout_s` for a rig HEARTBEAT (an Arduino resets on
    open and sits in its bootloader 1-2 s first); fills firmware/dialect/answer."""
    from rigd.link import rigd_mavlink as mav
    from rigd.link.framing import DIALECT_MAX_PAYLOAD, split_frames
    from rigd.link.link import version_text
    try:
        s = open_exclusive(port.device, baud)
    except (OSError, serial.SerialException, ValueError) as exc:
        port.answer = describe_open_error(port.device, exc).split(": ", 1)[1].split(":")[0]
        return port
    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    rx = bytearray()
    seen = 0
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            data = s.read(256)
            seen += len(data)
            if not data:
                continue
            rx += data
            for frame in split_frames(rx, DIALECT_MAX_PAYLOAD):
                for m in parser.parse_buffer(frame) or []:
                    if m.get_type() == "HEARTBEAT" and m.autopilot == mav.MAV_AUTOPILOT_INVALID:
                        port.firmware = version_text(m.custom_mode)
                        port.dialect = m.custom_mode >> 24
                        port.answer = f"rig firmware {port.firmware}, dialect {port.dialect}"
                        return port
    except (OSError, serial.SerialException) as exc:
        port.answer = f"read failed: {exc}"
        return port
    finally:
        try:
            s.close()
        except (OSError, serial.SerialException):
            pass
    port.answer = "no rig heartbeat" + (f" ({seen} bytes of something else)" if seen else " (silent)")
    return port


def probe_all(ports: list[Port], timeout_s: float = 3.0) -> list[Port]:
    if not ports:
        return ports
    with ThreadPoolExecutor(max_workers=min(8, len(ports))) as pool:
        return list(pool.map(lambda p: probe(p, timeout_s), ports))


def candidates(ports: list[Port]) -> list[Port]:
    """The ports that may be the rig: those with a stable rigd name if any has one, else the
    boards the firmware runs on and the $RIGD_PORTS paths."""
    prefix = STABLE_GLOB.rstrip("*")
    stable = [p for p in ports if any(link.startswith(prefix) for link in p.links)]
    return stable or [p for p in ports if p.board or p.extra]


def resolve(spec: str, purpose: str = "rig", comports=None, timeout_s: float = 3.0) -> str:
    """`spec` unless it is `auto`; then the one rig (purpose "rig": several candidates are told
    apart by their HEARTBEAT) or the one board (purpose "board", for flashing: no firmware
    needs to answer). PortError lists the candidates when there are several or none."""
    if spec != "auto":
        return spec
    ports = list_ports(comports)
    found = candidates(ports)
    if len(found) == 1:
        log.info("--port auto: %s", found[0].describe())
        return found[0].name
    if not found:
        seen = "; ".join(p.describe() for p in ports) or "none"
        raise PortError(f"--port auto: no rig board found (serial ports seen: {seen}); plug the board in, "
                        f"or name it with --port PATH (known boards: Arduino Uno/Nano and clones; "
                        f"${ENV_PORTS} adds paths such as `rigd sim` ptys)")
    if purpose == "rig":
        probe_all(found, timeout_s)
        rigs = [p for p in found if p.firmware is not None]
        if len(rigs) == 1:
            log.info("--port auto: %s", rigs[0].describe())
            return rigs[0].name
        what = "several rigs answer" if rigs else "no candidate answers as the rig"
        raise PortError(f"--port auto: {what}: " + "; ".join(p.describe() for p in found) +
                        "; choose one with --port PATH")
    raise PortError("--port auto: several boards: " + "; ".join(p.describe() for p in found) +
                    "; choose one with --port PATH")


def _text(value) -> str:
    value = str(value or "")
    return "" if value == "n/a" else value
