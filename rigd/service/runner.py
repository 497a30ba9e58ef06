"""Run a schedule on a rig: the fixed-rate control loop, its safety trips and its record.

One loop, two clocks: a SimSession advances an in-process simulated device (virtual rig or
firmware in simavr) in lockstep with the loop, so a run is deterministic and as fast as
the CPU allows (or N times real time); a PortSession runs on the wall clock over a serial
port. The loop is the same.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from rigd.config import LinkConfig
from rigd.control.estimator import EstimatorSettings, SpeedEstimator
from rigd.control.model import MotorModel
from rigd.control.regulator import Regulator, RegulatorSettings
from rigd.link import rigd_mavlink as mav
from rigd.link.link import RigLink
from rigd.schedule.model import Mark, Schedule, Settle
from rigd.schedule.profile import nominal_duration, setpoint


class RunAborted(RuntimeError):
    """A safety trip or a lost link stopped the run; the motor was commanded to stop."""


@dataclass
class RunSettings:
    model: MotorModel
    tick_s: float = 0.01
    settle_band: float = 0.02             # settle_s: within 2 % for the rest of the segment
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    regulator: RegulatorSettings = field(default_factory=RegulatorSettings)
    tach_loss_s: float = 2.0              # driven, and no edge for this long (or 3 periods)
    link_loss_s: float = 0.5              # no telemetry for this long


class SimSession:
    """Lockstep: each tick advances the device by exactly tick_s of its own time."""

    def __init__(self, device, speedup: float | None = None):
        self.device = device
        self.link = RigLink(LinkConfig(port="sim"), writer=device.write)
        self.speedup = speedup
        self._wall0 = time.monotonic()
        self._sim0 = device.time_s

    def advance(self, dt: float) -> None:
        self.device.step(dt)
        self.link.feed(self.device.read())
        if self.speedup:
            ahead = (self.device.time_s - self._sim0) / self.speedup - (time.monotonic() - self._wall0)
            if ahead > 0:
                time.sleep(ahead)

    def true_speed(self) -> float | None:
        return self.device.plant.omega_rad_s

    def close(self) -> None:
        getattr(self.device, "close", lambda: None)()


class PortSession:
    """Real time over a serial port (the rig, or `rigd sim` on a pty)."""

    def __init__(self, port: str):
        self.link = RigLink(LinkConfig(port=port)).open()
        self._next = time.monotonic()

    def advance(self, dt: float) -> None:
        self._next += dt
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            self._next = time.monotonic()

    def true_speed(self) -> float | None:
        return None

    def close(self) -> None:
        self.link.close()


@dataclass
class Sample:
    t: float
    setpoint: float
    estimate: float
    duty: float
    true: float | None


def run_schedule(schedule: Schedule, session, settings: RunSettings) -> dict:
    link, dt = session.link, settings.tick_s
    est = SpeedEstimator(settings.model, settings.estimator)
    reg = Regulator(settings.model, settings.regulator)
    _wait_for_telemetry(session, dt)
    seq = link.send_command(mav.RIG_CMD_ARM)
    for _ in range(100):
        session.advance(dt)
        if seq in link.acks:
            break
    if link.acks.get(seq) != mav.RIG_RESULT_OK:
        _stop(session, dt)
        raise RunAborted(f"the rig refused to arm (result {link.acks.get(seq)}): clear the e-stop?")
    tel = link.telemetry
    est.t = tel.time_us / 1e6
    est.update(tel.edge_count, tel.last_edge_ticks, tel.edge_period_ticks)
    reg.start(0.0, 0.0)
    segments, samples_all, edges_all = [], [], []
    sp_start, ended = 0.0, "completed"
    try:
        for index, (path, seg) in enumerate(schedule.primitives()):
            if isinstance(seg, Mark):
                segments.append({"index": index, "segment": path, "kind": "mark", "text": seg.text,
                                 "t_s": round(est.t, 6)})
                continue
            samples, edges = [], []
            t0, lo, hi = est.t, *nominal_duration(seg)
            in_band_since = None
            while True:
                t_in = est.t - t0
                sp = setpoint(seg, t_in, sp_start)
                if isinstance(seg, Settle):
                    close = est.measured and abs(est.measured - sp) <= seg.tolerance_frac * sp
                    in_band_since = (in_band_since if in_band_since is not None else est.t) if close else None
                    if (in_band_since is not None and est.t - in_band_since >= seg.min_s) or t_in >= hi:
                        break
                elif t_in >= hi - 1e-9:
                    break
                tel = link.telemetry
                est.predict(tel.time_us / 1e6, tel.duty / 65535)
                if est.update(tel.edge_count, tel.last_edge_ticks, tel.edge_period_ticks):
                    edges.append((est.t, est.measured))
                _check_safety(est, reg, schedule, settings, tel)
                duty = reg.step(sp, est.omega, est.disturbance, dt)
                link.send_command(mav.RIG_CMD_SET_DUTY, int(round(duty * 65535)))
                samples.append(Sample(est.t, sp, est.omega, duty, session.true_speed()))
                last_time = tel.time_us
                session.advance(dt)
                if link.telemetry.time_us == last_time:
                    _count_stale(est, settings, dt)
                else:
                    est._stale = 0.0
            segments.append(_segment_stats(index, path, seg, samples, edges, settings.settle_band))
            samples_all += samples
            edges_all += edges
            sp_start = setpoint(seg, hi if not isinstance(seg, Settle) else 0.0, sp_start)
    except RunAborted as exc:
        ended = str(exc)
        raise
    finally:
        _stop(session, dt)
    return {"name": schedule.name, "ended": ended, "segments": segments,
            "series": {"t": [s.t for s in samples_all], "setpoint": [s.setpoint for s in samples_all],
                       "estimate": [s.estimate for s in samples_all], "duty": [s.duty for s in samples_all],
                       "true": [s.true for s in samples_all], "edges": edges_all},
            "link": link.summary(), "rejected_edges": est.rejected}


def _wait_for_telemetry(session, dt: float) -> None:
    for _ in range(300):
        if session.link.telemetry is not None:
            return
        session.advance(dt)
    raise RunAborted("no telemetry from the rig within 3 s")


def _count_stale(est, settings: RunSettings, dt: float) -> None:
    est._stale = getattr(est, "_stale", 0.0) + dt
    if est._stale >= settings.link_loss_s:
        raise RunAborted(f"link lost: no telemetry for {settings.link_loss_s} s; motor stopped")


def _check_safety(est, reg, schedule: Schedule, settings: RunSettings, tel) -> None:
    if tel.state == mav.RIG_STATE_ESTOP:
        raise RunAborted("e-stop latched on the rig; motor stopped")
    if tel.faults & mav.RIG_FAULT_OVERSPEED or est.measured > 1.1 * schedule.max_speed_rad_s:
        raise RunAborted(f"overspeed: {est.measured:.2f} rad/s over the limit; motor stopped")
    if tel.faults & mav.RIG_FAULT_FAILSAFE:
        raise RunAborted("the rig's command watchdog fired (link too slow?); motor stopped")
    if reg.duty > 0.15 and est._last_edge_t is not None:
        quiet = est.t - est._last_edge_t
        expected = 2 * math.pi / max(est.omega, 0.5)
        if quiet > max(settings.tach_loss_s, 3 * expected):
            raise RunAborted(f"tach lost while driven: no edge for {quiet:.1f} s at duty "
                             f"{reg.duty:.2f}; motor stopped")


def _stop(session, dt: float) -> None:
    try:
        session.link.send_command(mav.RIG_CMD_DISARM)
        for _ in range(3):
            session.advance(dt)
    except Exception:      # the link may be the thing that failed; the firmware watchdog covers it
        pass


def _segment_stats(index, path, seg, samples, edges, band) -> dict:
    sp = samples[-1].setpoint if samples else 0.0
    t0 = samples[0].t if samples else 0.0
    out = {"index": index, "segment": path, "kind": seg.kind, "setpoint_rad_s": sp,
           "duration_s": round(samples[-1].t - t0 + (samples[1].t - samples[0].t if len(samples) > 1 else 0), 6)
           if samples else 0.0}
    meas = [(t - t0, w) for t, w in edges]
    out.update(_settling(meas, sp, band, "", samples_from=samples[0].setpoint if samples else sp))
    if samples and samples[0].true is not None:
        true = [(s.t - t0, s.true) for s in samples]
        out.update(_settling(true, sp, band, "true_", samples_from=samples[0].setpoint))
    return out


def _settling(series, sp, band, prefix, samples_from) -> dict:
    """settle_s, then mean, RMS error and overshoot over the part after settling."""
    if not series or sp <= 0:
        return {f"{prefix}mean_rad_s": None, f"{prefix}rms_error_rad_s": None,
                f"{prefix}settle_s": None, f"{prefix}overshoot_frac": None}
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
    rising = sp >= samples_from
    peak = (w.max() - sp) if rising else (sp - w.min())
    return {f"{prefix}mean_rad_s": float(after.mean()),
            f"{prefix}rms_error_rad_s": float(np.sqrt(np.mean((after - sp) ** 2))),
            f"{prefix}settle_s": settle,
            f"{prefix}overshoot_frac": float(max(peak, 0.0) / sp)}
