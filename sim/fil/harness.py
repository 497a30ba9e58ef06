"""Firmware-in-the-loop: the real rig ELF in simavr, its UART on a pseudo-terminal, its
tach input fed from the shared plant model driven by the PWM it produces.

Time is simulated and owned here: `step(dt)` advances the MCU and the plant together in
1 ms slices (lockstep with any outside clock); sim.pty_server serves it on a pty.

Device-level inputs, as the VirtualRig has them: `set_estop_input(open)` drives the e-stop
pin D4 (PD4; the switch is closed, pin low, unless told otherwise; the level survives a
reset) and `reset()` resets the MCU as USB DTR / the reset pin would (the firmware then
reports reset_cause 2, external, and its clock starts again from 0; the plant goes on).
Every call into the simulator holds one lock, so a test thread may use these while
sim.pty_server drives the slices from its own thread.
"""
from __future__ import annotations

import ctypes
import threading
from pathlib import Path
from typing import Protocol

from sim.faults import Faults

REPO = Path(__file__).resolve().parents[2]
DEFAULT_ELF = REPO / "firmware" / "build" / "rig.elf"
LIBFIL = Path(__file__).resolve().parent / "build" / "libfil.so"
F_CPU = 16_000_000
CYCLES_PER_TICK = 8                     # Timer1 at F_CPU/8
CYCLES_PER_SLICE = F_CPU // 1000
SLICE_S = 1e-3
LEAD_SLICES = 2                         # the plant runs this far ahead (see _slice)
OCR2A, PORTD, PIND, TCCR2A = 0xB3, 0x2B, 0x29, 0xB0
PD4_ESTOP, PD6_ENABLE, PD7_DIRECTION = 0x10, 0x40, 0x80
COM2A1 = 0x80


class FilError(RuntimeError):
    """Something needed to run the firmware in the loop is missing; says how to get it."""


class Plant(Protocol):
    time_s: float

    def step(self, dt: float, duty: float, direction: int = 0, supply_v: float | None = None,
             stalled: bool = False) -> list[float]: ...


def _load_lib() -> ctypes.CDLL:
    if not LIBFIL.exists():
        raise FilError(f"{LIBFIL} not found: build it with `make -C sim/fil` "
                       "(needs Debian's simavr and libsimavr-dev)")
    lib = ctypes.CDLL(str(LIBFIL))
    p, u64, c_int = ctypes.c_void_p, ctypes.c_uint64, ctypes.c_int
    lib.fil_new.restype, lib.fil_new.argtypes = p, [ctypes.c_char_p, ctypes.c_uint32]
    lib.fil_free.argtypes = [p]
    lib.fil_cycle.restype, lib.fil_cycle.argtypes = u64, [p]
    lib.fil_run_until.restype, lib.fil_run_until.argtypes = c_int, [p, u64]
    lib.fil_uart_put.restype, lib.fil_uart_put.argtypes = c_int, [p, ctypes.c_char_p, c_int]
    lib.fil_uart_get.restype, lib.fil_uart_get.argtypes = c_int, [p, ctypes.c_char_p, c_int]
    lib.fil_pin_event.restype, lib.fil_pin_event.argtypes = c_int, [p, u64, c_int]
    dptr = ctypes.POINTER(ctypes.c_double)
    lib.fil_pwm_mean.argtypes = [p, dptr, dptr]
    lib.fil_read_data.restype, lib.fil_read_data.argtypes = ctypes.c_uint8, [p, ctypes.c_uint16]
    lib.fil_set_estop.argtypes = [p, c_int]
    lib.fil_last_change.restype, lib.fil_last_change.argtypes = u64, [p, c_int]
    lib.fil_reset.argtypes = [p]
    return lib


class FirmwareInTheLoop:
    def __init__(self, plant: Plant, elf: str | Path = DEFAULT_ELF, pulse_s: float = 20e-6,
                 faults: Faults | None = None):
        elf = Path(elf)
        if not elf.exists():
            raise FilError(f"firmware ELF {elf} not found: build it with `make -C firmware` "
                           "(needs Debian's gcc-avr and avr-libc)")
        self._lib = _load_lib()
        self._fil = self._lib.fil_new(str(elf).encode(), F_CPU)
        if not self._fil:
            raise FilError(f"simavr could not load {elf}")
        self.plant = plant
        self.faults = faults or Faults()
        self.pulse_s = pulse_s
        self._buf = ctypes.create_string_buffer(65536)
        self._out = bytearray()
        self.duty = 0.0                  # mean OC2A pin level over the last slice
        self.direction = 0
        self.edges_fed = 0
        self.estop_open = False          # what the harness drives on D4
        self.estop_changed_cycle = 0     # MCU cycle of the last set_estop_input change
        self.resets = 0
        self._lock = threading.RLock()
        self._last_fed = float("-inf")   # plant time of the last tach edge fed, s
        for _ in range(LEAD_SLICES):
            self._plant_slice()

    def close(self) -> None:
        with self._lock:
            if self._fil:
                self._lib.fil_free(self._fil)
                self._fil = None

    # ------------------------------------------------------------------ device-level inputs
    def set_estop_input(self, open: bool) -> None:  # noqa: A002 (the VirtualRig's name)
        """The e-stop input D4 from now on (this MCU cycle): open=True drives the pin high
        (switch pressed or wire broken: stop), False low (switch closed: the default)."""
        with self._lock:
            open = bool(open)
            if open != self.estop_open:
                self._lib.fil_set_estop(self._fil, int(open))
                self.estop_open = open
                self.estop_changed_cycle = self._lib.fil_cycle(self._fil)

    def reset(self) -> None:
        """Reset the MCU now, as the reset pin / USB DTR would: the firmware boots again
        (reset_cause 2, external; its clock from 0); the plant and the inputs go on."""
        with self._lock:
            self._lib.fil_reset(self._fil)
            self.resets += 1

    def run_cycles(self, n: int) -> None:
        """Run the MCU alone for n cycles, inside a slice (for input timing finer than the
        1 ms slices: the plant and the PWM accounting catch up at the next slice)."""
        with self._lock:
            self._lib.fil_run_until(self._fil, self._lib.fil_cycle(self._fil) + n)

    def cycle(self) -> int:
        """The MCU's cycle counter (16 MHz; it does not go back at a reset)."""
        return self._lib.fil_cycle(self._fil)

    def last_change_cycle(self, what: str) -> int:
        """Cycle of the last level change of the PWM pin ("pwm", D11) or of the driver
        enable ("enable", D6)."""
        return self._lib.fil_last_change(self._fil, {"pwm": 0, "enable": 1}[what])

    # ------------------------------------------------------------------ time
    @property
    def time_s(self) -> float:
        return self._lib.fil_cycle(self._fil) / F_CPU

    def step(self, dt: float) -> None:
        """Advance MCU and plant together by dt (whole 1 ms slices)."""
        for _ in range(max(1, int(round(dt / SLICE_S)))):
            self._slice()

    def _slice(self) -> None:
        with self._lock:
            self._slice_locked()

    def _slice_locked(self) -> None:
        lib, f = self._lib, self._fil
        end = (int(round(lib.fil_cycle(f) / CYCLES_PER_SLICE)) + 1) * CYCLES_PER_SLICE
        lib.fil_run_until(f, end)
        ocr, pin = ctypes.c_double(), ctypes.c_double()
        lib.fil_pwm_mean(f, ctypes.byref(ocr), ctypes.byref(pin))
        portd = lib.fil_read_data(f, PORTD)
        self.duty = pin.value if portd & PD6_ENABLE else 0.0
        self.direction = 1 if portd & PD7_DIRECTION else 0
        n = lib.fil_uart_get(f, self._buf, len(self._buf))
        if n:
            self._out += self._buf.raw[:n]
        self._plant_slice()

    def _plant_slice(self) -> None:
        """The plant computes LEAD_SLICES ahead of the MCU with the PWM of the slice just
        run: simavr stops a few hundred cycles past a slice's end, so edges computed for
        the very next slice could already be due (2 ms of transport delay; the motor's
        time constant is ~0.3 s)."""
        t0 = self.plant.time_s
        f = self.faults
        edges = self.plant.step(SLICE_S, self.duty, self.direction, supply_v=f.supply(t0),
                                stalled=f.stalled(t0))
        for t in sorted([t for t in edges if not f.tach_lost(t)] + f.chatter_edges(t0, t0 + SLICE_S)):
            if t - self._last_fed > 2 * self.pulse_s:         # pin events must not overlap
                self.schedule_edge(t)
                self._last_fed = t

    def schedule_edge(self, t_s: float) -> None:
        """A tach pulse whose rising edge is at plant time t_s, placed mid-tick of Timer1
        so that the capture reads exactly the tick it falls in."""
        cycle = int(t_s * F_CPU) // CYCLES_PER_TICK * CYCLES_PER_TICK + CYCLES_PER_TICK // 2
        cycle = max(cycle, self._lib.fil_cycle(self._fil) + 1)
        self._lib.fil_pin_event(self._fil, cycle, 1)
        self._lib.fil_pin_event(self._fil, cycle + int(self.pulse_s * F_CPU), 0)
        self.edges_fed += 1

    # ------------------------------------------------------------------ bytes
    def write(self, data: bytes) -> None:
        """Bytes from the PC to the MCU's UART (queued; none are dropped)."""
        view = memoryview(data)
        while view:
            with self._lock:
                n = self._lib.fil_uart_put(self._fil, bytes(view), len(view))
            view = view[n:]
            if view:
                self._slice()            # the 64 KB queue is full: let the MCU drain it

    def read(self) -> bytes:
        """Bytes the MCU sent since the last read."""
        with self._lock:
            out, self._out = bytes(self._out), bytearray()
        return out

    def register(self, addr: int) -> int:
        return self._lib.fil_read_data(self._fil, addr)

    def slice(self) -> None:
        """One 1 ms slice (the device interface of sim.pty_server)."""
        self._slice()
