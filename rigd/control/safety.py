"""The host's safety checks: one small class per check, each with the config key that sets
it, its threshold and the message it trips with (Klipper's verify_heater is the model).

The control loop asks the chain once a tick; the first check that fails stops the motor and
ends the run with its message, and only an explicit re-arm starts again. Every check reads
raw facts (the rig's telemetry: edge periods and counts, the MCU's clock, state and fault
bits) or the motor model's open-loop prediction, never the speed estimate: an estimate
gone wrong is exactly what a safety check must not trust.

The MCU carries the first line of defence on its own (command watchdog, overspeed on the
edge period, e-stop input); `mcu_limits` gives the values the host pushes to it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

from rigd.control.estimator import CHATTER_LIMIT, CHATTER_WINDOW
from rigd.control.model import MotorModel
from rigd.link import rigd_mavlink as mav

TICKS_PER_S = 2e6
HOST_OVERSPEED = 1.05      # host trip, times control.max_speed_rad_s (raw edge period)
MCU_OVERSPEED = 1.10       # the firmware's own trip, pushed as RIG_PARAM_OVERSPEED_US
FIRST_EDGE_PITCHES = 1.5   # after arming the first edge is due within one pitch of turning
TACH_LOSS_MIN_S = 0.1      # never trip on fewer than ten telemetry frames
MCU_TACH_LOSS_S = 2.0      # the firmware's own tach-loss bound (RIG_PARAM_TACH_LOSS_MS) ...
MCU_TACH_PITCHES = 2.0     # ... above the duty at which the model turns this many pitches in it

STATE_NAMES = {mav.RIG_STATE_DISARMED: "DISARMED", mav.RIG_STATE_ARMED: "ARMED",
               mav.RIG_STATE_ESTOP: "ESTOP", mav.RIG_STATE_FAILSAFE: "FAILSAFE"}
FAULT_NAMES = {mav.RIG_FAULT_FAILSAFE: "FAILSAFE", mav.RIG_FAULT_ESTOP: "ESTOP",
               mav.RIG_FAULT_OVERSPEED: "OVERSPEED", mav.RIG_FAULT_WDT_RESET: "WDT_RESET",
               mav.RIG_FAULT_TX_OVERFLOW: "TX_OVERFLOW", mav.RIG_FAULT_ESTOP_INPUT: "ESTOP_INPUT",
               mav.RIG_FAULT_TACH_LOSS: "TACH_LOSS"}
RESET_CAUSES = {1: "power-on", 2: "external reset (reset pin or USB DTR)", 4: "brown-out",
                8: "hardware watchdog"}


def fault_names(bits: int) -> list[str]:
    return [name for bit, name in FAULT_NAMES.items() if bits & bit]


def reset_cause_text(cause: int) -> str:
    names = [text for bit, text in RESET_CAUSES.items() if cause & bit]
    return ", ".join(names) or f"unknown ({cause})"


def seq_at_or_after(seq: int, ref: int) -> bool:
    """True if 16-bit sequence number `seq` is `ref` or later (wrapping)."""
    return (seq - ref) & 0xFFFF < 0x8000


def mcu_breakaway_duty(model: MotorModel, markers: int) -> float:
    """The duty above which the firmware's tach-loss trip counts: at it the model, from rest,
    turns MCU_TACH_PITCHES marker pitches within MCU_TACH_LOSS_S (the speed lags by tau)."""
    pitch = 2 * math.pi / markers
    return model.steady_duty(MCU_TACH_PITCHES * pitch / max(MCU_TACH_LOSS_S - model.tau_s, 0.1 * MCU_TACH_LOSS_S))


def mcu_limits(markers: int, max_speed_rad_s: float, max_duty: float, watchdog_ms: int,
               model: MotorModel) -> dict[int, int]:
    """The firmware parameters that matter for safety, as rigd pushes and verifies them."""
    pitch = 2 * math.pi / markers
    breakaway = min(mcu_breakaway_duty(model, markers), max_duty, 1.0)
    return {mav.RIG_PARAM_MARKERS_PER_REV: markers,
            mav.RIG_PARAM_OVERSPEED_US: int(1e6 * pitch / (MCU_OVERSPEED * max_speed_rad_s)),
            mav.RIG_PARAM_MAX_DUTY: int(round(max_duty * 65535)),
            mav.RIG_PARAM_WATCHDOG_MS: int(watchdog_ms),
            mav.RIG_PARAM_TACH_LOSS_MS: int(round(MCU_TACH_LOSS_S * 1e3)),
            mav.RIG_PARAM_BREAKAWAY_DUTY: int(round(breakaway * 65535))}


@dataclass
class TickFacts:
    """What a check may look at, once a tick."""
    tel: object                 # the latest RIG_TELEMETRY
    fresh: bool                 # a frame arrived since the last tick
    dt: float                   # length of the tick just gone, s (host clock in real time)
    rejected_in_row: int        # edges in a row the estimator's outlier gate refused
    fast_in_row: int            # of those, in a row, faster than the model said
    model_speed: float          # the estimator's observer speed, rad/s (for messages)
    chatter: int = 0            # spurious edges the estimator set aside, last few marker intervals
    spurious_in_row: int = 0    # of those, since the last edge it took
    late_s: float = 0.0         # how late this tick came (the host's lateness, not the link's)
    host_late_s: float = 0.0    # the worst tick lateness of the last second
    unread: Callable[[], int] = lambda: 0    # bytes waiting unread in rigd's own input now


def host_too_slow(late_s: float) -> str:
    """The prefix of a trip the host's own lateness caused."""
    return f"host too slow (tick {late_s * 1e3:.0f} ms late)"


class Check:
    """One safety check. `arm` is called with the first telemetry after a confirmed ARM (and
    the ARM's sequence number); `check` returns a message when the check trips."""
    key = ""

    def arm(self, tel, arm_seq: int) -> None:
        pass

    def check(self, f: TickFacts) -> str | None:
        raise NotImplementedError


class RigReportsTrip(Check):
    """The MCU stopped on its own (watchdog, overspeed, e-stop command or input) or
    disarmed without being told: trip at once, on the first frame that says so."""
    key = "(always on)"
    HOST_LATE = 0.9             # a tick this late (of the watchdog) explains a watchdog trip

    def __init__(self, watchdog_s: float = 0.25):
        self.watchdog_s = watchdog_s

    def arm(self, tel, arm_seq):
        self.arm_seq, self.synced = arm_seq, False

    def check(self, f):
        tel = f.tel
        if not f.fresh:
            return None
        if not self.synced:             # frames from before the rig took the ARM do not count;
            if not seq_at_or_after(tel.last_cmd_seq, self.arm_seq):   # after the first that
                return None             # does, every frame does (16-bit sequences wrap)
            self.synced = True
        if tel.state == mav.RIG_STATE_ESTOP:
            if tel.faults & mav.RIG_FAULT_ESTOP_INPUT:
                return "e-stop input open on the rig (switch pressed or its wire broken)"
            return "e-stop latched on the rig"
        if tel.state == mav.RIG_STATE_FAILSAFE:
            if tel.faults & mav.RIG_FAULT_OVERSPEED:
                return "the rig's own overspeed trip fired (two edge periods below its limit)"
            if tel.faults & mav.RIG_FAULT_TACH_LOSS:
                return ("the rig's own tach-loss trip fired (TACH_LOSS: duty above break-away and no tach "
                        "edge for its bound): tach unplugged, or the arm stalled?")
            cause = "the rig's command watchdog expired (FAILSAFE): it heard no command in time"
            if f.host_late_s >= self.HOST_LATE * self.watchdog_s:      # the gap was rigd's own
                return f"{host_too_slow(f.host_late_s)}: {cause}; the PC is too busy for the rig"
            return cause
        if tel.state != mav.RIG_STATE_ARMED:
            return f"the rig disarmed itself (state {STATE_NAMES.get(tel.state, tel.state)})"
        return None


class McuReset(Check):
    """The MCU restarted (its clock went back or its reset cause changed): whatever it was
    told before, it has forgotten."""
    key = "(always on)"

    def arm(self, tel, arm_seq):
        self.time_us, self.cause = tel.time_us, tel.reset_cause

    def check(self, f):
        tel = f.tel
        if not f.fresh:
            return None
        went_back = tel.time_us < self.time_us
        self.time_us = tel.time_us
        if went_back or tel.reset_cause != self.cause:
            return f"the MCU reset (cause: {reset_cause_text(tel.reset_cause)})"
        return None


class Overspeed(Check):
    """The raw speed of the last two edge intervals, marker pitch over the longer period, above
    the limit: one spurious edge (chatter) splits a revolution in two, and below half the limit
    at least one half is longer than the limit's period. A true overspeed trips one edge later.
    (Not extrapolated to the edge: after a duty step the acceleration decays within the
    interval and the extrapolation tripped identify's legitimate stairs.)"""
    key = "control.max_speed_rad_s"

    def __init__(self, max_speed_rad_s: float, markers: int):
        self.pitch = 2 * math.pi / markers
        self.set_limit(max_speed_rad_s)

    def set_limit(self, max_speed_rad_s: float) -> None:
        self.limit, self.max_speed = HOST_OVERSPEED * max_speed_rad_s, max_speed_rad_s

    def arm(self, tel, arm_seq):
        self.edges = tel.edge_count
        self.previous = None              # the period before the latest, ticks (None: unknown)

    def check(self, f):
        tel = f.tel
        if tel.edge_count == self.edges or not tel.edge_period_ticks:
            return None
        one = tel.edge_count - self.edges == 1
        self.edges = tel.edge_count
        previous, self.previous = self.previous if one else None, tel.edge_period_ticks
        if previous is None:
            return None
        raw = self.pitch / (max(previous, tel.edge_period_ticks) / TICKS_PER_S)
        if raw > self.limit:
            return (f"overspeed: {raw:.2f} rad/s from the raw edge periods, above {self.limit:.2f} "
                    f"({HOST_OVERSPEED:.2f} x {self.key} {self.max_speed:g})")
        return None


class TachLoss(Check):
    """No edge while the motor model, run open loop on the duty the rig applies, says the
    arm has turned more than `pitches` marker pitches since the last edge (1.5 for the first
    edge after arming). `overdue` is raised from 1.2 pitches, for the loop to stop pushing
    the duty up on a speed it can no longer see."""
    key = "control.tach_loss_pitches"

    def __init__(self, model: MotorModel, markers: int, pitches: float):
        self.model, self.pitch, self.pitches = model, 2 * math.pi / markers, pitches
        self.overdue = False

    def arm(self, tel, arm_seq):
        self.edges, self.first = tel.edge_count, True
        self.previous = 0                 # the period before the latest, ticks
        self.speed, self.angle, self.quiet_s = 0.0, 0.0, 0.0
        self.t_us = tel.time_us
        self.overdue = False

    def check(self, f):
        tel = f.tel
        dt = max(tel.time_us - self.t_us, 0) / 1e6
        self.t_us = tel.time_us
        if tel.edge_count != self.edges:
            self.edges, self.first = tel.edge_count, False
            since = max(tel.time_us - tel.last_edge_ticks / 2, 0) / 1e6
            # the longer of the last two periods: a spurious edge's short one is not a speed
            period = max(tel.edge_period_ticks, self.previous) / TICKS_PER_S
            self.previous = tel.edge_period_ticks
            self.speed = self.pitch / period if period else 0.0
            self.angle, self.quiet_s = self.speed * since, since
            self.overdue = False
            return None
        duty = tel.duty / 65535
        # integrate the model over the frame interval (2 ms steps keep it stable for small tau)
        n = max(1, int(math.ceil(dt / 0.002)))
        for _ in range(n):
            w0 = self.speed
            self.speed = max(w0 + dt / n * self.model.accel(w0, duty), 0.0)
            self.angle += 0.5 * (w0 + self.speed) * dt / n
        self.quiet_s += dt
        limit = FIRST_EDGE_PITCHES if self.first else self.pitches
        turned = self.angle / self.pitch
        self.overdue = turned > 1.2
        if turned > limit and self.quiet_s > TACH_LOSS_MIN_S:
            what = "no tach edge since arming" if self.first else \
                f"no tach edge for {self.quiet_s:.2f} s"
            return (f"tach lost: {what} while the motor model says the arm turned {turned:.1f} "
                    f"marker pitches (duty {duty:.2f}): tach unplugged, or the arm stalled? ({self.key} {self.pitches:g})")
        return None


class RejectedEdges(Check):
    """The estimator's outlier gate refused edge after edge: the tach and the motor model
    disagree, and coasting on the model would be blind. Two in a row faster than the model
    trip at once: that is the direction a wrong model runs away in. So does tach chatter
    above its rate: CHATTER_LIMIT spurious edges over CHATTER_WINDOW marker intervals (or two
    within one), for a spurious edge looks exactly like a motor twice as fast as the model."""
    key = "control.max_rejected_edges"
    FAST = 2

    def __init__(self, limit: int, markers: int):
        self.limit, self.pitch = limit, 2 * math.pi / markers

    def check(self, f):
        if f.chatter >= CHATTER_LIMIT or f.spurious_in_row >= 2:
            return (f"tach chatter: {f.chatter} spurious tach edges in the last {CHATTER_WINDOW} marker "
                    f"intervals ({f.spurious_in_row} since the last good edge; at most {CHATTER_LIMIT - 1} "
                    f"ride through): a reflection or a loose tach wire, or the motor far faster than the "
                    f"model (model {f.model_speed:.2f} rad/s)")
        if f.rejected_in_row >= self.limit or f.fast_in_row >= self.FAST:
            raw = self.pitch / (f.tel.edge_period_ticks / TICKS_PER_S) if f.tel.edge_period_ticks else 0.0
            which = "faster than the model" if f.fast_in_row >= self.FAST else "rejected"
            return (f"tach disagrees with the motor model: {f.rejected_in_row} edges in a row {which} "
                    f"(tach {raw:.2f} rad/s, model {f.model_speed:.2f} rad/s); re-identify the motor "
                    f"(rigd identify) or check control.markers ({self.key} {self.limit})")
        return None


class LinkLoss(Check):
    """No telemetry for `seconds` of the host's clock. When the host was late in that time
    and telemetry still waits unread in its input (after the reader had its turn: the loop
    gives it one after a late tick), the link was not silent: the trip names the host."""
    key = "control.link_loss_s"

    def __init__(self, seconds: float, late_warn_s: float = 0.05):
        self.seconds, self.late_warn_s = seconds, late_warn_s

    def arm(self, tel, arm_seq):
        self.stale = self.late = 0.0

    def check(self, f):
        if f.fresh:
            self.stale = self.late = 0.0
            return None
        self.stale += f.dt
        self.late = max(self.late, f.late_s)
        if self.stale < self.seconds - 1e-9:
            return None
        waiting = f.unread() if self.late >= self.late_warn_s else 0
        if waiting:
            return (f"{host_too_slow(self.late)}: no telemetry read for {self.stale:.2f} s while {waiting} "
                    f"bytes of it waited unread in rigd's input ({self.key} {self.seconds:g}); the PC is "
                    "too busy for the rig")
        return f"link lost: no telemetry for {self.stale:.2f} s ({self.key} {self.seconds:g})"


class SafetyChain:
    """All checks, in the order their messages are most telling."""

    def __init__(self, checks: list[Check]):
        self.checks = checks
        self.tach = next((c for c in checks if isinstance(c, TachLoss)), None)

    @classmethod
    def standard(cls, model: MotorModel, max_speed_rad_s: float, markers: int, tach_loss_pitches: float,
                 max_rejected_edges: int, link_loss_s: float, watchdog_s: float = 0.25,
                 late_warn_s: float = 0.05) -> "SafetyChain":
        return cls([McuReset(), RigReportsTrip(watchdog_s), Overspeed(max_speed_rad_s, markers),
                    RejectedEdges(max_rejected_edges, markers), TachLoss(model, markers, tach_loss_pitches),
                    LinkLoss(link_loss_s, late_warn_s)])

    @property
    def tach_overdue(self) -> bool:
        return bool(self.tach and self.tach.overdue)

    def arm(self, tel, arm_seq: int) -> None:
        for c in self.checks:
            c.arm(tel, arm_seq)

    def check(self, facts: TickFacts) -> str | None:
        for c in self.checks:
            cause = c.check(facts)
            if cause:
                return cause
        return None
