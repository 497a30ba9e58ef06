"""Helpers for firmware-in-the-loop tests: build once, serve the real ELF on a pty from a
thread, and talk to it through the pty with pyserial and the generated dialect."""
from __future__ import annotations

import fcntl
import subprocess
import sys
import threading
import time
from pathlib import Path

import serial

from rigd.link import rigd_mavlink as mav

ROOT = Path(__file__).resolve().parents[1]


def make(*args: str) -> subprocess.CompletedProcess:
    """`make ARGS` in the checkout, one at a time across test processes (pytest -n: two
    workers linking the same ELF at once would each read the other's half-written file)."""
    with open(ROOT / "firmware" / "build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return subprocess.run(["make", *args], capture_output=True, text=True)


def build_firmware_and_harness() -> str:
    out = make("-C", str(ROOT / "firmware"), f"PYTHON={sys.executable}")
    assert out.returncode == 0, out.stdout + out.stderr
    lib = make("-C", str(ROOT / "sim" / "fil"))
    assert lib.returncode == 0, lib.stdout + lib.stderr
    return out.stdout


class ScriptedPlant:
    """A plant that emits tach edges at given times and records the duty it is fed."""

    def __init__(self, edge_times=()):
        self.time_s = 0.0
        self.edges = sorted(edge_times)
        self.duty_log: list[tuple[float, float, int]] = []

    def step(self, dt, duty, direction=0, supply_v=None, stalled=False):
        t0, t1 = self.time_s, self.time_s + dt
        out = [t for t in self.edges if t0 <= t < t1]
        self.duty_log.append((t0, duty, direction))
        self.time_s = t1
        return out


class ServedDevice:
    """A simulated device served on a pty from a background thread, in real time."""

    def __init__(self, device, link: Path, faults=None):
        from sim.pty_server import serve_pty
        self.device = device
        self.link = link
        self._stop = False
        self.thread = threading.Thread(target=serve_pty, args=(device, link),
                                       kwargs=dict(realtime=True, stop=lambda: self._stop, faults=faults),
                                       daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 5
        while not link.exists() and time.monotonic() < deadline:
            time.sleep(0.01)

    def close(self):
        self._stop = True
        self.thread.join(5)
        getattr(self.device, "close", lambda: None)()


class RigPort:
    """The PC side, minimal: send frames, collect what comes back."""

    def __init__(self, path: Path):
        self.port = serial.Serial(str(path), 250000, timeout=0)
        self.mav = mav.MAVLink(None, srcSystem=255, srcComponent=0)
        self.mav.robust_parsing = True
        self.seq = 0
        self.received: list = []

    def send(self, msg) -> None:
        self.port.write(msg.pack(self.mav))

    def command(self, cmd: int, duty: int = 0, direction: int = 0) -> int:
        self.seq += 1
        self.send(self.mav.rig_command_encode(duty, self.seq, cmd, direction))
        return self.seq

    def pump(self, seconds: float, keepalive: bool = False) -> list:
        """Read for `seconds` of wall time (sending keepalives every 50 ms if asked)."""
        got = []
        end = time.monotonic() + seconds
        next_keep = 0.0
        while time.monotonic() < end:
            if keepalive and time.monotonic() >= next_keep:
                self.command(mav.RIG_CMD_KEEPALIVE)
                next_keep = time.monotonic() + 0.05
            data = self.port.read(4096)
            if data:
                got += [m for m in self.mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
            time.sleep(0.005)
        self.received += got
        return got

    def wait_for(self, kind: str, pred=lambda m: True, timeout: float = 2.0, keepalive=False):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for m in self.pump(0.02, keepalive):
                if m.get_type() == kind and pred(m):
                    return m
        raise AssertionError(f"no {kind} within {timeout} s")

    def telemetry(self, msgs=None) -> list:
        return [m for m in (msgs if msgs is not None else self.received) if m.get_type() == "RIG_TELEMETRY"]

    def close(self):
        self.port.close()


class DirectRig:
    """The real ELF driven in lockstep from the test: no pty, no wall clock, simulated time
    advances only in step() (1 ms slices), as fast as simavr runs. For tests that need MCU
    time measured exactly (latencies) or a lot of it (30 s soaks)."""

    def __init__(self, plant=None):
        from sim.fil.harness import FirmwareInTheLoop
        self.plant = plant or ScriptedPlant()
        self.fil = FirmwareInTheLoop(self.plant)
        self.mav = mav.MAVLink(None, srcSystem=255, srcComponent=0)
        self.mav.robust_parsing = True
        self.seq = 0
        self.received: list = []
        self.telemetry: list = []

    def close(self):
        self.fil.close()

    def step(self, seconds: float = 1e-3) -> list:
        got = []
        for _ in range(max(1, int(round(seconds / 1e-3)))):
            self.fil.step(1e-3)
            data = self.fil.read()
            if data:
                got += [m for m in self.mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        self.received += got
        self.telemetry += [m for m in got if m.get_type() == "RIG_TELEMETRY"]
        return got

    @property
    def tel(self):
        return self.telemetry[-1]

    def send(self, msg) -> None:
        self.fil.write(msg.pack(self.mav))

    def command(self, cmd: int, duty: int = 0, direction: int = 0, timeout: float = 0.05) -> int:
        """Send a RIG_COMMAND and step until its ack: the result."""
        self.seq = (self.seq + 1) & 0xFFFF
        seq = self.seq
        self.send(self.mav.rig_command_encode(duty, seq, cmd, direction))
        for _ in range(int(timeout / 1e-3)):
            for m in self.step():
                if m.get_type() == "RIG_ACK" and m.seq == seq:
                    return m.result
        raise AssertionError(f"no ack to command {cmd} within {timeout} s of MCU time")

    def param(self, p: int, value: int | None = None, timeout: float = 0.05):
        """Set (or with value None, get) a parameter: (value in force, result)."""
        self.send(self.mav.rig_param_get_encode(p) if value is None else
                  self.mav.rig_param_set_encode(value, p))
        for _ in range(int(timeout / 1e-3)):
            for m in self.step():
                if m.get_type() == "RIG_PARAM_VALUE" and m.param == p:
                    return m.value, m.result
        raise AssertionError(f"no RIG_PARAM_VALUE for {p} within {timeout} s of MCU time")

    def until(self, pred, timeout: float, what: str):
        """Step until pred(last telemetry); that telemetry."""
        for _ in range(int(timeout / 1e-3)):
            self.step()
            if self.telemetry and pred(self.tel):
                return self.tel
        raise AssertionError(f"{what}: not within {timeout} s of MCU time")
