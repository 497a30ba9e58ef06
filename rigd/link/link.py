"""The PC side of the serial link: find the firmware, decode telemetry, send commands with
sequence numbers and acknowledgements, keep statistics, log everything, and reconnect.

One reader thread owns the port; commands wait on a condition for their ack. A vanished
port (a USB unplug) is reopened with exponential backoff; bytes that do not decode are
counted and skipped, never fatal.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import serial

from rigd import realtime
from rigd.config import LinkConfig
from rigd.link import rigd_mavlink as mav
from rigd.link.framing import DIALECT_MAX_PAYLOAD, split_frames
from rigd.link.tlog import TlogWriter

HOST_SYSID, HOST_COMPID = 255, 190


class LinkError(RuntimeError):
    """The rig did not answer as it must; the message says what and what to check."""


class FirmwareMismatch(LinkError):
    pass


def version_text(custom_mode: int) -> str:
    return f"{(custom_mode >> 16) & 0xFF}.{(custom_mode >> 8) & 0xFF}.{custom_mode & 0xFF}"


@dataclass
class LinkStats:
    frames: int = 0
    bad_crc: int = 0
    seq_gaps: int = 0
    reconnects: int = 0
    commands: int = 0
    retries: int = 0
    failed_commands: int = 0
    reader_errors: int = 0
    latency_s: deque = field(default_factory=lambda: deque(maxlen=200))
    telemetry_times_us: deque = field(default_factory=lambda: deque(maxlen=2000))

    def telemetry_hz(self) -> float:
        """Frames per second of MCU time over the recent window."""
        t = list(self.telemetry_times_us)
        if len(t) < 2 or t[-1] <= t[0]:
            return 0.0
        return (len(t) - 1) / ((t[-1] - t[0]) / 1e6)


def _check_duty(command: int, duty) -> None:
    """A SET_DUTY whose duty is not a whole number within 0..65535 is refused, never sent:
    a NaN or a negative duty must not reach the wire as whatever it happens to pack to."""
    if command == mav.RIG_CMD_SET_DUTY and not (isinstance(duty, int) and 0 <= duty <= 0xFFFF):
        raise ValueError(f"SET_DUTY refused: duty {duty!r} is not a whole number within 0..65535")


class RigLink:
    def __init__(self, cfg: LinkConfig, on_telemetry: Callable | None = None,
                 writer: Callable[[bytes], None] | None = None, tlog_clock: Callable[[], float] | None = None):
        """`writer` given: lockstep mode, no port and no thread; the owner of the clock
        passes the device's bytes to feed() and the link writes through `writer`.
        `tlog_clock()`: the tlog's time stamps, s since the epoch (default the wall clock;
        a simulated session passes its simulated time, rigd.link.tlog.simulated_clock)."""
        self.cfg = cfg
        self.on_telemetry = on_telemetry
        self.stats = LinkStats()
        self.telemetry = None               # the latest RIG_TELEMETRY
        self.telemetry_arrival = None       # (the latest RIG_TELEMETRY, time.monotonic() it arrived)
        self.heartbeat = None
        self.firmware_version: str | None = None
        self._mav = mav.MAVLink(None, srcSystem=HOST_SYSID, srcComponent=HOST_COMPID)
        self._mav.robust_parsing = True
        self._rx = bytearray()              # bytes not yet framed (rigd.link.framing)
        self._port: serial.SerialBase | None = None
        self._tlog = TlogWriter(cfg.tlog, clock=tlog_clock) if cfg.tlog else None
        self._lock = threading.Condition()
        self._acks: dict[int, object] = {}
        self._params: dict[int, object] = {}
        self._seq = 0
        self._last_rx_seq: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._write_lock = threading.Lock()
        self._writer = writer
        self.acks: dict[int, int] = {}      # seq -> result, as they arrive
        self.param_replies: dict[int, tuple[int, int]] = {}   # param -> (value, result)
        self.tlog_error: str | None = None  # why the tlog stopped, if it did
        self.last_reader_error: str | None = None
        self.reader_priority: str | None = None   # what scheduling the reader thread got

    # ---------------------------------------------------------------- lifecycle
    def open(self) -> "RigLink":
        """Open the port and wait for a HEARTBEAT of an accepted firmware."""
        self._port = self._open_port()
        self._thread = threading.Thread(target=self._reader, name="rigd-link", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.cfg.heartbeat_timeout_s
        with self._lock:
            while self.heartbeat is None and time.monotonic() < deadline:
                self._lock.wait(0.05)
        if self.heartbeat is None:
            self.close()
            raise LinkError(f"{self.cfg.port}: no HEARTBEAT within {self.cfg.heartbeat_timeout_s} s "
                            "(is the rig firmware flashed and the baud rate 250000?)")
        self._check_version(self.heartbeat)
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2)
        self._close_port()
        if self._tlog:
            self._tlog.close()

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    def _open_port(self):
        """Open exclusively, then read (nothing written) until the firmware's first HEARTBEAT:
        opening resets an Arduino, whose bootloader would take our bytes as its own commands
        for its first 1-2 s. The bytes read meanwhile are fed as usual. A first open without
        a HEARTBEAT is a LinkError; a reopen returns the port anyway (the reader goes on)."""
        from rigd.link.ports import describe_open_error, open_exclusive
        try:
            port = open_exclusive(self.cfg.port, self.cfg.baud, timeout=0.01)
        except serial.SerialException as exc:
            err = serial.SerialException(describe_open_error(self.cfg.port, exc))
            err.errno = exc.errno
            raise err from None
        before = self.heartbeat
        deadline = time.monotonic() + self.cfg.heartbeat_timeout_s
        try:
            while self.heartbeat is before and time.monotonic() < deadline and not self._stop.is_set():
                data = port.read(256)
                if data:
                    self._safe_feed(data)
        except (OSError, serial.SerialException, TypeError):
            port.close()
            raise
        if self.heartbeat is before and self._thread is None:
            port.close()
            self.close()
            raise LinkError(f"{self.cfg.port}: no HEARTBEAT within {self.cfg.heartbeat_timeout_s} s "
                            "(is the rig firmware flashed and the baud rate 250000?)")
        return port

    def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except (OSError, serial.SerialException):
                pass

    def _check_version(self, hb) -> None:
        cm = hb.custom_mode
        dialect, major, minor = cm >> 24, (cm >> 16) & 0xFF, (cm >> 8) & 0xFF
        if dialect != self.cfg.dialect_version:
            self.close()
            raise FirmwareMismatch(f"{self.cfg.port}: the rig speaks dialect version {dialect}, rigd "
                                   f"speaks {self.cfg.dialect_version}: reflash it with `rigd flash --port "
                                   f"{self.cfg.port}`")
        if major != self.cfg.firmware_major or minor < self.cfg.firmware_min_minor:
            self.close()
            raise FirmwareMismatch(
                f"{self.cfg.port}: firmware {version_text(cm)} is not accepted (need "
                f"{self.cfg.firmware_major}.{self.cfg.firmware_min_minor} or newer within major "
                f"{self.cfg.firmware_major}): reflash it with `rigd flash --port {self.cfg.port}`")

    # ---------------------------------------------------------------- reading
    def _reader(self) -> None:
        # ahead of the rest of the PC: telemetry waiting unread trips the loop's link check
        self.reader_priority = realtime.elevate(realtime.READER, self.cfg.realtime_priority)
        backoff = self.cfg.reconnect_min_s
        while not self._stop.is_set():
            port = self._port
            if port is None:
                try:
                    self._port = self._open_port()
                    self.stats.reconnects += 1
                    self._last_rx_seq = None
                    self._rx = bytearray()
                    with self._lock:
                        self.acks.clear()
                        self._acks.clear()
                    backoff = self.cfg.reconnect_min_s
                except (OSError, serial.SerialException):
                    self._stop.wait(backoff)
                    backoff = min(2 * backoff, self.cfg.reconnect_max_s)
                continue
            try:
                # wake on the first byte, then take what is waiting: a frame reaches the
                # loop as soon as it is in, not at the end of a read timeout
                data = port.read(1)
                if data and port.in_waiting:
                    data += port.read(port.in_waiting)
            except (OSError, serial.SerialException, TypeError):
                self._close_port()                   # unplugged: reopen with backoff
                continue
            if data:
                self._safe_feed(data)

    def _safe_feed(self, data: bytes) -> None:
        try:
            self._feed(data)
        except Exception as exc:             # never let one bad frame or callback end the reader
            self.stats.reader_errors += 1
            self.last_reader_error = repr(exc)

    def feed(self, data: bytes) -> None:
        """Bytes from the device (lockstep mode; the reader thread does this otherwise)."""
        self._feed(data)

    def send_command(self, command: int, duty: int = 0, direction: int = 0) -> int:
        """Send without waiting (the control loop's path); the ack lands in `acks`."""
        _check_duty(command, duty)
        self._seq = (self._seq + 1) & 0xFFFF
        self.stats.commands += 1
        with self._lock:                    # an ack kept from 65536 commands ago is not this one's
            self.acks.pop(self._seq, None)
            self._acks.pop(self._seq, None)
        self._send(self._mav.rig_command_encode(duty, self._seq, command, direction))
        return self._seq

    def send_param(self, param: int, value: int | None = None) -> None:
        """Send RIG_PARAM_SET (or GET when value is None) without waiting; the reply lands
        in `param_replies` as (value, result)."""
        with self._lock:
            self.param_replies.pop(param, None)
        msg = self._mav.rig_param_get_encode(param) if value is None else \
            self._mav.rig_param_set_encode(int(value), param)
        self._send(msg)

    def unread_bytes(self) -> int:
        """Bytes the OS holds for this port that the reader has not taken yet (0 in lockstep,
        or with no port): a sign that the host, not the link, is late."""
        port = self._port
        try:
            return int(port.in_waiting) if port is not None else 0
        except (OSError, serial.SerialException, TypeError, ValueError):
            return 0

    @property
    def connected(self) -> bool:
        """A port is open (always, in lockstep)."""
        return self._writer is not None or self._port is not None

    def _feed(self, data: bytes) -> None:
        self._rx += data
        while True:
            frames = split_frames(self._rx, DIALECT_MAX_PAYLOAD, limit=1)
            if not frames:
                return
            for m in self._mav.parse_buffer(frames[0]) or []:
                self._take(m, frames[0])

    def _take(self, m, frame: bytes) -> None:
        kind = m.get_type()
        if kind == "BAD_DATA" or kind.startswith("UNKNOWN_"):
            # a bad CRC, or an id this dialect lacks (whose CRC cannot be checked): a
            # real frame may start inside it, so scan again from after its magic
            if kind != "BAD_DATA" or "CRC" in m.reason or "unknown" in m.reason.lower():
                self.stats.bad_crc += 1
            self._rx[:0] = frame[1:]
            return
        self.stats.frames += 1
        seq = m.get_seq()
        if self._last_rx_seq is not None:
            self.stats.seq_gaps += (seq - self._last_rx_seq - 1) % 256
        self._last_rx_seq = seq
        self._log(bytes(m.get_msgbuf()))
        self._dispatch(m, kind)

    def _dispatch(self, m, kind: str) -> None:
        if kind == "RIG_TELEMETRY":
            # with its arrival on the host's monotonic clock, as one pair a reader cannot see
            # half-updated (the camera clock mapping)
            self.telemetry_arrival = (m, time.monotonic())
            self.telemetry = m
            self.stats.telemetry_times_us.append(m.time_us)
            if self.on_telemetry:
                self.on_telemetry(m)
        elif kind == "HEARTBEAT":
            with self._lock:
                self.heartbeat = m
                self.firmware_version = version_text(m.custom_mode)
                self._lock.notify_all()
        elif kind == "RIG_ACK":
            with self._lock:
                self._acks[m.seq] = m
                self.acks[m.seq] = m.result
                for table in (self._acks, self.acks):   # bounded: the loop acks 100 a second
                    while len(table) > 1000:
                        table.pop(next(iter(table)))
                self._lock.notify_all()
        elif kind == "RIG_PARAM_VALUE":
            with self._lock:
                self._params[m.param] = m
                self.param_replies[m.param] = (m.value, m.result)
                self._lock.notify_all()

    # ---------------------------------------------------------------- writing
    def _send(self, msg) -> None:
        with self._write_lock:
            frame = msg.pack(self._mav)
            self._mav.seq = (self._mav.seq + 1) % 256   # pack() does not advance it
        try:
            if self._writer is not None:
                self._writer(frame)
                return
            with self._write_lock:
                port = self._port
                if port is None:
                    raise LinkError(f"{self.cfg.port}: not connected")
                try:
                    port.write(frame)
                except (OSError, serial.SerialException, TypeError, AttributeError) as exc:
                    # TypeError/AttributeError: the reader closed the port under us (unplug)
                    raise LinkError(f"{self.cfg.port}: write failed: {exc}") from None
        finally:
            self._log(frame)                # after the command is out: a full disk must not stop a stop

    def _log(self, frame: bytes) -> None:
        """The tlog, best effort: a write error closes it and is kept in `tlog_error`."""
        if self._tlog is None:
            return
        try:
            self._tlog.write(frame)
        except (OSError, ValueError) as exc:
            self.tlog_error = f"{self.cfg.tlog}: {exc}"
            try:
                self._tlog.close()
            except (OSError, ValueError):
                pass
            self._tlog = None

    def command(self, command: int, duty: int = 0, direction: int = 0) -> int:
        """Send a RIG_COMMAND and wait for its ack (retrying); returns the RIG_RESULT."""
        _check_duty(command, duty)
        self._seq = (self._seq + 1) & 0xFFFF
        seq = self._seq
        self.stats.commands += 1
        for attempt in range(self.cfg.retries):
            if attempt:
                self.stats.retries += 1
            t0 = time.monotonic()
            try:
                self._send(self._mav.rig_command_encode(duty, seq, command, direction))
            except LinkError:
                time.sleep(self.cfg.ack_timeout_s)
                continue
            with self._lock:
                if self._lock.wait_for(lambda: seq in self._acks, self.cfg.ack_timeout_s):
                    ack = self._acks.pop(seq)
                    self.stats.latency_s.append(time.monotonic() - t0)
                    return ack.result
        self.stats.failed_commands += 1
        raise LinkError(f"{self.cfg.port}: command {command} (seq {seq}) not acknowledged after "
                        f"{self.cfg.retries} tries of {self.cfg.ack_timeout_s} s")

    def _param(self, msg, param: int):
        for _ in range(self.cfg.retries):
            with self._lock:
                self._params.pop(param, None)
            self._send(msg)
            with self._lock:
                if self._lock.wait_for(lambda: param in self._params, self.cfg.ack_timeout_s):
                    reply = self._params.pop(param)
                    return reply.value, reply.result
        raise LinkError(f"{self.cfg.port}: parameter {param} not answered after {self.cfg.retries} tries")

    def param_set(self, param: int, value: int) -> tuple[int, int]:
        return self._param(self._mav.rig_param_set_encode(int(value), param), param)

    def param_get(self, param: int) -> tuple[int, int]:
        return self._param(self._mav.rig_param_get_encode(param), param)

    def summary(self) -> dict:
        s = self.stats
        lat = list(s.latency_s)
        return {
            "firmware_version": self.firmware_version,
            "telemetry_hz": round(s.telemetry_hz(), 3),
            "frames": s.frames,
            "bad_crc": s.bad_crc,
            "seq_gaps": s.seq_gaps,
            "edges": self.telemetry.edge_count if self.telemetry is not None else 0,
            "reconnects": s.reconnects,
            "latency_ms_mean": round(1e3 * sum(lat) / len(lat), 3) if lat else None,
            "reader_errors": s.reader_errors,
            "tlog_error": self.tlog_error,
        }
