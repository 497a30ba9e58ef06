"""Serve a simulated device's UART on a pseudo-terminal, as a USB serial port would.

A device has `time_s`, `slice()` (advance one 1 ms slice), `write(bytes)` (PC -> device)
and `read() -> bytes` (device -> PC). Time is the device's: free-running it advances as fast
as the pty's reader takes the bytes (back-pressure: while more than MAX_BACKLOG bytes wait,
time stands still, so nothing is dropped), or throttled to the wall clock. An unplug fault
closes the pty and removes the link, then makes a new pty behind the same link.

Fault times (sim.faults) are simulated time since serving began, counted in slices, so an
MCU reset (which sets the device's own clock back) does not replay them; the device-level
faults (e-stop input, MCU reset) are applied here, through the device's set_estop_input()
and reset(), so they work for every device.
"""
from __future__ import annotations

import errno
import os
import time
import tty
from pathlib import Path

from rigd import realtime as priority
from sim.faults import FaultDriven, Faults

MAX_BACKLOG = 4096
SLICE_S = 1e-3


class _Pty:
    def __init__(self, link: Path):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(os.ttyname(self.slave))
        self.link = link

    def close(self) -> None:
        self.link.unlink(missing_ok=True)
        os.close(self.master)
        os.close(self.slave)


def serve_pty(device, link: str | Path, realtime: bool = False, stop=None,
              duration_s: float | None = None, faults: Faults | None = None,
              speed: float = 1.0) -> None:
    """Serve until stop() or duration_s of simulated time; `realtime` throttles simulated
    time to `speed` times the wall clock."""
    link = Path(link)
    if realtime:                                  # hardware keeps its clock whatever the PC does
        priority.elevate(priority.DEVICE)
    faults = faults or Faults()
    pty: _Pty | None = _Pty(link)
    pending = bytearray()
    slices = 0                                    # the simulated clock: t = slices * SLICE_S
    t_wall0, slices0 = time.monotonic(), 0
    try:
        while not (stop and stop()) and (duration_s is None or slices * SLICE_S < duration_s):
            t = slices * SLICE_S
            if faults.unplugged(t):
                if pty is not None:               # the cable is pulled: bytes in flight are lost
                    pty.close()
                    pty, pending = None, bytearray()
            elif pty is None:
                pty = _Pty(link)
            if pty is not None:
                try:
                    data = os.read(pty.master, 4096)
                    if data:
                        device.write(faults.corrupt(data))
                except BlockingIOError:
                    pass
                except OSError as exc:            # EIO: nobody has the port open (fine)
                    if exc.errno != errno.EIO:
                        raise
                if pending:
                    try:
                        pending = pending[os.write(pty.master, pending):]
                    except (BlockingIOError, OSError):
                        pass
                if len(pending) > MAX_BACKLOG:
                    time.sleep(0.001)             # the reader is behind: device time waits
                    t_wall0, slices0 = time.monotonic(), slices
                    continue
            if not isinstance(device, FaultDriven):   # that one applies them itself
                faults.apply_to_device(device, t)
            device.slice()
            slices += 1
            out = device.read()
            if pty is not None:
                pending += faults.corrupt(out)
            if realtime:
                ahead = (slices - slices0) * SLICE_S / speed - (time.monotonic() - t_wall0)
                if ahead > 0.002:
                    time.sleep(ahead)
                else:                             # behind: a real sleep now and then, or at
                    if slices % 10 == 0:          # real-time priority this thread holds a core
                        time.sleep(1e-4)
                    if ahead < -0.1:              # fell behind (slow machine): re-anchor
                        t_wall0, slices0 = time.monotonic(), slices
    finally:
        if pty is not None:
            pty.close()
