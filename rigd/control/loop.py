"""The fixed-rate control loop: each tick, tach facts -> speed estimate -> setpoint ->
regulator -> duty command, with the safety chain (rigd.control.safety) asked every tick.
One instance holds the estimator and regulator state across segments, so schedules and
scripted calls continue bumplessly.

It drives a session (rigd.service.session.Session): virtual time or a real port, the same
loop. Commands that change what the motor may do (arm, stop, e-stop, clear e-stop) are
resent until the rig's own state confirms them or a deadline passes, and say which.
"""
from __future__ import annotations

import itertools
import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from rigd.config import LinkConfig
from rigd.config import control_default as _default  # one source of defaults
from rigd.control.estimator import EstimatorSettings, SpeedEstimator
from rigd.control.lateness import TickLateness
from rigd.control.model import MotorModel
from rigd.control.regulator import NonFiniteInput, Regulator, RegulatorSettings
from rigd.control.safety import (STATE_NAMES, SafetyChain, TickFacts, fault_names, mcu_limits,
                                 seq_at_or_after)
from rigd.link import rigd_mavlink as mav
from rigd.link.link import LinkError
from rigd.schedule.model import Mark, Settle
from rigd.schedule.profile import nominal_duration, setpoint
from rigd.schedule.events import done_text

_LINK = LinkConfig.model_fields
PARAM_NAMES = {mav.RIG_PARAM_MARKERS_PER_REV: "MARKERS_PER_REV", mav.RIG_PARAM_OVERSPEED_US: "OVERSPEED_US",
               mav.RIG_PARAM_MAX_DUTY: "MAX_DUTY", mav.RIG_PARAM_WATCHDOG_MS: "WATCHDOG_MS",
               mav.RIG_PARAM_TACH_LOSS_MS: "TACH_LOSS_MS", mav.RIG_PARAM_BREAKAWAY_DUTY: "BREAKAWAY_DUTY"}
RESULT_NAMES = {mav.RIG_RESULT_DENIED_ESTOP: "e-stop latched (clear it first)",
                mav.RIG_RESULT_DENIED_DISARMED: "not armed", mav.RIG_RESULT_BAD_ARGUMENT: "bad argument",
                mav.RIG_RESULT_UNKNOWN: "unknown to the firmware",
                mav.RIG_RESULT_DENIED_FAILSAFE: "failsafe latched (arm again)",
                mav.RIG_RESULT_DENIED_DIRECTION: "direction change needs zero duty"}


class RunAborted(RuntimeError):
    """A safety trip or a lost link stopped the run; the motor was commanded to stop. The
    message is the cause only: what the rig said of the stop is the loop's `last_stop`
    (rigd.service.ending puts the two together). `segments` and `cut`: what had finished and
    the segment it cut, set by rigd.service.engine.execute when it ended one."""
    segments: tuple = ()
    cut: dict | None = None


class Preempted(RuntimeError):
    """Stop or e-stop asked for while a segment ran (`segments`, `cut`: as RunAborted's)."""
    segments: tuple = ()
    cut: dict | None = None


@dataclass
class Confirmation:
    """How a confirmed command ended: `text` is what to tell the person; `command` the
    RIG_CMD it was (a stop that escalated says ESTOP)."""
    confirmed: bool
    ms: float | None
    text: str
    command: int | None = None

    @property
    def is_estop(self) -> bool:
        return self.command == mav.RIG_CMD_ESTOP


@dataclass
class LoopSettings:
    model: MotorModel
    tick_s: float = _default("tick_s")                # 100 Hz
    settle_band: float = _default("settle_band")      # settle_s: within 2 % for the rest
    max_speed_rad_s: float = _default("max_speed_rad_s")
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    regulator: RegulatorSettings = field(default_factory=RegulatorSettings)
    tach_loss_pitches: float = _default("tach_loss_pitches")
    max_rejected_edges: int = _default("max_rejected_edges")
    link_loss_s: float = _default("link_loss_s")      # no new telemetry for this long
    late_warn_s: float = _default("late_warn_s")      # warn of a tick this late
    twin_feedforward: bool = _default("twin_feedforward")
    verify_slew_rad_s2: float = _default("verify_slew_rad_s2")
    verify_edges: int = _default("verify_edges")
    watchdog_ms: int = _LINK["watchdog_ms"].default
    confirm_timeout_s: float = _LINK["confirm_timeout_s"].default

    @classmethod
    def from_config(cls, cfg, model: MotorModel, link=None) -> "LoopSettings":
        """From the validated rigd.config.ControlConfig (and LinkConfig)."""
        link = link or LinkConfig()
        return cls(model=model, tick_s=cfg.tick_s, settle_band=cfg.settle_band,
                   max_speed_rad_s=cfg.max_speed_rad_s, tach_loss_pitches=cfg.tach_loss_pitches,
                   max_rejected_edges=cfg.max_rejected_edges, verify_slew_rad_s2=cfg.verify_slew_rad_s2,
                   verify_edges=cfg.verify_edges,
                   link_loss_s=cfg.link_loss_s, late_warn_s=cfg.late_warn_s, twin_feedforward=cfg.twin_feedforward,
                   watchdog_ms=link.watchdog_ms, confirm_timeout_s=link.confirm_timeout_s,
                   estimator=EstimatorSettings(markers=cfg.markers, observer_gain=cfg.observer_gain,
                                               disturbance_gain=cfg.disturbance_gain,
                                               outlier_frac=cfg.outlier_frac, pitch_learning=cfg.pitch_learning),
                   regulator=RegulatorSettings(kp=cfg.kp, ki=cfg.ki, slew_rad_s2=cfg.slew_rad_s2,
                                               max_duty=cfg.max_duty, integral_limit=cfg.integral_limit))

    def safety_chain(self) -> SafetyChain:
        return SafetyChain.standard(self.model, self.max_speed_rad_s, self.estimator.markers,
                                    self.tach_loss_pitches, self.max_rejected_edges, self.link_loss_s,
                                    self.watchdog_ms / 1e3, self.late_warn_s)

    def mcu_limits(self) -> dict[int, int]:
        return mcu_limits(self.estimator.markers, self.max_speed_rad_s, self.regulator.max_duty,
                          self.watchdog_ms, self.model)


@dataclass
class Sample:
    t: float                  # MCU clock, s
    setpoint: float
    estimate: float           # observer speed, rad/s
    duty: float
    true: float | None        # the plant's speed when simulated
    angle: float = 0.0        # observer arm angle, rad
    tach_blind: bool = False  # edges overdue or refused: the duty is the model's, held
    spurious: int = 0         # spurious tach edges set aside since the arm (chatter)
    late_ms: float = 0.0      # how late this tick came (host clock; 0 in lockstep)


_CONFIRM_STEP_S = 0.005       # confirmed commands are resent this often
HISTORY_SAMPLES = 60_000      # ten minutes at 100 Hz (about 18 MB): segment figures cover at most that


class ControlLoop:
    def __init__(self, session, settings: LoopSettings, on_sample=None, on_event=None):
        self.session = session
        self.link = session.link
        self.s = settings
        self.est = SpeedEstimator(settings.model, settings.estimator)
        self.reg = Regulator(settings.model, settings.regulator)
        self.safety = self._new_chain()
        self.setpoint = 0.0
        self.armed = False
        self.tripped: str | None = None   # the last trip's cause, until a start() succeeds
        # bounded for a daemon that runs for days (an hour's history was 106 MB): the
        # recording keeps everything
        self.samples: deque[Sample] = deque(maxlen=HISTORY_SAMPLES)
        self.edges: deque[tuple[float, float]] = deque(maxlen=HISTORY_SAMPLES)
        self.events: deque[tuple[float, str]] = deque(maxlen=10_000)
        self._n_samples = self._n_edges = 0       # ever appended: segments index by these
        self.on_sample = on_sample
        self.on_event = on_event
        self.on_warning = None            # callable(text): tell the person (stderr, the journal)
        self.last_warning: tuple[float, str] | None = None
        self._last_tel = None
        self._duty_at_edge = 0.0
        self._last_duty = 0.0
        self._frozen_duty: float | None = None
        self._blind = False               # the last tick was tach-blind (for its event)
        self._twin_ff_bad = False         # a non-finite twin load was reported (once)
        self._stop_pending = False        # a stop the rig has not confirmed: retried while idle
        self._pending_cmd = mav.RIG_CMD_DISARM    # ... as this command (an e-stop stays an e-stop)
        self.last_stop: Confirmation | None = None    # what the rig said of the latest stop or e-stop
        self._pending_seq: int | None = None
        self._last_clock: float | None = None
        self._sensed_at: float | None = None   # the session's clock when the loop last read the rig
        self._gap: tuple[float, float] | None = None   # (when, how long) the host was last away past the watchdog
        self.lateness = self._new_lateness()     # this run's (since the last arm) tick lateness
        self._idle_ticks = 0
        self.preempt = None               # set (from any thread) to a reason: the segment ends
        self.escalate = False             # set (from a signal handler): a stop becomes an e-stop
        self.load_torque = None           # callable -> predicted load, N m (the lockstep twin)
        self._escalated = False           # the stop under way became an e-stop
        if settings.twin_feedforward and settings.model.duty_per_nm is None:
            raise ValueError("control.twin_feedforward needs the motor model's duty_per_nm")

    # ---------------------------------------------------------------- life cycle
    def wait_telemetry(self) -> None:
        dt = self.s.tick_s
        t0 = self.session.clock()
        while self.link.telemetry is None:
            if self.session.clock() - t0 > 3.0:
                raise RunAborted("no telemetry from the rig within 3 s")
            self.session.advance(dt)

    def push_limits(self) -> None:
        """Set the firmware's safety parameters and read each back; RunAborted naming the
        parameter if one is refused, differs or is not answered (what it refused, the arm or a
        new limit, is the caller's to say: `rigd arm` prefixes "arm refused: ")."""
        wanted = self.s.mcu_limits()
        t0, last_sent = self.session.clock(), {}
        pending = dict(wanted)
        while pending:
            now = self.session.clock()
            if now - t0 > 1.0:
                name = PARAM_NAMES[next(iter(pending))]
                raise RunAborted(f"the rig did not answer setting parameter {name} within 1 s")
            if self.armed:                 # a new limit while holding: the watchdog wants its duty
                self._send_duty(self._last_duty)
            for p, v in pending.items():
                if now - last_sent.get(p, -1.0) >= 0.05:
                    try:
                        self.link.send_param(p, v)
                    except LinkError:
                        pass
                    last_sent[p] = now
            self.session.advance(_CONFIRM_STEP_S)
            for p in list(pending):
                reply = self.link.param_replies.get(p)
                if reply is None:
                    continue
                value, result = reply
                name = PARAM_NAMES[p]
                if result != mav.RIG_RESULT_OK:
                    raise RunAborted(f"the rig refused parameter {name} = {wanted[p]} "
                                     f"({RESULT_NAMES.get(result, result)})")
                if value != wanted[p]:
                    raise RunAborted(f"the rig's parameter {name} reads back {value}, rigd set {wanted[p]}: "
                                     "firmware fault or a different build?")
                del pending[p]
        self._last_clock = None            # its waits fed the duty: not a late tick

    def set_speed_limit(self, max_speed_rad_s: float) -> None:
        """A new speed limit for the trips, pushed to the MCU at once when armed."""
        self.s.max_speed_rad_s = max_speed_rad_s
        for c in self.safety.checks:
            if hasattr(c, "set_limit"):
                c.set_limit(max_speed_rad_s)
        if self.armed:
            self.push_limits()

    def start(self) -> None:
        """Push and verify the limits, arm (confirmed), and reset the estimate."""
        self.wait_telemetry()
        self.push_limits()
        if self.preempt:                   # a Ctrl-C while connecting: do not arm at all
            raise Preempted(self.preempt)
        conf, seq = self._confirmed(mav.RIG_CMD_ARM, "arm", lambda t: t.state == mav.RIG_STATE_ARMED)
        if not conf.confirmed:
            self.stop("refused to arm")
            raise RunAborted(conf.text)
        tel = self.link.telemetry
        # a fresh estimate at every arm: after a trip, a stop or an e-stop the old edge
        # history means nothing (nor does the edge before the arm: see SpeedEstimator.update)
        self.est = SpeedEstimator(self.s.model, self.s.estimator)
        self.est.t = tel.time_us / 1e6
        self.est.update(tel.edge_count, tel.last_edge_ticks, tel.edge_period_ticks)
        self.reg.start(0.0, 0.0)
        self.setpoint = 0.0                # the last job's setpoint is not where this one starts
        self._duty_at_edge, self._last_duty, self._frozen_duty = 0.0, 0.0, None
        self._last_clock = None
        self.lateness = self._new_lateness()
        self.safety = self._new_chain()
        self.safety.arm(tel, seq)
        self._last_tel = tel
        self.armed = True
        self.tripped = None
        self._stop_pending = False
        self.event("armed")

    def stop(self, cause: str = "stopped") -> Confirmation:
        """Command the motor off and disarm, confirmed by the rig (always safe to call).
        If `escalate` is set meanwhile (a second Ctrl-C), it becomes an e-stop."""
        if self.escalate:
            return self.estop(f"{cause}; e-stop (a second signal)")
        if self._stop_pending and self._pending_cmd == mav.RIG_CMD_ESTOP:
            return self.estop(cause)              # an e-stop not yet confirmed stays an e-stop
        conf, _ = self._confirmed(mav.RIG_CMD_DISARM, "stop",
                                  lambda t: t.state != mav.RIG_STATE_ARMED and t.duty == 0)
        self._stopped(conf, mav.RIG_CMD_ESTOP if self._escalated else mav.RIG_CMD_DISARM)
        self.event(cause if conf.confirmed else f"{cause}; {conf.text}")
        return conf

    def estop(self, cause: str = "e-stop requested") -> Confirmation:
        conf, _ = self._confirmed(mav.RIG_CMD_ESTOP, "e-stop", lambda t: t.state == mav.RIG_STATE_ESTOP)
        self._stopped(conf, mav.RIG_CMD_ESTOP)
        self.event(f"{cause}: {conf.text}")
        return conf

    def _stopped(self, conf: Confirmation, command: int) -> None:
        self.armed = False
        self.last_stop = conf
        self._stop_pending = not conf.confirmed
        self._pending_cmd = command if not conf.confirmed else mav.RIG_CMD_DISARM
        self._pending_seq = None
        self._escalated = False

    @property
    def stop_confirmed(self) -> bool:
        """True unless the latest stop or e-stop is still waiting for the rig's word."""
        return not self._stop_pending

    def finish(self, cause: str) -> Confirmation | None:
        """The stop that ends a job, confirmed by the rig: armed, it stops now; after a stop
        the rig did not confirm (a trip's, a signal's), it is sent again for one more
        confirmation window, as the command it was (an e-stop stays one); else the latest
        stop's confirmation stands. None when this loop never commanded the motor."""
        if self.armed:
            return self.stop(cause)
        if self._stop_pending:
            command = self._pending_cmd
            what, confirms = (("e-stop", lambda t: t.state == mav.RIG_STATE_ESTOP) if command == mav.RIG_CMD_ESTOP
                              else ("stop", lambda t: t.state != mav.RIG_STATE_ARMED and t.duty == 0))
            conf, _ = self._confirmed(command, what, confirms)
            self._stopped(conf, command)
            self.event(f"{cause}: {conf.text}")
        return self.last_stop

    def clear_estop(self) -> Confirmation:
        conf, _ = self._confirmed(mav.RIG_CMD_CLEAR_ESTOP, "clear e-stop",
                                  lambda t: t.state != mav.RIG_STATE_ESTOP)
        self.event(conf.text)
        return conf

    def _confirmed(self, command: int, what: str, confirms) -> tuple[Confirmation, int | None]:
        """Send `command` every few ms until its ack says OK, or a frame that followed it
        shows the state `confirms` wants, or a refusal, or the deadline."""
        t0 = self.session.clock()
        seqs: list[int] = []
        while True:
            try:
                seqs.append(self.link.send_command(command))
            except LinkError:
                pass
            self.session.advance(_CONFIRM_STEP_S)
            if self.escalate and command == mav.RIG_CMD_DISARM:
                self._escalated = True
                return self._confirmed(mav.RIG_CMD_ESTOP, "e-stop", lambda t: t.state == mav.RIG_STATE_ESTOP)
            ms = (self.session.clock() - t0) * 1e3
            for seq in seqs:
                result = self.link.acks.get(seq)
                if result == mav.RIG_RESULT_OK:
                    return Confirmation(True, ms, f"{what} confirmed by the rig in {ms:.0f} ms", command), seq
                if result is not None:
                    return Confirmation(False, ms, f"{what} refused by the rig: "
                                        f"{RESULT_NAMES.get(result, result)}", command), seq
            tel = self.link.telemetry
            if seqs and tel is not None and seq_at_or_after(tel.last_cmd_seq, seqs[0]) and confirms(tel):
                return Confirmation(True, ms, f"{what} confirmed by the rig in {ms:.0f} ms", command), tel.last_cmd_seq
            if ms >= self.s.confirm_timeout_s * 1e3:
                tail = "; cut power" if command in (mav.RIG_CMD_DISARM, mav.RIG_CMD_ESTOP) else ""
                return Confirmation(False, None, f"{what} NOT confirmed: the rig does not answer{tail}", command), None

    def event(self, text: str) -> None:
        self.events.append((self.est.t, text))
        if self.on_event:
            self.on_event(self.est.t, text)

    def warn(self, text: str) -> None:
        """An event the person must see now (not only in the recording): `on_warning`."""
        self.event(text)
        self.last_warning = (self.est.t, text)
        if self.on_warning:
            self.on_warning(text)

    @property
    def time_s(self) -> float:
        return self.est.t

    def idle(self) -> None:
        """One tick while disarmed: the link keeps being read, and a stop the rig has not
        confirmed is retried every 100 ms (the rig may be back after an unplug)."""
        self.session.advance(self.s.tick_s)
        self._idle_ticks += 1
        if not self._stop_pending:
            return
        tel = self.link.telemetry
        estop = self._pending_cmd == mav.RIG_CMD_ESTOP
        in_state = tel is not None and (tel.state == mav.RIG_STATE_ESTOP if estop else
                                        tel.state != mav.RIG_STATE_ARMED and tel.duty == 0)
        if (self._pending_seq is not None and in_state
                and (self.link.acks.get(self._pending_seq) == mav.RIG_RESULT_OK
                     or tel.last_cmd_seq == self._pending_seq)):
            self._stop_pending, self._pending_seq = False, None
            self.last_stop = Confirmation(True, None, f"{'e-stop' if estop else 'stop'} confirmed by the rig "
                                          "after it answered again", self._pending_cmd)
            self.event(self.last_stop.text)
        elif self._idle_ticks % 10 == 0:
            try:
                self._pending_seq = self.link.send_command(self._pending_cmd)
            except LinkError:
                pass

    def health(self) -> dict:
        """The link's and the rig's state, in words."""
        tel = self.link.telemetry
        return {"connected": self.link.connected,
                "rig_state": STATE_NAMES.get(tel.state, str(tel.state)) if tel is not None else None,
                "faults": fault_names(tel.faults) if tel is not None else [],
                "armed": self.armed, "tripped": self.tripped, "stop_unconfirmed": self._stop_pending}

    def _new_chain(self) -> SafetyChain:
        return self.s.safety_chain()

    # ---------------------------------------------------------------- ticking
    def new_lateness_window(self) -> None:
        """Tick lateness counted afresh (a daemon's job that starts while the motor is held)."""
        self.lateness = self._new_lateness()

    GAP_SETTLE_S = 1.0                # after a gap past the watchdog, the rig's word takes this long

    def state_age_s(self) -> float | None:
        """How old the loop's view of the rig (armed, tripped) is, in s of the session's clock
        (None before it has read the rig): the time since it last read the telemetry, or, for a
        while after the host was away longer than the firmware's watchdog (a frozen daemon just
        thawed), that gap: the telemetry that waited meanwhile is still being read, and the rig
        has likely stopped the motor on its own. Status says so rather than "armed"."""
        if self._sensed_at is None:
            return None
        now = self.session.clock()
        age = max(0.0, now - self._sensed_at)
        if self._gap is not None and now - self._gap[0] < self.GAP_SETTLE_S:
            age = max(age, self._gap[1])
        return age

    def _new_lateness(self) -> TickLateness:
        return TickLateness(self.s.tick_s, self.s.late_warn_s, self.s.watchdog_ms / 1e3)

    READER_TURN_S = 0.1               # after a late tick, wait this long at most for the reader

    def _reader_turn(self, tel):
        """After a late tick, let the link's reader take what waited while the host was away
        before the link is judged: a late host is not a silent link. Returns as soon as new
        telemetry is in, or 5 ms after nothing waits unread (a link that is silent)."""
        t0 = time.monotonic()
        while self.link.telemetry is tel:
            waited = time.monotonic() - t0
            if waited >= self.READER_TURN_S or (waited >= 0.005 and not self.link.unread_bytes()):
                break
            time.sleep(0.001)
        return self.link.telemetry

    def _trip(self, cause: str) -> None:
        self.stop(f"trip: {cause}")
        self.tripped = cause
        raise RunAborted(cause)

    def _sense(self) -> None:
        """Take the latest telemetry into the estimate and ask the safety chain."""
        tel = self.link.telemetry
        now = self.session.clock()
        dt, self._last_clock = (now - self._last_clock if self._last_clock is not None else self.s.tick_s), now
        warning = self.lateness.note(dt, now)
        if self.lateness.last_s >= self.s.watchdog_ms / 1e3:
            self._gap = (now, self.lateness.last_s)
        self._sensed_at = now              # after the gap: a status read between sees the old age
        if warning:
            self.warn(warning)
        if tel is self._last_tel and self.lateness.last_s >= self.s.late_warn_s:
            if self.armed:                 # the watchdog is fed before the reader's turn
                self._send_duty(self._last_duty)
            tel = self._reader_turn(tel)
        fresh = tel is not self._last_tel
        self._last_tel = tel
        self.est.predict(tel.time_us / 1e6, tel.duty / 65535)
        if self.est.update(tel.edge_count, tel.last_edge_ticks, tel.edge_period_ticks):
            self.edges.append((self.est.t, self.est.measured))
            self._n_edges += 1
        cause = self.safety.check(TickFacts(tel, fresh, dt, self.est.rejected_in_row,
                                            self.est.fast_in_row, self.est.omega, self.est.chatter,
                                            self.est.spurious_in_row, self.lateness.last_s,
                                            self.lateness.recent_max_s(), self.link.unread_bytes))
        if cause:
            self._trip(cause)

    def drive(self, duty: float) -> None:
        """One open-loop tick at `duty` (identify), under the same safety chain."""
        if not math.isfinite(duty):                # min/max would turn NaN into full duty
            self._trip(f"duty {duty} is not a number: refused")
        self._sense()
        self.reg.duty = duty = max(0.0, min(self.s.regulator.max_duty, duty))
        self._send_duty(duty)
        self.session.advance(self.s.tick_s)

    def _send_duty(self, duty: float) -> None:
        if not (math.isfinite(duty) and 0.0 <= duty <= self.s.regulator.max_duty):
            self._trip(f"duty {duty} outside 0..{self.s.regulator.max_duty} (control.max_duty): not sent")
        try:
            self.link.send_command(mav.RIG_CMD_SET_DUTY, int(round(duty * 65535)))
        except LinkError:
            pass                           # the port is gone: the link-loss check trips

    def tick(self, sp: float) -> None:
        """One control tick towards setpoint `sp`."""
        link, dt = self.link, self.s.tick_s
        if not (math.isfinite(sp) and 0.0 <= sp <= self.s.max_speed_rad_s):
            self._trip(f"setpoint {sp} rad/s outside 0..{self.s.max_speed_rad_s} (control.max_speed_rad_s)")
        self._sense()
        self.setpoint = sp
        load_ff = 0.0
        if self.s.twin_feedforward and self.load_torque is not None:
            torque = self.load_torque()
            if torque is not None and not math.isfinite(torque):
                # a twin gone wrong must not reach the duty: the tach's own loop goes on
                if not self._twin_ff_bad:
                    self.event(f"twin feedforward ignored: predicted load {torque} N m is not finite")
                self._twin_ff_bad = True
            else:
                load_ff = (torque or 0.0) * self.s.model.duty_per_nm
        # until the tach has confirmed the model, speed up gently: with one marker a wrong
        # model shows only at the second edge, and by then a brisk start is far too fast
        slew = self.s.verify_slew_rad_s2 if self.est.edges_seen < self.s.verify_edges else None
        # edges overdue (the estimate falls for want of them, not the speed) or refused (tach
        # and model disagree): blind. The model's duty for the setpoint, no integration, until
        # an edge agrees again; the tach-loss or rejected-edge trip follows otherwise (a
        # held duty with PI still integrating behind it wound up: part of issue 21's +12 %)
        blind = self.safety.tach_overdue or self.est.rejected_in_row > 0
        try:
            if blind:
                duty = self.reg.hold(sp, self.est.disturbance + load_ff, dt, slew)
            else:
                duty = self.reg.step(sp, self.est.omega, self.est.disturbance + load_ff, dt, slew)
        except NonFiniteInput as exc:
            self._trip(str(exc))
        if blind and not self._blind:
            self.event(f"tach blind at {self.est.omega:.2f} rad/s: duty held at {duty:.4f}")
        self._blind = blind
        self._last_duty = duty             # resent while limits are pushed mid-hold
        self._send_duty(duty)
        sample = Sample(self.est.t, sp, self.est.omega, duty, self.session.true_speed(), self.est.angle,
                        blind, self.est.spurious, round(self.lateness.last_s * 1e3, 2))
        self.samples.append(sample)
        self._n_samples += 1
        if self.on_sample:
            try:
                self.on_sample(sample)
            except RunAborted as exc:      # e.g. the recording's disk is full
                self.stop(str(exc))
                raise
        self.session.advance(dt)

    # ---------------------------------------------------------------- segments
    def run_segment(self, index: int, path: str, seg) -> dict:
        if isinstance(seg, Mark):
            self.event(f"mark: {seg.text}")
            if self.preempt:
                raise Preempted(self.preempt)
            if self.armed and self.session.due():
                self.tick(self.setpoint)   # marks take no time, but the watchdog wants commands
            return {"index": index, "segment": path, "kind": "mark", "text": seg.text, "t_s": round(self.est.t, 6)}
        n0, e0, rejected0 = self._n_samples, self._n_edges, self.est.rejected
        start_sp, t0 = self.setpoint, self.est.t
        _, longest = nominal_duration(seg)
        in_band_since = None
        self.event(f"segment {path} ({seg.kind})")
        settled = True
        while True:
            t_in = self.est.t - t0
            sp = setpoint(seg, t_in, start_sp)
            if isinstance(seg, Settle):
                m = self.est.measured
                inside = bool(m) and abs(m - sp) <= seg.tolerance_frac * sp
                in_band_since = (in_band_since if in_band_since is not None else self.est.t) if inside else None
                if in_band_since is not None and self.est.t - in_band_since >= seg.min_s:
                    break
                if t_in >= longest:
                    settled = False
                    self.event(f"segment {path}: not settled within timeout_s {seg.timeout_s}")
                    break
            elif t_in >= longest - 1e-9:
                break
            if self.preempt:
                raise Preempted(self.preempt)
            self.tick(sp)
        stats = segment_stats(index, path, seg, _tail(self.samples, self._n_samples - n0),
                              _tail(self.edges, self._n_edges - e0), start_sp,
                              self.s.settle_band, t0, self.est.t)
        stats["rejected_edges"] = self.est.rejected - rejected0     # tach periods the outlier gate refused
        self.event(done_text(path, stats["setpoint_rad_s"]))        # where its window ends, for the pictures
        if isinstance(seg, Settle):
            stats["settled"] = settled
        return stats


def _tail(history: deque, n: int) -> list:
    """The last n items (all that is kept, if fewer: a segment longer than the history)."""
    n = min(n, len(history))
    return list(itertools.islice(history, len(history) - n, None)) if n else []


def segment_stats(index, path, seg, samples, edges, start_sp, band, t_start, t_end) -> dict:
    """Figures over the samples and edges the segment holds, on their own timestamps (MCU
    clock): duration from the segment's first to its last instant."""
    sp = samples[-1].setpoint if samples else start_sp
    t0 = t_start
    out = {"index": index, "segment": path, "kind": seg.kind, "setpoint_rad_s": sp,
           "duration_s": round(max(t_end - t_start, 0.0), 6), "samples": len(samples), "edges": len(edges)}
    if samples and samples[0].t > t_start + 1.0:      # longer than the loop's history
        out["stats_from_s"] = round(samples[0].t - t_start, 6)
    out.update(_tach_quality(samples, t_end))
    out.update(_settling([(t - t0, w) for t, w in edges], sp, start_sp, band, ""))
    if samples and samples[0].true is not None:
        out.update(_settling([(s.t - t0, s.true) for s in samples], sp, start_sp, band, "true_"))
    return out


def _tach_quality(samples, t_end) -> dict:
    """Tach-blind time (ticks whose duty was the model's, held: edges overdue or refused), its
    separate spans, and the spurious edges set aside, over the segment's samples."""
    blind_s, spans, was = 0.0, 0, False
    for i, s in enumerate(samples):
        if s.tach_blind:
            blind_s += (samples[i + 1].t if i + 1 < len(samples) else t_end) - s.t
            spans += not was
        was = s.tach_blind
    spurious = samples[-1].spurious - samples[0].spurious if samples else 0
    return {"tach_blind_s": round(blind_s, 6), "tach_blind_spans": spans, "spurious_edges": spurious}


def _settling(series, sp, start_sp, band, prefix) -> dict:
    """settle_s (within `band` of the setpoint for the rest of the segment), then mean, RMS
    error and overshoot over the part after settling (over all of it when it never settles)."""
    keys = ("mean_rad_s", "rms_error_rad_s", "settle_s", "overshoot_frac")
    if not series or sp <= 0:
        return {prefix + k: None for k in keys}
    t = np.array([p[0] for p in series])
    w = np.array([p[1] for p in series])
    outside = np.nonzero(np.abs(w - sp) > band * sp)[0]
    if len(outside) == 0:
        settle = 0.0
    elif outside[-1] + 1 < len(w):
        settle = float(t[outside[-1] + 1])
    else:
        settle = None
    after = w[t >= settle] if settle is not None else w
    peak = (w.max() - sp) if sp >= start_sp else (sp - w.min())
    return {prefix + "mean_rad_s": float(after.mean()),
            prefix + "rms_error_rad_s": float(np.sqrt(np.mean((after - sp) ** 2))),
            prefix + "settle_s": settle,
            prefix + "overshoot_frac": float(max(peak, 0.0) / sp)}
