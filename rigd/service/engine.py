"""The one run engine: a job's segments on a control loop, and how the job ends.

`rigd run` and every daemon job go through `run_job`, the only place a job ends. However
it ends (completed, an abort condition, a trip, a stop or a signal, a bug) the motor is
stopped and the rig asked to confirm it (rigd.service.ending.conclude), and the result is
an Ending that says so. The one exception is a job whose schedule ends `end = "hold"` for a
caller that takes the motor over (the daemon, `hand_over=True`): it ends holding, and its
Ending says that the motor turns.
"""
from __future__ import annotations

import time
import traceback
from dataclasses import dataclass
from typing import Callable

from rigd.control.loop import Preempted, RunAborted
from rigd.schedule.model import RPM, Pause, Ramp, ScheduleAbort, SegmentAbort, next_setpoint
from rigd.schedule.profile import nominal_duration, remaining, span
from rigd.schedule.shape import shape_start
from rigd.service.ending import Ending, conclude
from rigd.service.runner import SimSession

__all__ = ["Job", "Hooks", "run_job", "run_schedule", "execute", "Watch", "ScheduleAborted", "job_of"]


class ScheduleAborted(RunAborted):
    """An abort condition of the schedule fired: the run ends "aborted" with this cause, the
    motor stopped (confirmed). Not a safety trip: nothing needs re-arming."""


class Watch:
    """A schedule's abort conditions, checked at every control tick (through the loop's sample
    stream): the top-level `[abort]` all along, a segment's own (or its container's) while
    that segment runs. `twin`: the lockstep twin (its latest observation), for the tip radius
    and verticality ranges."""

    def __init__(self, top: ScheduleAbort | None, twin=None, cameras=None):
        self.top, self.twin = top, twin
        self.cameras = cameras            # a rigd.camera.run.CameraRun: a shape hold's outer loop measures on it
        self.trim = None                  # that outer loop while a shape hold runs (rigd.schedule.shape_trim)
        self._trim_seg = None             # the hold (a copy of the plan's) whose setpoint it moves
        self.on_event = lambda text: None
        self.seg: SegmentAbort | None = None
        self.where = ""
        self.t0: float | None = None
        self._since: dict = {}
        self.shape = None                 # the shape segment under way (rigd.record.shape_results)
        self._shape_obs_t = None

    def enter(self, path: str, seg, t: float | None = None) -> None:
        self.seg = seg.abort
        self.where = f"segment {path} ({seg.kind})"
        self._since = {k: v for k, v in self._since.items() if k[0] == "top"}
        self._enter_shape(seg, t)

    def _enter_shape(self, seg, t: float | None) -> None:
        """A shape segment's primitives share one ShapeProgress, its hold marks the settled part."""
        from rigd.record.shape_results import ShapeProgress
        tag = seg.shape_tag
        if tag is None:
            self.shape = None
            return
        if self.shape is None or self.shape.info["segment"] != tag["segment"]:
            self.shape = ShapeProgress(tag)
            if t is not None:
                self.shape.start(t)
        self.trim = self._trim_seg = None
        if tag["role"] == "hold":
            self.shape.info = tag
            if t is not None:
                self.shape.hold(t, seg.duration_s)
            if self.cameras is not None and "slope_m_per_rad_s" in tag and not tag.get("open_reason"):
                from rigd.schedule.shape_trim import ShapeTrim
                self.trim = ShapeTrim(tag["track_quantity"], tag["track_m"], tag["speed_rad_s"],
                                      tag["slope_m_per_rad_s"], tag["trim_low_rad_s"], tag["trim_high_rad_s"],
                                      tag["trim_high_is"], tag["trim_low_is"], tag["settle_s"],
                                      self.cameras.hold_result, self.on_event, f"shape segment {tag['segment']}")
                self._trim_seg = seg

    def check_time(self, t: float) -> None:
        if self.t0 is None:
            self.t0 = t
        if self.top is not None and self.top.max_time_s is not None and t - self.t0 > self.top.max_time_s:
            raise ScheduleAborted(f"abort: the run's time passed max_time_s {self.top.max_time_s:g} s "
                                  f"(in {self.where})")

    def check(self, sample) -> None:
        t = sample.t
        self.check_time(t)
        if self.trim is not None:         # the next tick's setpoint; the inner loop and its checks unchanged
            self._trim_seg.speed_rad_s = self.trim.tick(t)
        obs = self.twin.latest if self.twin is not None else None
        if self.shape is not None and obs is not None and obs.time_s != self._shape_obs_t:
            self._shape_obs_t = obs.time_s
            self.shape.add(t, obs.tip_radius_m, obs.verticality_m)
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
            on_pause=None, rest=None, on_start=None, start: int = 0) -> tuple[list[dict], float]:
    """Run expanded segments on an armed loop: pauses wait for `resume()` to say so, ramps
    by rate get their duration from the setpoint they start at, the watch's abort conditions
    are checked every tick. Each segment's figures gain `elapsed_s` (since the first) and
    `remaining_s` (the nominal time of the rest: [shortest, longest] where settles make it
    a range; pauses count 0). A RunAborted (ScheduleAborted) or Preempted carries the
    segments that finished in `.segments`. Returns (segments, the nominal setpoint at the end:
    a ramp's `to`, not its last tick's setpoint). `rest`: remaining(primitives), when the
    caller worked it out off the loop thread. `on_start(cut, ahead)` as each segment starts
    (its index, path, kind and count; the nominal time from its start to the end), for progress.
    `start`: run from this index on (a resumed run), each segment keeping its index."""
    rest = rest if rest is not None else remaining(primitives)
    segments: list[dict] = []
    t0 = loop.time_s
    undo = _watching(loop, watch) if watch is not None else None
    try:
        if watch is not None and watch.t0 is None:   # a resume's lead-in started its clock already
            watch.t0 = t0
        end_sp = loop.setpoint
        cut = None                                # the segment under way, for a trip's report
        for index in range(start, len(primitives)):
            path, seg = primitives[index]
            cut = {"index": index, "segment": path, "kind": seg.kind, "of": len(primitives)}
            if seg.shape_tag is not None:         # a shape segment's part: a line says so where it is cut
                from rigd.record.shape_results import shape_cut
                cut["shape"] = shape_cut(primitives, index)
            if on_start is not None:             # the nominal time from its start to the end
                lo, hi = rest[index]
                a, b = nominal_duration(seg)
                on_start(dict(cut), span(lo + a, hi + b))
            stats_start = end_sp                  # the nominal setpoint it starts from
            if isinstance(seg, Ramp):
                seg = seg.resolved(end_sp)
            if watch is not None:
                if watch.cameras is not None and (seg.shape_tag or {}).get("slope_m_per_rad_s") is not None \
                        and not seg.shape_tag.get("open_reason"):
                    seg = seg.model_copy()        # the outer loop moves this run's copy, not the plan
                watch.on_event = loop.event
                watch.enter(path, seg, loop.time_s)
            _announce_shape(loop, seg, primitives[index - 1][1] if index > start else None,
                            watch is not None and watch.cameras is not None)
            if isinstance(seg, Pause):
                stats = _pause(loop, index, path, seg, resume, on_pause, watch)
            else:
                stats = loop.run_segment(index, path, seg)
            if seg.shape_tag is not None:
                stats["shape"] = _shape_stats(seg.shape_tag, watch)
            stats["elapsed_s"] = round(loop.time_s - t0, 3)
            stats["remaining_s"] = span(*rest[index])
            segments.append(stats)
            cut = None                            # finished: what follows cuts nothing of it
            if on_segment:
                on_segment(stats)
            end_sp = next_setpoint(seg, stats_start)
    except BaseException as exc:                  # a trip, a preempt, a lost link, a bug, Ctrl-C
        exc.segments, exc.cut = segments, cut
        raise
    finally:
        if undo is not None:
            undo()
    return segments, end_sp


def _announce_shape(loop, seg, before, cameras: bool) -> None:
    """An event as a shape segment begins: what it asks, the speed and how it is controlled."""
    tag = seg.shape_tag
    if tag is None or (before is not None and (before.shape_tag or {}).get("segment") == tag["segment"]):
        return
    from rigd.schedule.shape import asked_words, control_words
    loop.event(f"shape segment {tag['segment']}: {asked_words(tag)}: "
               f"{control_words(tag, cameras)}")


def _shape_stats(tag: dict, watch) -> dict:
    """A shape primitive's figures: its role; the hold's carry the shape segment's results."""
    if tag["role"] != "hold":
        return {"segment": tag["segment"], "role": tag["role"]}
    from rigd.record.shape_results import ShapeProgress, closed_result
    from rigd.schedule.shape import control_of
    cameras = watch is not None and watch.cameras is not None
    progress = watch.shape if watch is not None and watch.shape is not None else ShapeProgress(tag)
    out = progress.result()          # judged on the twin; the cameras' measurement, added later, rejudges it
    out["control"] = control_of(tag, cameras)
    if watch is not None and watch.trim is not None:
        closed_result(out, watch.trim, watch.shape.t0 if watch.shape is not None else None)
    return out


def describe_exception(exc: BaseException) -> str:
    """An exception in words: a LinkError is the link lost, anything else its type and text."""
    from rigd.link.link import LinkError
    if isinstance(exc, LinkError):
        return f"link lost: {exc}"
    return f"{type(exc).__name__}: {exc}"


@dataclass
class Job:
    """What to run and how it ends. `name`: the job in words ("schedule 'thesis'", "the hold
    job"); `end`: the schedule's end ("stop" or "hold"); `speed_limit`: the schedule's own
    limit, below the loop's, for this job only (its trips and the MCU's); `rest`:
    remaining(primitives), when worked out off the loop thread. The words of its ending:
    `completed`, and `interrupted` for a preempt ("interrupted by SIGINT" for a signal,
    "preempted: stop" for another client's stop)."""
    name: str
    primitives: list
    end: str = "stop"
    watch: Watch | None = None
    speed_limit: float | None = None
    rest: list | None = None
    completed: str = "completed"
    interrupted: str = "interrupted by {}"
    start: int = 0                     # resumed: the index it starts at (rigd.service.engine.resumed)
    lead_in: object | None = None      # resumed: a settle to the setpoint that segment starts from
    fingerprint: str | None = None     # the schedule's (Schedule.fingerprint), for its run folder


@dataclass
class Hooks:
    """What the caller hears while a job runs (any may be None). `on_start(cut, ahead)` and
    `on_segment(stats)` as each segment starts and ends; `on_pause(what)` when a pause waits;
    `resume()`: True once the operator resumed; `on_hold(sp)` when an `end = "hold"` begins
    (standalone); `on_preempted()` before the ending of a preempted job (the daemon serves the
    stop itself first); `on_trip(cause)` on a safety trip or a bug (the daemon latches it);
    `on_lead_in(stats)` when a resumed job's lead-in has settled."""
    on_start: Callable | None = None
    on_segment: Callable | None = None
    on_pause: Callable | None = None
    resume: Callable | None = None
    on_hold: Callable | None = None
    on_preempted: Callable | None = None
    on_trip: Callable | None = None
    on_lead_in: Callable | None = None


def job_of(schedule, twin=None, cameras=None, **fields) -> Job:
    """A schedule as a Job: its primitives expanded (it takes time: off the loop thread), its
    abort conditions watched (with the lockstep twin's figures where it names them), its shape
    holds closed on `cameras` (a CameraRun) where it has them."""
    where = schedule.needs_twin()
    if where and twin is None:
        raise ValueError(f"{where}: the twin's tip radius or verticality needs the lockstep twin")
    primitives = schedule.primitives()
    shapes = bool(schedule.shapes())
    watch = Watch(schedule.abort, twin, cameras if shapes else None) if (
        schedule.abort is not None or where or shapes or any(s.abort is not None for _, s in primitives)) else None
    return Job(f"schedule {schedule.name!r}", primitives, schedule.end, watch,
               speed_limit=schedule.max_speed_rad_s, **fields)


def _hold_until_resumed(loop, sp: float, resume, on_hold) -> str:
    """A standalone `end = "hold"`: hold `sp` until resume() (Enter) or a preempt (a signal);
    then the job ends (and stops: a standalone run has no one to hand the motor to)."""
    t0 = loop.time_s
    if on_hold is not None:
        on_hold(sp)
    loop.event(f"schedule done; holding {sp:g} rad/s (end = hold)")
    held = f"held {sp:g} rad/s for {{:.1f}} s after the schedule (end = hold), until {{}}"
    try:
        _wait(loop, resume or (lambda: False), "hold", sp, None)
        return held.format(loop.time_s - t0, "resumed")
    except Preempted as exc:
        loop.preempt = None
        return held.format(loop.time_s - t0, exc)


LEAD_IN_PATH = "resume"


def segment_index(primitives, segment: str) -> int:
    """The index of the segment at path `segment`, or ValueError in one line. A shape
    segment (its number, or any of its parts) starts at its first part: its path is what
    lands the line on its branch (past a fold and back), so no part of it runs alone."""
    paths = [p for p, _ in primitives]
    shapes = [(seg.shape_tag or {}).get("segment") for _, seg in primitives]
    if segment in shapes:
        return shapes.index(segment)
    if segment not in paths:
        shown = ", ".join(paths[:12]) + (f", ... ({len(paths)} in all)" if len(paths) > 12 else "")
        raise ValueError(f"no segment {segment} in the schedule (its segments: {shown})")
    return shape_start(primitives, paths.index(segment))


def resumed(job: Job, segment: str) -> Job:
    """The job from `segment` (a path as the run printed it) on: the segments before it are
    skipped, each later one keeps its index, and a lead-in settles to the setpoint that
    segment starts from in the whole schedule (its figures are then what they would have
    been, not a step from rest). ValueError in one line for a path the schedule lacks."""
    from rigd.schedule.model import Settle
    start = segment_index(job.primitives, segment)
    sp = 0.0
    for _, seg in job.primitives[:start]:
        sp = next_setpoint(seg.resolved(sp) if isinstance(seg, Ramp) else seg, sp)
    lead_in = Settle(kind="settle", speed_rad_s=sp, tolerance_frac=0.01, min_s=2.0, timeout_s=60.0) if sp > 0 else None
    return Job(job.name, job.primitives, job.end, job.watch, job.speed_limit, job.rest, job.completed,
               job.interrupted, start, lead_in, job.fingerprint)


def _lead_in(loop, job: Job, hooks: Hooks) -> dict | None:
    """A resumed job's lead-in (not one of its segments: its figures go to `Ending.lead_in`);
    a trip or preempt in it cuts the job's first segment, of which nothing ran."""
    if job.lead_in is None:
        return None
    path, seg = job.primitives[job.start]
    watch = job.watch                      # the schedule's [abort] holds through the lead-in too
    undo = _watching(loop, watch) if watch is not None else None
    try:
        if watch is not None:
            watch.t0 = loop.time_s
            watch.enter(LEAD_IN_PATH, job.lead_in)
        stats = loop.run_segment(-1, LEAD_IN_PATH, job.lead_in)
    except BaseException as exc:
        exc.segments, exc.cut = [], {"index": job.start, "segment": path, "kind": seg.kind,
                                     "of": len(job.primitives)}
        if seg.shape_tag is not None:
            from rigd.record.shape_results import shape_cut
            exc.cut["shape"] = shape_cut(job.primitives, job.start)
        raise
    finally:
        if undo is not None:
            undo()
    if hooks.on_lead_in is not None:
        hooks.on_lead_in(stats)
    return stats


def run_job(loop, job: Job, hooks: Hooks | None = None, hand_over: bool = False) -> Ending:
    """Arm (unless armed), run the job's segments, end it; returns its Ending, never raises
    for a trip, an abort or a preempt. A bug (any other exception) is a trip too: the motor
    stopped, the ending says "aborted", and `ending.error` keeps the exception for the
    caller to report. A KeyboardInterrupt or SystemExit stops the motor and is re-raised
    with `.ending`."""
    hooks = hooks or Hooks()
    own = loop.s.max_speed_rad_s
    segments: list[dict] = []
    lead_in = None
    # armed already (the daemon's hold), the motor turns: however it ends, it is stopped and
    # confirmed; a refused arm from rest drove nothing, and its ending says so
    driven = loop.armed
    try:
        if job.speed_limit is not None and job.speed_limit < own:
            loop.set_speed_limit(job.speed_limit)
        if not loop.armed:
            loop.start()                      # raises unless the rig confirmed the arm
        driven = True
        loop.new_lateness_window()            # this job's lateness, not since the last arm
        lead_in = _lead_in(loop, job, hooks)
        segments, sp = execute(loop, job.primitives, job.watch, hooks.resume, hooks.on_segment,
                               hooks.on_pause, job.rest, hooks.on_start, job.start)
        if job.end == "hold" and loop.armed:
            if hand_over:                     # the caller holds it until its next job or stop
                return Ending("completed", job.completed, None, segments=segments, holding_rad_s=sp,
                              lead_in=lead_in)
            held = _hold_until_resumed(loop, sp, hooks.resume, hooks.on_hold)
            return conclude(loop, "completed", job.completed, segments=segments, held=held, lead_in=lead_in)
        return conclude(loop, "completed", job.completed, segments=segments, lead_in=lead_in)
    except (RunAborted, Preempted) as exc:
        segments, cut = list(exc.segments), exc.cut      # execute() sets them; start() leaves ()
        if isinstance(exc, Preempted):
            if hooks.on_preempted is not None:
                hooks.on_preempted()
            status, cause = "interrupted", job.interrupted.format(exc)
        else:
            status, cause = "aborted", str(exc)
            if hooks.on_trip is not None and not isinstance(exc, ScheduleAborted):
                hooks.on_trip(cause)      # an abort condition ends the job; it is not a trip
        if not driven:                    # start() stopped it already; nothing was driven
            return Ending(status, cause, None, segments=segments)
        return conclude(loop, status, cause, segments=segments, cut=cut, lead_in=lead_in)
    except Exception as exc:              # a bug or a link fault: stop, say so, never leave the motor turning
        cause = describe_exception(exc)
        if not cause.startswith("link lost"):
            traceback.print_exc()
        if hooks.on_trip is not None:
            hooks.on_trip(cause)
        # execute() tells what finished and what it cut on any exception (a LinkError too)
        ending = conclude(loop, "aborted", f"{job.name}: {cause}", segments=list(getattr(exc, "segments", segments)),
                          cut=getattr(exc, "cut", None), lead_in=lead_in)
        ending.error, exc.ending = exc, ending    # the caller reports it once the motor stopped
        return ending
    except BaseException as exc:          # KeyboardInterrupt, SystemExit: stop, then go on up
        exc.ending = conclude(loop, "aborted", f"{type(exc).__name__}: {exc}",
                              segments=list(getattr(exc, "segments", segments)), cut=getattr(exc, "cut", None),
                              lead_in=lead_in)
        raise
    finally:
        if loop.s.max_speed_rad_s != own:
            loop.set_speed_limit(own)


def run_schedule(schedule, session, settings, loop=None, on_segment=None, resume=None, twin=None,
                 on_pause=None, on_hold=None, from_segment: str | None = None, on_lead_in=None,
                 cameras=None) -> Ending:
    """A whole schedule on a fresh loop (or `loop`) as `rigd run` runs it: run_job, the motor
    stopped at the end (an `end = "hold"` holds until resume() or a preempt first);
    `from_segment`: resumed there (see resumed)."""
    from rigd.control.loop import ControlLoop
    loop = loop or ControlLoop(session, settings)
    job = job_of(schedule, twin, cameras)
    if from_segment is not None:
        job = resumed(job, from_segment)
    return run_job(loop, job, Hooks(on_segment=on_segment, resume=resume, on_pause=on_pause, on_hold=on_hold,
                                    on_lead_in=on_lead_in))
