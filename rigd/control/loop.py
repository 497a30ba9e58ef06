"""The fixed-rate control loop: each tick, tach facts -> speed estimate -> setpoint ->
regulator -> duty command, with the safety trips. One instance holds the estimator and
regulator state across segments, so schedules and scripted calls continue bumplessly.

It drives a session: an object with `link` (RigLink), `advance(dt)` (one tick of its clock)
and `true_speed()` (the plant's speed when simulated, else None).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rigd.config import control_default as _default  # one source of defaults
from rigd.control.estimator import EstimatorSettings, SpeedEstimator
from rigd.control.model import MotorModel
from rigd.control.regulator import Regulator, RegulatorSettings
from rigd.link import rigd_mavlink as mav
from rigd.schedule.model import Mark, Settle
from rigd.schedule.profile import nominal_duration, setpoint


class RunAborted(RuntimeError):
    """A safety trip or a lost link stopped the run; the motor was commanded to stop."""


class Preempted(RuntimeError):
    """Stop or e-stop asked for while a segment ran."""


@dataclass
class LoopSettings:
    model: MotorModel
    tick_s: float = _default("tick_s")                # 100 Hz
    settle_band: float = _default("settle_band")      # settle_s: within 2 % for the rest
    max_speed_rad_s: float = _default("max_speed_rad_s")
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    regulator: RegulatorSettings = field(default_factory=RegulatorSettings)
    tach_loss_s: float = _default("tach_loss_s")      # driven, no edge this long (or 3 periods)
    link_loss_s: float = _default("link_loss_s")      # no new telemetry for this long
    twin_feedforward: bool = _default("twin_feedforward")

    @classmethod
    def from_config(cls, cfg, model: MotorModel) -> "LoopSettings":
        """From the validated rigd.config.ControlConfig."""
        return cls(model=model, tick_s=cfg.tick_s, settle_band=cfg.settle_band,
                   max_speed_rad_s=cfg.max_speed_rad_s, tach_loss_s=cfg.tach_loss_s,
                   link_loss_s=cfg.link_loss_s, twin_feedforward=cfg.twin_feedforward,
                   estimator=EstimatorSettings(markers=cfg.markers, observer_gain=cfg.observer_gain,
                                               disturbance_gain=cfg.disturbance_gain,
                                               outlier_frac=cfg.outlier_frac, pitch_learning=cfg.pitch_learning),
                   regulator=RegulatorSettings(kp=cfg.kp, ki=cfg.ki, slew_rad_s2=cfg.slew_rad_s2,
                                               max_duty=cfg.max_duty, integral_limit=cfg.integral_limit))


@dataclass
class Sample:
    t: float                  # MCU clock, s
    setpoint: float
    estimate: float           # observer speed, rad/s
    duty: float
    true: float | None        # the plant's speed when simulated
    angle: float = 0.0        # observer arm angle, rad


class ControlLoop:
    def __init__(self, session, settings: LoopSettings, on_sample=None, on_event=None):
        self.session = session
        self.link = session.link
        self.s = settings
        self.est = SpeedEstimator(settings.model, settings.estimator)
        self.reg = Regulator(settings.model, settings.regulator)
        self.setpoint = 0.0
        self.armed = False
        self.samples: list[Sample] = []
        self.edges: list[tuple[float, float]] = []
        self.events: list[tuple[float, str]] = []
        self.on_sample = on_sample
        self.on_event = on_event
        self._stale = 0.0
        self._armed_at_us = 0
        self.preempt = None               # set (from any thread) to a reason: the segment ends
        self.load_torque = None           # callable -> predicted load, N m (the lockstep twin)
        if settings.twin_feedforward and settings.model.duty_per_nm is None:
            raise ValueError("control.twin_feedforward needs the motor model's duty_per_nm")

    # ---------------------------------------------------------------- life cycle
    def start(self) -> None:
        dt = self.s.tick_s
        for _ in range(300):
            if self.link.telemetry is not None:
                break
            self.session.advance(dt)
        else:
            raise RunAborted("no telemetry from the rig within 3 s")
        seq = self.link.send_command(mav.RIG_CMD_ARM)
        for _ in range(100):
            self.session.advance(dt)
            if seq in self.link.acks:
                break
        if self.link.acks.get(seq) != mav.RIG_RESULT_OK:
            self.stop("refused to arm")
            raise RunAborted(f"the rig refused to arm (result {self.link.acks.get(seq)}): "
                             "clear the e-stop first")
        tel = self.link.telemetry
        # a fresh estimate at every arm: after a trip the old edge history means nothing
        self.est = SpeedEstimator(self.s.model, self.s.estimator)
        self.est.t = tel.time_us / 1e6
        self.est.update(tel.edge_count, tel.last_edge_ticks, tel.edge_period_ticks)
        self.reg.start(0.0, 0.0)
        self.armed = True
        self._armed_at_us = tel.time_us
        self.event("armed")

    def stop(self, cause: str = "stopped") -> None:
        """Command the motor off and disarm (always safe to call)."""
        try:
            self.link.send_command(mav.RIG_CMD_DISARM)
            for _ in range(3):
                self.session.advance(self.s.tick_s)
        except Exception:      # the link may be what failed; the firmware watchdog covers it
            pass
        self.armed = False
        self.event(cause)

    def estop(self) -> None:
        try:
            self.link.send_command(mav.RIG_CMD_ESTOP)
            self.session.advance(self.s.tick_s)
        finally:
            self.armed = False
            self.event("e-stop")

    def event(self, text: str) -> None:
        self.events.append((self.est.t, text))
        if self.on_event:
            self.on_event(self.est.t, text)

    @property
    def time_s(self) -> float:
        return self.est.t

    # ---------------------------------------------------------------- ticking
    def tick(self, sp: float) -> None:
        """One control tick towards setpoint `sp`."""
        link, dt = self.link, self.s.tick_s
        tel = link.telemetry
        self.est.predict(tel.time_us / 1e6, tel.duty / 65535)
        if self.est.update(tel.edge_count, tel.last_edge_ticks, tel.edge_period_ticks):
            self.edges.append((self.est.t, self.est.measured))
        self._check_safety(tel)
        self.setpoint = sp
        load_ff = 0.0
        if self.s.twin_feedforward and self.load_torque is not None:
            torque = self.load_torque()
            load_ff = (torque or 0.0) * self.s.model.duty_per_nm
        duty = self.reg.step(sp, self.est.omega, self.est.disturbance + load_ff, dt)
        link.send_command(mav.RIG_CMD_SET_DUTY, int(round(duty * 65535)))
        sample = Sample(self.est.t, sp, self.est.omega, duty, self.session.true_speed(), self.est.angle)
        self.samples.append(sample)
        if self.on_sample:
            try:
                self.on_sample(sample)
            except RunAborted as exc:      # e.g. the recording's disk is full
                self.stop(str(exc))
                raise
        last = tel.time_us
        self.session.advance(dt)
        if link.telemetry.time_us == last:
            self._stale += dt
            if self._stale >= self.s.link_loss_s:
                self.stop("link lost")
                raise RunAborted(f"link lost: no telemetry for {self.s.link_loss_s} s; motor stopped")
        else:
            self._stale = 0.0

    def _check_safety(self, tel) -> None:
        cause = None
        if tel.state == mav.RIG_STATE_ESTOP:
            cause = "e-stop latched on the rig"
        elif tel.faults & mav.RIG_FAULT_OVERSPEED or self.est.measured > 1.1 * self.s.max_speed_rad_s:
            cause = f"overspeed ({self.est.measured:.2f} rad/s)"
        elif self.armed and tel.state != mav.RIG_STATE_ARMED and tel.time_us > self._armed_at_us + 30_000:
            cause = "the rig disarmed itself (command watchdog?)"
        elif self.reg.duty > 0.15 and self.est.last_edge_t is not None:
            quiet = self.est.t - self.est.last_edge_t
            # overdue against the last measured speed (the observer's own speed falls
            # when edges stop, so it cannot be the yardstick)
            if quiet > max(self.s.tach_loss_s, 3 * 2 * math.pi / max(self.est.measured, 0.5)):
                cause = f"tach lost while driven: no edge for {quiet:.1f} s at duty {self.reg.duty:.2f}"
        if cause:
            self.stop(cause)
            raise RunAborted(f"{cause}; motor stopped")

    # ---------------------------------------------------------------- segments
    def run_segment(self, index: int, path: str, seg) -> dict:
        if isinstance(seg, Mark):
            self.event(f"mark: {seg.text}")
            return {"index": index, "segment": path, "kind": "mark", "text": seg.text, "t_s": round(self.est.t, 6)}
        n0, e0 = len(self.samples), len(self.edges)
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
        stats = segment_stats(index, path, seg, self.samples[n0:], self.edges[e0:], start_sp,
                              self.s.settle_band)
        if isinstance(seg, Settle):
            stats["settled"] = settled
        return stats


def segment_stats(index, path, seg, samples, edges, start_sp, band) -> dict:
    sp = samples[-1].setpoint if samples else start_sp
    t0 = samples[0].t if samples else 0.0
    out = {"index": index, "segment": path, "kind": seg.kind, "setpoint_rad_s": sp,
           "duration_s": round(len(samples) * (samples[1].t - samples[0].t), 6) if len(samples) > 1 else 0.0}
    out.update(_settling([(t - t0, w) for t, w in edges], sp, start_sp, band, ""))
    if samples and samples[0].true is not None:
        out.update(_settling([(s.t - t0, s.true) for s in samples], sp, start_sp, band, "true_"))
    return out


def _settling(series, sp, start_sp, band, prefix) -> dict:
    """settle_s (within `band` of the setpoint for the rest of the segment), then mean, RMS
    error and overshoot over the part after settling."""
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
    after = w[t >= settle] if settle is not None else w[-1:]
    peak = (w.max() - sp) if sp >= start_sp else (sp - w.min())
    return {prefix + "mean_rad_s": float(after.mean()),
            prefix + "rms_error_rad_s": float(np.sqrt(np.mean((after - sp) ** 2))),
            prefix + "settle_s": settle,
            prefix + "overshoot_frac": float(max(peak, 0.0) / sp)}
