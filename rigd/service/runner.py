"""Run a schedule on a rig, on one of two clocks.

A SimSession advances an in-process simulated device (virtual rig or firmware in simavr)
in lockstep with the control loop: deterministic, and as fast as the CPU allows (or N
times real time). A PortSession runs on the wall clock over a serial port. The loop is
the same (rigd.control.loop).
"""
from __future__ import annotations

import threading
import time
from typing import Protocol

from rigd import realtime

from rigd.config import LinkConfig
from rigd.control.loop import ControlLoop, LoopSettings, Preempted, RunAborted
from rigd.link.link import RigLink
from rigd.link.tlog import simulated_clock
from rigd.schedule.model import RPM, Pause, Ramp, Schedule, ScheduleAbort, SegmentAbort, next_setpoint
from rigd.schedule.profile import remaining, span

__all__ = ["Session", "SimSession", "PortSession", "run_schedule", "execute", "Watch", "RunAborted",
           "ScheduleAborted"]


class Session(Protocol):
    """What the control loop drives: a rig on some clock.

    `link`         the RigLink; telemetry, acks and parameter replies land in it.
    `advance(dt)`  let dt seconds of the session's clock pass. Lockstep: the device runs
                   exactly dt of its own time, then its bytes are fed to the link. Real
                   time: returns dt after the previous advance (sleep, then spin), never in
                   a burst to catch up after being late; the link's reader thread feeds it.
    `clock()`      the session's clock, s: device time in lockstep, monotonic wall time
                   otherwise; deadlines (confirmations, parameter replies) use it.
    `due()`        True when the next tick is already due (real time only): zero-time work
                   such as a run of marks ticks then, so the MCU's watchdog is fed.
    `true_speed()` the plant's speed when simulated, else None.
    `close()`      release the device or port.
    `realtime`     True on the wall clock (ticks can be late), False in lockstep.
    `priority`     the scheduling the loop's thread got (rigd.realtime), None in lockstep.
    """
    link: RigLink
    realtime: bool

    def advance(self, dt: float) -> None: ...
    def clock(self) -> float: ...
    def due(self) -> bool: ...
    def true_speed(self) -> float | None: ...
    def close(self) -> None: ...


class SimSession:
    """Lockstep: each tick advances the device by exactly one tick of its own time."""
    realtime = False
    priority = None                        # nothing to be late for: normal scheduling

    def __init__(self, device, speedup: float | None = None, tlog=None):
        self.device = device
        # the tlog on simulated time (the plant's: it runs with the MCU's clock and does not
        # restart when the simulated MCU resets), not the wall clock (rigd.link.tlog)
        sim_time = (lambda: device.plant.time_s) if hasattr(device, "plant") else (lambda: device.time_s)
        self.link = RigLink(LinkConfig(port="sim", tlog=str(tlog) if tlog else None), writer=device.write,
                            tlog_clock=simulated_clock(sim_time))
        self.speedup = speedup
        self._wall0 = time.monotonic()
        self._sim0 = device.time_s
        # for rigd.service.pace: the first time the session was ahead of N x the wall clock
        # (its start-up backlog caught up), as (device s, wall s)
        self.caught_up: tuple[float, float] | None = None

    def advance(self, dt: float) -> None:
        self.device.step(dt)
        self.link.feed(self.device.read())
        if self.speedup:
            ahead = (self.device.time_s - self._sim0) / self.speedup - (time.monotonic() - self._wall0)
            if ahead > 0:
                if self.caught_up is None:
                    self.caught_up = (self.device.time_s, time.monotonic())
                time.sleep(ahead)

    def clock(self) -> float:
        return self.device.time_s

    def due(self) -> bool:
        return False                       # its clock only moves when the loop moves it

    def true_speed(self) -> float | None:
        return self.device.plant.omega_rad_s

    def close(self) -> None:
        getattr(self.device, "close", lambda: None)()


class PortSession:
    """Real time over a serial port (the rig, or `rigd sim` on a pty)."""
    realtime = True

    def __init__(self, port: str, cfg: LinkConfig | None = None):
        self.link = RigLink(cfg or LinkConfig(port=port)).open()
        self.process_priority = realtime.nice_process(self.link.cfg.realtime_priority)
        self._next = time.perf_counter()
        self._dt = 0.01
        self.priority: str | None = None       # the loop thread's scheduling (rigd.realtime)
        self._elevated: set[int] = set()       # the threads that drove it (the loop's, mostly)

    SPIN_S = 0.0008                        # sleep to this short of the tick, then spin

    def advance(self, dt: float) -> None:
        if threading.get_ident() not in self._elevated:    # a thread that drives the rig
            self._elevated.add(threading.get_ident())
            self.priority = realtime.elevate(realtime.LOOP, self.link.cfg.realtime_priority)
        self._dt = dt
        self._next += dt
        delay = self._next - time.perf_counter()
        if delay <= 0:
            self._next = time.perf_counter()   # late: do not try to catch up in a burst
            return
        # the OS wakes a sleeper up to ~1 ms late under load (not at real-time priority):
        # the last fraction is spun
        spin = 0.0 if self.priority.startswith("SCHED_FIFO") else self.SPIN_S
        if delay > spin:
            time.sleep(delay - spin)
        while time.perf_counter() < self._next:
            time.sleep(0)                  # yield the GIL: the link's reader must run meanwhile

    def clock(self) -> float:
        return time.perf_counter()

    def due(self) -> bool:
        return time.perf_counter() >= self._next + self._dt

    def true_speed(self) -> float | None:
        return None

    def close(self) -> None:
        if threading.get_ident() in self._elevated:
            realtime.restore()             # what the thread does next (reports, plots) is not urgent
        self.link.close()


class ScheduleAborted(RunAborted):
    """An abort condition of the schedule fired: the run ends "aborted" with this cause, the
    motor stopped (confirmed). Not a safety trip: nothing needs re-arming."""


class Watch:
    """A schedule's abort conditions, checked at every control tick (through the loop's sample
    stream): the top-level `[abort]` all along, a segment's own (or its container's) while
    that segment runs. `twin`: the lockstep twin (its latest observation), for the tip radius
    and verticality ranges."""

    def __init__(self, top: ScheduleAbort | None, twin=None):
        self.top, self.twin = top, twin
        self.seg: SegmentAbort | None = None
        self.where = ""
        self.t0: float | None = None
        self._since: dict = {}

    def enter(self, path: str, seg) -> None:
        self.seg = seg.abort
        self.where = f"segment {path} ({seg.kind})"
        self._since = {k: v for k, v in self._since.items() if k[0] == "top"}

    def check_time(self, t: float) -> None:
        if self.t0 is None:
            self.t0 = t
        if self.top is not None and self.top.max_time_s is not None and t - self.t0 > self.top.max_time_s:
            raise ScheduleAborted(f"abort: the run's time passed max_time_s {self.top.max_time_s:g} s "
                                  f"(in {self.where})")

    def check(self, sample) -> None:
        t = sample.t
        self.check_time(t)
        obs = getattr(self.twin, "latest", None) if self.twin is not None else None
        for scope, ab in (("top", self.top), ("segment", self.seg)):
            if ab is None:
                continue
            err = abs(sample.estimate - sample.setpoint)
            found = {}
            if ab.speed_error_rad_s is not None and err > ab.speed_error_rad_s:
                found["speed_error_rad_s"] = (f"speed error {err:.3g} rad/s above speed_error "
                                              f"{ab.speed_error_rad_s:.4g} rad/s")
            if ab.speed_error_frac is not None and sample.setpoint > 0 and err > ab.speed_error_frac * sample.setpoint:
                found["speed_error_frac"] = (f"speed error {err / sample.setpoint:.2%} of the setpoint above "
                                             f"speed_error_frac {ab.speed_error_frac:g}")
            if obs is not None:
                for f, v in (("tip_radius_m", obs.tip_radius_m), ("verticality_m", obs.verticality_m)):
                    r = getattr(ab, f)
                    if r is not None and not r[0] <= v <= r[1]:
                        found[f] = f"the twin's {f[:-2].replace('_', ' ')} {v:.4g} m outside {f} [{r[0]:g}, {r[1]:g}]"
            for name in ab.conditions():
                key = (scope, name)
                if name not in found:
                    self._since.pop(key, None)
                    continue
                since = self._since.setdefault(key, t)
                if t - since >= ab.for_s - 1e-9:
                    held = f" for {ab.for_s:g} s" if ab.for_s else ""
                    origin = "the schedule's [abort]" if scope == "top" else "its abort"
                    raise ScheduleAborted(f"abort: {found[name]}{held} (in {self.where}, {origin})")


def _watching(loop, watch: Watch):
    """Wrap the loop's sample callback so every tick is checked; returns the undo."""
    inner = loop.on_sample

    def on_sample(sample):
        if inner is not None:
            inner(sample)
        watch.check(sample)          # a ScheduleAborted here: the loop stops the motor, re-raises
    loop.on_sample = on_sample
    return lambda: setattr(loop, "on_sample", inner)


def _pace(session, tick_s: float) -> None:
    """While waiting for a person, virtual time runs at most at real time (a pause at
    --speedup max would otherwise pile up hours of device time and recording)."""
    if isinstance(session, SimSession) and session.speedup is None:
        time.sleep(tick_s)


def _wait(loop, until, what: str, sp: float, watch: Watch | None) -> None:
    """Tick (armed: hold `sp`; disarmed: idle) until `until()` is true; a preempt raises."""
    while not until():
        if loop.preempt:
            raise Preempted(loop.preempt)
        if loop.armed:
            loop.tick(sp)
        else:
            loop.idle()
            if watch is not None:
                watch.check_time(loop.time_s)
        _pace(loop.session, loop.s.tick_s)


def _pause(loop, index: int, path: str, seg: Pause, resume, on_pause, watch) -> dict:
    if resume is None:
        raise RunAborted(f"segment {path} (pause): nothing can resume this run")
    sp, t0 = loop.setpoint, loop.time_s
    what = f"paused at segment {path}" + (f" ({seg.text})" if seg.text else "")
    what += ": motor stopped" if seg.stop else f": holding {sp:g} rad/s ({sp / RPM:.1f} rpm)"
    loop.event(what)
    if seg.stop and loop.armed:
        loop.stop("paused: motor stopped")
    if on_pause is not None:
        on_pause(what)
    _wait(loop, resume, what, sp, watch)
    if seg.stop:
        loop.start()                      # re-armed (confirmed); the next segment starts from 0
        loop.setpoint = 0.0
    loop.event(f"resumed (segment {path})")
    return {"index": index, "segment": path, "kind": "pause", "setpoint_rad_s": 0.0 if seg.stop else sp,
            "duration_s": round(loop.time_s - t0, 6), "text": seg.text, "stop": seg.stop}


def execute(loop, primitives, watch: Watch | None = None, resume=None, on_segment=None,
            on_pause=None, rest=None) -> tuple[list[dict], float]:
    """Run expanded segments on an armed loop: pauses wait for `resume()` to say so, ramps
    by rate get their duration from the setpoint they start at, the watch's abort conditions
    are checked every tick. Each segment's figures gain `elapsed_s` (since the first) and
    `remaining_s` (the nominal time of the rest: [shortest, longest] where settles make it
    a range; pauses count 0). A RunAborted (ScheduleAborted) or Preempted carries the
    segments that finished in `.segments`. Returns (segments, the nominal setpoint at the end:
    a ramp's `to`, not its last tick's setpoint). `rest`: remaining(primitives), when the
    caller worked it out off the loop thread."""
    rest = rest if rest is not None else remaining(primitives)
    segments: list[dict] = []
    t0 = loop.time_s
    undo = _watching(loop, watch) if watch is not None else None
    try:
        if watch is not None:
            watch.t0 = t0
        end_sp = loop.setpoint
        cut = None                                # the segment under way, for a trip's report
        for index, (path, seg) in enumerate(primitives):
            cut = {"index": index, "segment": path, "kind": seg.kind, "of": len(primitives)}
            stats_start = end_sp                  # the nominal setpoint it starts from
            if isinstance(seg, Ramp):
                seg = seg.resolved(end_sp)
            if watch is not None:
                watch.enter(path, seg)
            if isinstance(seg, Pause):
                stats = _pause(loop, index, path, seg, resume, on_pause, watch)
            else:
                stats = loop.run_segment(index, path, seg)
            stats["elapsed_s"] = round(loop.time_s - t0, 3)
            stats["remaining_s"] = span(*rest[index])
            segments.append(stats)
            if on_segment:
                on_segment(stats)
            end_sp = next_setpoint(seg, stats_start)
            cut = None
    except (RunAborted, Preempted) as exc:
        exc.segments, exc.cut = segments, cut
        raise
    finally:
        if undo is not None:
            undo()
    return segments, end_sp


def run_schedule(schedule: Schedule, session, settings: LoopSettings, loop: ControlLoop | None = None,
                 on_segment=None, resume=None, twin=None, on_pause=None, on_hold=None) -> dict:
    """Arm, run every segment, then end as the schedule says: `end = "stop"` stops the motor;
    `end = "hold"` keeps the last setpoint until `resume()` (Enter) or a preempt (a signal),
    then stops (a standalone run has no one to hand the motor to). `on_segment(stats)` as each
    segment ends; `resume()`: True once the operator resumes a pause; `twin`: the lockstep twin
    for abort conditions on it. A RunAborted (ScheduleAborted: an abort condition) or
    Preempted carries the segments that finished in `.segments`. However it ends, the motor
    is stopped and the rig asked to confirm it (rigd.service.ending.conclude): the result's
    "ending", or the exception's `.ending`, says how it ended and what the rig said."""
    from rigd.service.ending import Ending, conclude
    where = schedule.needs_twin()
    if where and twin is None:
        raise ValueError(f"{where}: the twin's tip radius or verticality needs the lockstep twin")
    settings.max_speed_rad_s = min(settings.max_speed_rad_s, schedule.max_speed_rad_s)
    loop = loop or ControlLoop(session, settings)
    segments = []
    primitives = schedule.primitives()        # expanded before arming: it takes time
    watch = Watch(schedule.abort, twin) if (schedule.abort is not None or any(
        s.abort is not None for _, s in primitives) or where) else None
    held = None
    driven = False                            # a refused arm drove nothing: its ending says so
    try:
        loop.start()
        driven = True
        segments, sp = execute(loop, primitives, watch, resume, on_segment, on_pause)
        if schedule.end == "hold" and loop.armed:
            t0 = loop.time_s
            if on_hold is not None:
                on_hold(sp)
            loop.event(f"schedule done; holding {sp:g} rad/s (end = hold)")
            try:
                _wait(loop, resume or (lambda: False), "hold", sp, None)
                held = f"held {sp:g} rad/s for {loop.time_s - t0:.1f} s after the schedule (end = hold), until resumed"
            except Preempted as exc:
                held = f"held {sp:g} rad/s for {loop.time_s - t0:.1f} s after the schedule (end = hold), until {exc}"
                loop.preempt = None
    except (RunAborted, Preempted) as exc:
        if not hasattr(exc, "segments"):
            exc.segments = segments
        interrupted = isinstance(exc, Preempted)
        status, cause = ("interrupted", f"interrupted by {exc}") if interrupted else ("aborted", str(exc))
        if driven:
            exc.ending = conclude(loop, status, cause, segments=exc.segments, cut=getattr(exc, "cut", None))
        else:                                 # start() stopped it already; nothing was driven
            exc.ending = Ending(status, cause, None, segments=exc.segments)
        raise
    except BaseException as exc:               # a bug, stderr gone, a KeyboardInterrupt: stop, say so
        exc.ending = conclude(loop, "aborted", f"{type(exc).__name__}: {exc}", segments=segments)
        raise
    ending = conclude(loop, "completed", "completed", segments=segments, held=held)
    return {"name": schedule.name, "ended": ending.ended, "segments": segments, "held": held,
            "ending": ending, "link": loop.link.summary(), "rejected_edges": loop.est.rejected, "loop": loop}
