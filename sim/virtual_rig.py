"""The virtual rig: a stand-in for the MCU that speaks the dialect exactly as the firmware
does (firmware/src/core.c), written independently so that one conformance suite run
against both finds where either is wrong. Same plant as firmware-in-the-loop.

Timing follows the real part: 1 ms slices, a 250 kbaud UART (25 bytes per ms each way),
a 128-byte transmit buffer (a telemetry frame that does not fit is dropped and flagged),
0.5 us tach ticks, the same watchdog ramp.

The state machine (the same spec as the firmware, issue 10):
  states DISARMED, ARMED, ESTOP, FAILSAFE; boot DISARMED. Every well-formed RIG_COMMAND
  feeds the command watchdog, sets last_cmd_seq and is acked.
  KEEPALIVE   OK in every state.
  SET_DUTY    ESTOP: DENIED_ESTOP; FAILSAFE: DENIED_FAILSAFE; DISARMED: DENIED_DISARMED;
              direction > 1: BAD_ARGUMENT; another direction while the duty is not 0:
              DENIED_DIRECTION (nothing changes); else duty = min(duty, max_duty), OK.
  ARM         ESTOP: DENIED_ESTOP; else ARMED at duty 0, FAILSAFE and OVERSPEED bits cleared
              (the only way out of FAILSAFE).
  DISARM      duty 0 at once; ARMED -> DISARMED; FAILSAFE and ESTOP stay; OK.
  ESTOP       -> ESTOP, duty 0, ESTOP bit; OK.
  CLEAR_ESTOP e-stop input open: DENIED_ESTOP; else ESTOP -> DISARMED, ESTOP bit cleared; OK.
  watchdog    ARMED and no command for watchdog_ms: FAILSAFE (bit set), the duty falls from
              its value at expiry by 65535 per 100 ms of elapsed time (computed from the
              elapsed time, never by catching up step by step), then stays 0 until ARM.
  overspeed   two accepted edge periods in a row below overspeed_us (0 = off) while ARMED,
              or in FAILSAFE with duty > 0: FAILSAFE, OVERSPEED bit, duty 0 at once (two: one
              spurious edge splits a period, and below half the limit one half is long).
  tach loss   ARMED, duty above breakaway_duty and no tach edge for tach_loss_ms (0 = off)
              since the later of the last edge and the duty rising above it: FAILSAFE,
              TACH_LOSS bit, duty 0 at once. ARM clears OVERSPEED and TACH_LOSS.
  e-stop in   `set_estop_input(open)`: open (debounced: effective from the next 1 ms slice)
              latches ESTOP as the command does; the ESTOP_INPUT bit follows the input.
  reset()     the MCU restarts as after a USB DTR reset (reset_cause 2); the plant goes on.
"""
from __future__ import annotations

from dataclasses import dataclass

from rigd.link import rigd_mavlink as mav
from rigd.link.framing import FIRMWARE_MAX_PAYLOAD, split_frames
from sim.faults import Faults

FIRMWARE_VERSION = (0, 2, 0)          # the firmware this stands in for (rig_config.h)
SLICE_S = 1e-3
TICKS_PER_S = 2_000_000
UART_BYTES_PER_SLICE = 25             # 250 kbaud, 10 bits a byte
TX_BUFFER = 127                       # the firmware's 128-byte ring holds 127
FAILSAFE_RAMP_MS = 100
PWM_HZ = (62500, 7812, 1953, 976, 488)
TICKS_PER_MS = TICKS_PER_S // 1000
RESET_POWER_ON, RESET_EXTERNAL = 1, 2    # MCUSR bits as the firmware reports them


@dataclass
class Params:
    watchdog_ms: int = 250
    telemetry_hz: int = 100
    min_edge_us: int = 200
    max_duty: int = 65535
    pwm_hz: int = 62500
    markers: int = 1
    overspeed_us: int = 10000
    tach_loss_ms: int = 2000
    breakaway_duty: int = 13107


class VirtualRig:
    def __init__(self, plant, faults: Faults | None = None, firmware_version=FIRMWARE_VERSION,
                 dialect_version: int = mav.RIG_DIALECT_VERSION_CURRENT):
        self.plant = plant
        self.faults = faults or Faults()
        self.version = (dialect_version << 24) | (firmware_version[0] << 16) | \
                       (firmware_version[1] << 8) | firmware_version[2]
        self.estop_input_open = False         # the wire: survives an MCU reset
        self._rx_queue = bytearray()          # bytes on their way in (the wire)
        self._out = bytearray()               # bytes already sent out
        self._boot(RESET_POWER_ON)

    def _boot(self, reset_cause: int) -> None:
        """Everything the MCU holds, as at power-up (or after a reset)."""
        self.reset_cause = reset_cause
        self.p = Params()
        self.ticks = 0
        self._epoch = int(round(self.plant.time_s * TICKS_PER_S))   # plant time at boot, ticks
        self.state = mav.RIG_STATE_DISARMED
        self.faults_bits = 0
        self.direction = 0
        self.duty = 0
        self.last_cmd_seq = 0
        self.last_cmd_ticks = 0
        self.expiry_ticks = 0                 # when the watchdog expired
        self.duty_at_expiry = 0
        self.estop_input = False              # debounced
        self.have_edge = False
        self.last_edge_ticks = 0
        self.edge_count = 0
        self.period_ticks = 0
        self.previous_period_ticks = 0        # the period before (0: none yet)
        self.driven_since = None              # ticks: duty above breakaway since (None: not)
        self.rejected = 0
        self.bad_frames = 0
        self.next_telemetry = 0
        self.next_heartbeat = 0
        self._tx = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self._rx = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self._rx.robust_parsing = True
        self._rx_frame = bytearray()
        self._tx_buffer = bytearray()

    # ---------------------------------------------------------------- device interface
    @property
    def time_s(self) -> float:
        return self.ticks / TICKS_PER_S

    def write(self, data: bytes) -> None:
        self._rx_queue += data

    def read(self) -> bytes:
        out, self._out = bytes(self._out), bytearray()
        return out

    def set_estop_input(self, open_: bool) -> None:
        """The e-stop input (D4, pull-up, open circuit = stop): effective from the next slice."""
        self.estop_input_open = bool(open_)

    def reset(self) -> None:
        """The MCU restarts (as after a USB DTR reset): its clock, parameters, state and
        counters start again; the plant keeps turning and bytes on the wire still arrive."""
        self._boot(RESET_EXTERNAL)

    def step(self, dt: float) -> None:
        for _ in range(max(1, int(round(dt / SLICE_S)))):
            self.slice()

    def slice(self) -> None:
        self._estop_in()
        t0 = self.plant.time_s                # fault windows: simulated time, not the MCU's
        f = self.faults
        driven = self.state in (mav.RIG_STATE_ARMED, mav.RIG_STATE_FAILSAFE)
        duty = self.duty / 65535 if driven else 0.0
        if f.sag or f.stall or f.tach_dropout or f.tach_chatter:
            edges = self.plant.step(SLICE_S, duty, self.direction, supply_v=f.supply(t0),
                                    stalled=f.stalled(t0))
            edges = sorted([t for t in edges if not f.tach_lost(t)] + f.chatter_edges(t0, t0 + SLICE_S))
        else:                                 # no plant fault (the usual case: the same, cheaper)
            edges = self.plant.step(SLICE_S, duty, self.direction)
        for t in edges:
            self._edge(int(t * TICKS_PER_S) - self._epoch)
        self.ticks += int(SLICE_S * TICKS_PER_S)
        now = self.ticks
        self._check_tach_loss(now)
        if self._rx_queue:
            rx, self._rx_queue = self._rx_queue[:UART_BYTES_PER_SLICE], self._rx_queue[UART_BYTES_PER_SLICE:]
            self._rx_frame += rx
        if self._rx_frame:
            for frame in split_frames(self._rx_frame, FIRMWARE_MAX_PAYLOAD):   # as the firmware frames
                for m in self._rx.parse_buffer(frame) or []:
                    self._handle(m, now)
        self._poll(now)
        if self._tx_buffer:
            self._out += self._tx_buffer[:UART_BYTES_PER_SLICE]
            del self._tx_buffer[:UART_BYTES_PER_SLICE]

    # ---------------------------------------------------------------- the MCU's behaviour
    def _edge(self, ticks: int) -> None:
        if self.have_edge:
            dt = ticks - self.last_edge_ticks
            if dt < self.p.min_edge_us * 2:
                self.rejected = (self.rejected + 1) & 0xFFFF
                return
            self.previous_period_ticks, self.period_ticks = self.period_ticks, min(dt, 0xFFFFFFFF)
            driven = self.state == mav.RIG_STATE_ARMED or \
                (self.state == mav.RIG_STATE_FAILSAFE and self.duty > 0)
            if driven and self.p.overspeed_us and self.previous_period_ticks and \
                    max(self.period_ticks, self.previous_period_ticks) < self.p.overspeed_us * 2:
                self.faults_bits |= mav.RIG_FAULT_OVERSPEED
                self._stop(mav.RIG_STATE_FAILSAFE)
        self.have_edge = True
        self.last_edge_ticks = ticks
        self.edge_count += 1

    def _check_tach_loss(self, now: int) -> None:
        if self.state != mav.RIG_STATE_ARMED or not self.p.tach_loss_ms or self.duty <= self.p.breakaway_duty:
            self.driven_since = None
            return
        if self.driven_since is None:
            self.driven_since = now
        quiet_from = max(self.driven_since, self.last_edge_ticks if self.have_edge else 0)
        if now - quiet_from > self.p.tach_loss_ms * TICKS_PER_MS:
            self.faults_bits |= mav.RIG_FAULT_TACH_LOSS
            self._stop(mav.RIG_STATE_FAILSAFE)

    def _stop(self, state: int) -> None:
        """Duty 0 at once (no ramp: a FAILSAFE ramp does not bring it back), in `state`."""
        self.duty = 0
        self.duty_at_expiry = 0
        self.state = state

    def _estop_in(self) -> None:
        self.estop_input = self.estop_input_open
        if self.estop_input:
            self.faults_bits |= mav.RIG_FAULT_ESTOP_INPUT | mav.RIG_FAULT_ESTOP
            self._stop(mav.RIG_STATE_ESTOP)
        else:
            self.faults_bits &= ~mav.RIG_FAULT_ESTOP_INPUT

    def _send(self, msg) -> bool:
        frame = msg.pack(self._tx)
        if len(self._tx_buffer) + len(frame) > TX_BUFFER:
            return False
        self._tx.seq = (self._tx.seq + 1) % 256      # pack() does not advance it
        self._tx_buffer += frame
        return True

    def _command(self, c) -> int:
        R, S = mav, self.state
        if c.command == R.RIG_CMD_KEEPALIVE:
            return R.RIG_RESULT_OK
        if c.command == R.RIG_CMD_SET_DUTY:
            if S == R.RIG_STATE_ESTOP:
                return R.RIG_RESULT_DENIED_ESTOP
            if S == R.RIG_STATE_FAILSAFE:
                return R.RIG_RESULT_DENIED_FAILSAFE
            if S != R.RIG_STATE_ARMED:
                return R.RIG_RESULT_DENIED_DISARMED
            if c.direction > 1:
                return R.RIG_RESULT_BAD_ARGUMENT
            if c.direction != self.direction and self.duty != 0:
                return R.RIG_RESULT_DENIED_DIRECTION
            self.direction = c.direction
            self.duty = min(c.duty, self.p.max_duty)
            return R.RIG_RESULT_OK
        if c.command == R.RIG_CMD_ARM:
            if S == R.RIG_STATE_ESTOP:
                return R.RIG_RESULT_DENIED_ESTOP
            self.faults_bits &= ~(R.RIG_FAULT_FAILSAFE | R.RIG_FAULT_OVERSPEED | R.RIG_FAULT_TACH_LOSS)
            self._stop(R.RIG_STATE_ARMED)
            return R.RIG_RESULT_OK
        if c.command == R.RIG_CMD_DISARM:
            self._stop(R.RIG_STATE_DISARMED if S == R.RIG_STATE_ARMED else S)
            return R.RIG_RESULT_OK
        if c.command == R.RIG_CMD_ESTOP:
            self.faults_bits |= R.RIG_FAULT_ESTOP
            self._stop(R.RIG_STATE_ESTOP)
            return R.RIG_RESULT_OK
        if c.command == R.RIG_CMD_CLEAR_ESTOP:
            if self.estop_input:
                return R.RIG_RESULT_DENIED_ESTOP
            if S == R.RIG_STATE_ESTOP:
                self.faults_bits &= ~R.RIG_FAULT_ESTOP
                self._stop(R.RIG_STATE_DISARMED)
            return R.RIG_RESULT_OK
        return R.RIG_RESULT_UNKNOWN

    _LIMITS = {mav.RIG_PARAM_WATCHDOG_MS: ("watchdog_ms", 20, 5000),
               mav.RIG_PARAM_TELEMETRY_HZ: ("telemetry_hz", 1, 200),
               mav.RIG_PARAM_MIN_EDGE_US: ("min_edge_us", 0, 60000),
               mav.RIG_PARAM_MAX_DUTY: ("max_duty", 0, 65535),
               mav.RIG_PARAM_MARKERS_PER_REV: ("markers", 1, 64),
               mav.RIG_PARAM_OVERSPEED_US: ("overspeed_us", 0, 2_000_000),
               mav.RIG_PARAM_TACH_LOSS_MS: ("tach_loss_ms", 0, 10000),
               mav.RIG_PARAM_BREAKAWAY_DUTY: ("breakaway_duty", 0, 65535)}

    def _param_reply(self, p: int, result: int):
        v = self._param_value(p)
        if p in self.faults.misreport:        # fault: the read-back disagrees
            v += 1
        return self._tx.rig_param_value_encode(v, p, result)

    def _param_value(self, p: int) -> int:
        if p == mav.RIG_PARAM_PWM_HZ:
            return self.p.pwm_hz
        if p == mav.RIG_PARAM_STACK_FREE:
            return 1301                      # as measured on the firmware
        if p in self._LIMITS:
            return getattr(self.p, self._LIMITS[p][0])
        return -1

    def _param_set(self, p: int, v: int) -> int:
        if p == mav.RIG_PARAM_PWM_HZ:
            if v not in PWM_HZ:
                return mav.RIG_RESULT_BAD_ARGUMENT
            self.p.pwm_hz = v
            return mav.RIG_RESULT_OK
        if p == mav.RIG_PARAM_STACK_FREE:
            return mav.RIG_RESULT_BAD_ARGUMENT
        if p not in self._LIMITS:
            return mav.RIG_RESULT_UNKNOWN
        name, lo, hi = self._LIMITS[p]
        if not lo <= v <= hi:
            return mav.RIG_RESULT_BAD_ARGUMENT
        setattr(self.p, name, v)
        if p == mav.RIG_PARAM_MAX_DUTY:
            self.duty = min(self.duty, v)
            self.duty_at_expiry = min(self.duty_at_expiry, v)
        return mav.RIG_RESULT_OK

    def _handle(self, m, now: int) -> None:
        kind = m.get_type()
        if kind == "BAD_DATA" or kind.startswith("UNKNOWN_"):   # bad CRC or unknown id
            if kind != "BAD_DATA" or "CRC" in m.reason or "unknown" in m.reason.lower():
                self.bad_frames = (self.bad_frames + 1) & 0xFFFF
            return
        if kind == "RIG_COMMAND":
            self._check_watchdog(now)
            self.last_cmd_ticks = now
            self.last_cmd_seq = m.seq
            result = self._command(m)
            self._send(self._tx.rig_ack_encode(m.seq, m.command, result))
        elif kind == "RIG_PARAM_SET":
            result = self._param_set(m.param, m.value)
            self._send(self._param_reply(m.param, result))
        elif kind == "RIG_PARAM_GET":
            v = self._param_value(m.param)
            self._send(self._param_reply(m.param, mav.RIG_RESULT_UNKNOWN if v < 0 else mav.RIG_RESULT_OK))

    def _check_watchdog(self, now: int) -> None:
        """Before every command and every poll (a command that comes after the expiry finds
        FAILSAFE, however late the poll would be)."""
        wd = self.p.watchdog_ms * TICKS_PER_MS
        if self.state == mav.RIG_STATE_ARMED and now - self.last_cmd_ticks > wd:
            self.state = mav.RIG_STATE_FAILSAFE
            self.faults_bits |= mav.RIG_FAULT_FAILSAFE
            self.duty_at_expiry = self.duty
            self.expiry_ticks = self.last_cmd_ticks + wd
        if self.state == mav.RIG_STATE_FAILSAFE and self.duty:
            # the ramp as a function of elapsed time: bounded work however late the poll
            elapsed_ms = max(0, now - self.expiry_ticks) // TICKS_PER_MS
            self.duty = max(0, self.duty_at_expiry - 65535 * elapsed_ms // FAILSAFE_RAMP_MS)

    def _poll(self, now: int) -> None:
        self._check_watchdog(now)
        period = (1_000_000 // self.p.telemetry_hz) * 2
        if now >= self.next_telemetry:
            ok = self._send(self._tx.rig_telemetry_encode(
                now // 2, self.last_edge_ticks, self.edge_count & 0xFFFFFFFF, self.period_ticks,
                self.duty, self.last_cmd_seq, self.rejected, self.bad_frames, self.state,
                self.faults_bits, self.direction, self.reset_cause))
            self.faults_bits = (self.faults_bits & ~mav.RIG_FAULT_TX_OVERFLOW) if ok else \
                (self.faults_bits | mav.RIG_FAULT_TX_OVERFLOW)
            self.next_telemetry += period
            if now >= self.next_telemetry:
                self.next_telemetry = now + period
        if now >= self.next_heartbeat:
            status = {mav.RIG_STATE_ESTOP: mav.MAV_STATE_EMERGENCY,
                      mav.RIG_STATE_FAILSAFE: mav.MAV_STATE_CRITICAL,
                      mav.RIG_STATE_ARMED: mav.MAV_STATE_ACTIVE}.get(self.state, mav.MAV_STATE_STANDBY)
            self._send(self._tx.heartbeat_encode(mav.MAV_TYPE_GENERIC, mav.MAV_AUTOPILOT_INVALID, 0,
                                                 self.version, status))
            self.next_heartbeat += 2_000_000
            if now >= self.next_heartbeat:
                self.next_heartbeat = now + 2_000_000
