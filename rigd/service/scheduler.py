"""The daemon's scheduler: one thread owns the control loop; every request becomes a work
item that thread carries out, so nothing races the loop.

- Urgent items (stop, estop, arm, clear_estop) are served between ticks, before any queued
  job. stop and estop also end a running job at its next tick (the job's reply follows the
  stop's own, "preempted: stop") and fail the jobs queued behind it. A stop with no job
  running only disarms: nothing survives it to fail the next job.
- Jobs (set_speed, ramp, settle, hold, mark, run) run one at a time, in arrival order. Two
  clients at once are both served, one after the other; a job that has not started within
  `job_wait_s` (or whose client went away) is cancelled and answers so; it never runs later.
- Motion starts only through the loop thread's one gate: a fresh or plainly stopped service
  arms itself; after a trip (link lost included) or an e-stop nothing moves until an
  explicit arm (and clear_estop).
- Any exception in an item answers ok: false with its cause; the loop thread survives it
  (a lost link is a trip: "link lost ...").

`threaded=False` runs each request to completion on the caller's thread instead (the
client's in-process backend in virtual time): the same table, the same gate.
"""
from __future__ import annotations

import queue
import sys
import threading
import time
import traceback
from collections import deque
from typing import Callable

from pydantic import TypeAdapter, ValidationError

from rigd.control.loop import ControlLoop, LoopSettings, Preempted, RunAborted
from rigd.link import rigd_mavlink as mav
from rigd.schedule.model import ScheduleError, Segment, load_text
from rigd.service import protocol as P
from rigd.schedule.profile import remaining
from rigd.service.engine import Hooks, Job, describe_exception, job_of, resumed, run_job

_SEGMENT = TypeAdapter(Segment)
MOTION_JOBS = ("run", "hold", "ramp", "settle")   # each starts a new recording segment


def enum_name(enum: str, value) -> str | None:
    """RIG_STATE 1 -> "armed" (None -> None)."""
    if value is None:
        return None
    entry = mav.enums.get(enum, {}).get(int(value))
    if entry is None:
        return f"unknown ({value})"
    return entry.name.removeprefix(enum + "_").lower()


def fault_names(bits) -> list[str]:
    if bits is None:
        return []
    return [enum_name("RIG_FAULT", b) for b in mav.enums.get("RIG_FAULT", {})
            if b and b & (b - 1) == 0 and int(bits) & b]


def confirmation(result, what: str) -> dict:
    """A loop Confirmation as reply fields: ok only when the rig confirmed it."""
    out = {"ok": result.confirmed, "confirmed": result.confirmed, "ms": result.ms, "text": result.text}
    if not result.confirmed:
        out["error"] = result.text
    return out


def ending_fields(ending) -> dict:
    """A job's Ending (rigd.service.ending) as reply fields: a stop the rig did not confirm
    makes the reply ok: false, whatever the job did before it."""
    out = {**ending.fields(), "ended": ending.ended, "stopped": ending.motor}
    out.pop("exit_code")                  # a process's: the client that asked decides its own
    if ending.stop_confirmed is False:
        out["ok"] = False
        out["error"] = ending.ended
    return out


class Work:
    """One request on its way through the loop thread."""

    def __init__(self, req):
        self.req = req
        self.state = "queued"            # queued -> running -> done | cancelled
        self.reply: dict | None = None
        self.done = threading.Event()
        self.prepared = None             # a run's schedule, parsed and checked off the loop thread
        self.progress: queue.Queue | None = None   # progress events for the client, if it asked

    def emit(self, event: dict) -> None:
        """A progress event from the loop thread: queued for the client's thread (never blocks)."""
        q = self.progress                # once: the client's thread may drop it meanwhile
        if q is not None:
            q.put(event)

    def finish(self, reply: dict) -> None:
        if self.state != "cancelled":
            self.reply, self.state = reply, "done"
        self.done.set()


class RigService:
    job_wait_s = 120.0               # a job not started by then is cancelled (never run later)
    urgent_wait_s = 10.0             # stop/estop/arm: the loop confirms or gives up well before

    def __init__(self, session, settings: LoopSettings, recorded=None, threaded: bool = True,
                 on_sample: Callable | None = None, twin_preset: str | None = None, latch=None):
        self.session = session
        self.recorded = recorded          # a RecordedRun: run folder, Rerun stream, twin
        self.twin_preset = twin_preset    # the twin's preset name for status (else found from its config)
        self.threaded = threaded
        self._user_on_sample = on_sample
        self.max_speed_rad_s = settings.max_speed_rad_s   # the daemon's own, whatever a job lowers
        self.loop = ControlLoop(session, settings, on_sample=self._on_sample,
                                on_event=recorded.on_event if recorded else None)
        # a late host: in the journal at once, and in status
        self.loop.on_warning = lambda text: print(f"rigd serve: warning: {text}", file=sys.stderr, flush=True)
        if recorded is not None and recorded.twin is not None:
            self.loop.load_torque = recorded.twin.load_torque
        if recorded is not None and threaded:
            # a daemon runs for days: segmented recordings under a disk budget (recorded.py)
            recorded.enable_rotation(link=session.link, clock=session.clock)
        self._subscribers: list[queue.Queue] = []
        self._lock = threading.Lock()
        self._urgent: deque[Work] = deque()
        self._jobs: deque[Work] = deque()
        self.current: Work | None = None
        self.hold_speed = 0.0             # what the loop holds between jobs while armed
        self.last_trip: str | None = None
        self.latch = latch                # a HostEstopLatch: the e-stop outlives this process
        self.estopped = latch is not None and latch.latched
        self._stop = threading.Event()
        self._n = 0                       # segments run, for their index in replies
        self._frames = 0
        self._last_rx = time.monotonic()
        self._connected = True
        self.link_losses = 0
        self.link_lost_at: float | None = None    # wall clock of the last loss, for status
        self.link_back_at: float | None = None
        # the MCU's safety limits, pushed again (disarmed) whenever the link comes back or the
        # MCU resets: its own trips must be ours before anyone arms (real time only)
        self.limits_pushed_at: float | None = None
        self._limits_due = session.realtime
        self._limits_tried = -1e9
        self._last_tel_us: int | None = None
        self._limits_error: str | None = None
        self._limits_backoff = 0.5
        self.paused: str | None = None    # what a schedule waiting at a pause says, for status
        self.job_progress: dict | None = None     # the running job's segment (loop thread writes)
        self._job_t0 = 0.0
        self._resume = threading.Event()
        self.holding_after: str | None = None     # which job left the motor held, for status
        self.ending = None                # how the service ended (run() returned): rigd.service.ending
        self._frames_at_estop = 0                 # link frames when the e-stop was last confirmed
        self.stop_reason: str | None = None       # what shut it down (shutdown())
        self.stop_signum: int | None = None       # the signal, when it was cut short (SIGHUP)

    # ---------------------------------------------------------------- any thread
    def handle(self, obj, alive: Callable[[], bool] | None = None, on_progress: Callable | None = None) -> dict:
        """One decoded request -> its reply. Never raises. `on_progress(event)`: a run that
        asks for progress hears each segment start and end (and a pause) on this thread."""
        try:
            req = P.parse(obj)
            if req.cmd == "status":
                return self.status()
            if req.cmd == "resume":
                return self.resume()
            if req.cmd == "telemetry":
                return P.error("telemetry streams lines: use telemetry() (the socket does)")
            return self.request(req, alive, on_progress)
        except P.BadRequest as exc:
            return P.error(str(exc))
        except Exception as exc:                      # a bug must not lose the reply
            traceback.print_exc()
            return P.error(f"internal error: {describe_exception(exc)}")

    def request(self, req, alive: Callable[[], bool] | None = None, on_progress: Callable | None = None) -> dict:
        work = Work(req)
        if req.cmd == "run" and req.progress and on_progress is not None:
            work.progress = queue.Queue()
        if req.cmd == "run":
            # parsing and expanding a big schedule takes seconds: on the caller's thread, so
            # the loop holds its speed meanwhile; a bad one is answered without queueing
            try:
                work.prepared = self._prepare_run(req)
            except P.BadRequest as exc:
                return P.error(str(exc))
        if not self.threaded:
            if req.cmd in P.JOBS:
                self.current = work                    # for its progress, as on the loop thread
            self._execute(work)
            self._relay(work, on_progress)
            return work.reply
        urgent = req.cmd in P.URGENT
        if req.cmd in P.PREEMPTING:                   # on the host side at once, whatever follows
            self.hold_speed = 0.0
            if req.cmd == "estop":
                self._latch("e-stop requested")
        with self._lock:
            if urgent:
                self._urgent.append(work)
                if req.cmd in P.PREEMPTING:
                    if self.current is not None:
                        self.loop.preempt = req.cmd       # the running job ends at its next tick
                    while self._jobs:
                        j = self._jobs.popleft()
                        j.state = "cancelled"
                        j.reply = P.error(f"preempted: {req.cmd} (cancelled before it started)")
                        j.done.set()
            else:
                self._jobs.append(work)
        wait_s = self.urgent_wait_s if urgent else self.job_wait_s
        deadline = time.monotonic() + wait_s
        while not work.done.wait(0.05):
            if work.state != "queued":
                self._relay(work, on_progress)
                continue                               # running: its reply will come
            gone = alive is not None and not alive()
            if (gone or time.monotonic() >= deadline) and req.cmd in P.PREEMPTING:
                # a stop is never cancelled: it stays queued and runs at the loop's next chance
                return P.error(f"{req.cmd}: the control loop has not answered in {wait_s:g} s; the "
                               f"{req.cmd} stays queued and runs as soon as it can. If the motor "
                               "still turns, cut power", confirmed=False)
            if gone or time.monotonic() >= deadline:
                with self._lock:
                    if work.state == "queued":
                        work.state = "cancelled"
                        for q in (self._urgent, self._jobs):
                            if work in q:
                                q.remove(work)
                        busy = self.current.req.cmd if self.current else None
                        work.reply = P.error(
                            f"{req.cmd}: {'the client went away' if gone else f'timed out after {wait_s:g} s'} "
                            f"waiting for the control loop{f' (busy with {busy})' if busy else ''}; "
                            "cancelled: nothing ran")
                        work.done.set()
        self._relay(work, on_progress)                 # what came before the reply, in order
        return work.reply

    @staticmethod
    def _relay(work: Work, on_progress) -> None:
        while work.progress is not None:
            try:
                event = work.progress.get_nowait()
            except queue.Empty:
                return
            try:
                on_progress(event)
            except Exception:                          # the client went away: its job goes on
                work.progress = None
    def resume(self) -> dict:
        """Resume a schedule waiting at a pause (any thread; answered at once)."""
        paused = self.paused
        if paused is None:
            job = self.current.req.cmd if self.current else None
            return P.error("resume: nothing is paused" + (f" (the running job is {job})" if job else " (no job is running)"))
        self._resume.set()
        return {"ok": True, "text": f"resumed: {paused}"}

    def _resumed(self) -> bool:
        if self._resume.is_set():
            self.paused = None
            return True
        return False

    def _on_pause(self, what: str, work: Work | None = None) -> None:
        self._resume.clear()
        self.paused = what
        print(f"rigd serve: {what}: waiting for `rigd resume`", file=sys.stderr, flush=True)
        if work is not None:
            work.emit({"event": "pause", "text": what})

    def telemetry(self, count: int):
        """Yield `count` samples (dicts: t, setpoint_rad_s, speed_rad_s, duty, armed), one per
        control tick. In-process (virtual time) the loop ticks for them: it holds the
        current setpoint while armed, or idles."""
        if not self.threaded:
            got: list[dict] = []
            q = self.subscribe()
            try:
                while len(got) < count:
                    self._tick_between_jobs()
                    while not q.empty() and len(got) < count:
                        got.append(q.get())
            finally:
                self.unsubscribe(q)
            yield from got
            return
        q = self.subscribe()
        try:
            sent = 0
            while sent < count and not self._stop.is_set():
                try:
                    yield q.get(timeout=1.0)
                    sent += 1
                except queue.Empty:
                    continue
        finally:
            self.unsubscribe(q)

    def subscribe(self) -> queue.Queue:
        q: queue.Queue = queue.Queue()
        with self._lock:
            self._subscribers.append(q)
        return q

    def unsubscribe(self, q) -> None:
        with self._lock:
            if q in self._subscribers:
                self._subscribers.remove(q)

    def status(self) -> dict:
        loop = self.loop
        tel = loop.link.telemetry
        health = loop.health()
        state = enum_name("RIG_STATE", tel.state) if tel else None
        faults = fault_names(tel.faults) if tel else []
        connected = health["connected"]
        tripped = self.last_trip or health["tripped"]
        current = self.current
        with self._lock:
            queued = len(self._jobs)
        since = loop.state_age_s()
        return {"ok": True, "armed": loop.armed, "estop": self.estopped, "tripped": tripped,
                # how old the loop's view of the rig is (armed, tripped): long only when the host
                # was held up, and then the rig may have stopped on its own meanwhile
                "state_age_s": round(since, 3) if since is not None else None,
                "last_trip": tripped, "ready": not (tripped or self.estopped),
                # disarmed, nothing is commanded and the duty is the rig's (0 once stopped); the
                # speed figures are the last estimate while armed (the loop estimates only then)
                "setpoint_rad_s": loop.setpoint if loop.armed else 0.0, "speed_rad_s": loop.est.omega,
                "measured_rad_s": loop.est.measured,
                "duty": loop.reg.duty if loop.armed or tel is None else tel.duty / 65535,
                "speed_is_stale": not loop.armed,
                "true_speed_rad_s": self.session.true_speed(),
                "stop_confirmed": loop.stop_confirmed, "last_stop": loop.last_stop.text if loop.last_stop else None,
                "storage_fault": self._storage_fault(),
                # the host's own lateness since the last arm, and the scheduling it got
                "tick_lateness": loop.lateness.summary() if self.session.realtime else None,
                "priority": {"loop": self.session.priority, "reader": loop.link.reader_priority},
                "last_warning": loop.last_warning[1] if loop.last_warning else None,
                "time_s": loop.time_s, "job": current.req.cmd if current else None, "queued": queued,
                "progress": self.progress_status() if current is not None else None,
                # where this session records (`rigd run --resume NAME` looks for runs beside it)
                "run_folder": str(self.recorded.folder.path) if self.recorded is not None else None,
                "paused": self.paused,
                "holding_rad_s": self.hold_speed if loop.armed and current is None else None,
                "holding": (f"holding {self.hold_speed:g} rad/s after {self.holding_after} (end = hold): "
                            "until the next job or stop") if loop.armed and current is None and self.holding_after
                else None,
                "rig_state": state, "faults": faults, "connected": bool(connected),
                "link_losses": self.link_losses, "link_lost_at": self.link_lost_at,
                "link_back_at": self.link_back_at, "twin": self.twin_status(),
                "limits_pushed": not self._limits_due, "limits_pushed_at": self.limits_pushed_at,
                # unplugged, the last window's rate is not the link's now (the page said 100 Hz)
                "link": {**loop.link.summary(), "connected": bool(connected),
                         **({} if connected else {"telemetry_hz": 0.0})}}

    def twin_status(self) -> dict | None:
        """The lockstep twin for `status`: its preset, the latest tip radius and verticality
        (None until it has observed), its lag behind the rig and how often it restarted; None
        when the daemon runs no twin (--no-record, --twin-preset none)."""
        twin = self.recorded.twin if self.recorded is not None else None
        if twin is None:
            return None
        try:
            obs, lag = twin.latest, twin.lag_s
            return {"preset": self._twin_preset_name(twin),
                    "tip_radius_m": float(obs.tip_radius_m) if obs is not None else None,
                    "verticality_m": float(obs.verticality_m) if obs is not None else None,
                    "lag_s": float(lag) if lag is not None else None,
                    "resets": int(twin.resets)}
        except Exception as exc:                   # status must answer whatever the twin does
            return {"error": describe_exception(exc)}

    def _twin_preset_name(self, twin) -> str:
        """The preset given to the service, else the preset whose config the twin runs, else
        "custom" (a --twin-config file or overrides); looked up once."""
        if self.twin_preset is None:
            try:
                from rigd.twin.reference import preset_of
                self.twin_preset = (preset_of(twin.cfg) if twin.cfg is not None else None) or "custom"
            except Exception:
                self.twin_preset = "custom"
        return self.twin_preset

    def shutdown(self, why: str = "the daemon is shutting down", signum: int | None = None) -> None:
        """Stop serving: a running job ends at its next tick and the motor is stopped
        (confirmed); called again (a second signal), that stop becomes an e-stop. Safe from a
        signal handler on the loop thread itself: no lock. The preempt is set whatever runs
        now, and a job never starts once stopping (_next), so no job outlives the signal."""
        if self._stop.is_set():
            self.loop.escalate = True
        self._stop.set()
        self.stop_reason, self.stop_signum = why, signum   # a signum: cut short ("interrupted")
        self.hold_speed = 0.0
        self.loop.preempt = why

    # ---------------------------------------------------------------- loop thread
    def _latch(self, cause: str) -> str | None:
        self.estopped = True
        return self.latch.set(cause) if self.latch is not None else None

    def reassert_estop(self) -> None:
        """A latch found on disk (a restart, an MCU reset): the rig is e-stopped again before
        anything else, whatever it says of itself."""
        if self.latch is None or not self.latch.latched:
            return
        words = self.latch.describe()
        try:
            conf = self.loop.estop(f"{words}: re-asserted on the rig")
        except Exception as exc:                    # the rig is not there yet: idle retries it
            conf = None
            print(f"rigd serve: {words}: re-asserting it failed ({describe_exception(exc)})", file=sys.stderr)
        if conf is not None:
            print(f"rigd serve: {words}: re-asserted on the rig: {conf.text}", file=sys.stderr, flush=True)

    def run(self) -> None:
        """The loop thread: serve work, else hold the setpoint (armed) or idle."""
        self.reassert_estop()
        while not self._stop.is_set():
            work = self._next()
            if work is not None:
                self._execute(work)
            else:
                self._tick_between_jobs()
        self.ending = self._final_ending()
        with self._lock:
            pending = list(self._urgent) + list(self._jobs)
            self._urgent.clear()
            self._jobs.clear()
        for w in pending:
            w.finish(P.error(f"{w.req.cmd}: the daemon is shutting down; nothing ran"))

    def _final_ending(self):
        """How the service ended: a stop sent now and confirmed by the rig (the last job's may
        be hours old), an e-stop (latched on disk) if a second signal asked for one."""
        from rigd.service.ending import Ending
        why = self.stop_reason or "the loop ended"
        cause = f"service stopped ({why})" + (f" after a trip: {self.last_trip}" if self.last_trip else "")
        if self.loop.escalate:
            self._latch("e-stop by a second signal to the daemon")
            conf = self.loop.estop(f"{cause}: e-stop (a second signal)")
            cause += "; e-stop by a second signal"
        else:
            conf = self.loop.stop(cause)
        signum = self.stop_signum
        status = "aborted" if self.last_trip else "interrupted" if signum else "completed"
        return Ending(status, cause, conf, signum=signum)

    def escalate_after_close(self) -> bool:
        """A second signal while the daemon closed its recording: the e-stop it asks for;
        True when one was sent (the ending changed)."""
        if not (self.loop.escalate and self.ending is not None
                and not (self.ending.stop is not None and self.ending.stop.is_estop)):
            return False
        self._latch("e-stop by a second signal to the daemon")
        self.ending.stop = self.loop.estop("e-stop (a second signal, while closing)")
        self.ending.cause += "; e-stop by a second signal"
        return True

    def _next(self) -> Work | None:
        with self._lock:
            q = self._urgent or self._jobs
            if not q:
                return None
            if self._stop.is_set() and q is self._jobs:
                return None                        # shutting down: run() answers the queued jobs
            work = q.popleft()
            work.state = "running"
            if work.req.cmd in P.JOBS:
                if not self._stop.is_set():        # a signal since the check above still counts
                    self.loop.preempt = None       # only a stop that comes after this counts
                self.current = work
        if work.req.cmd in MOTION_JOBS and self.recorded is not None:
            self.recorded.new_segment(work.req.cmd)   # a recording segment per job (recorded.py)
        return work

    def _tick_between_jobs(self) -> None:
        loop = self.loop
        try:
            if loop.armed:
                loop.tick(self.hold_speed)
            else:
                loop.idle()
                self._publish_idle()
                self._keep_estop()
                self._push_limits_when_due()
        except RunAborted as exc:
            self._trip(str(exc))
        except Exception as exc:                    # never die silently with the motor running
            self._trip(describe_exception(exc))
        if self.recorded is not None and not loop.armed:
            self.recorded.maybe_rotate()            # hourly between jobs (armed: on_sample does)
        self._watch_link()

    def _push_limits_when_due(self) -> None:
        """Disarmed, after the link came back or the MCU reset: push the limits (tried every
        0.5 s until the rig takes them all); status says when they were last taken."""
        now = time.monotonic()
        if not self._limits_due or not self._connected or now - self._limits_tried < self._limits_backoff:
            return
        self._limits_tried = now
        try:
            self.loop.push_limits()
        except RunAborted as exc:
            if str(exc) != self._limits_error:       # once per cause, not every try
                self._limits_error = str(exc)
                self.loop.event(f"limits not pushed yet: {exc}")
            # a rig that does not answer parameters: back off (to 30 s), the loop has other work
            self._limits_backoff = min(2 * self._limits_backoff, 30.0)
            return
        self._limits_error = None
        self._limits_backoff = 0.5
        self._limits_due = False
        self.limits_pushed_at = time.time()
        self.loop.event("the rig's safety limits pushed and read back (disarmed)")

    def _keep_estop(self) -> None:
        """Latched on the host, the rig must be in e-stop too: one that reports otherwise (its
        MCU reset, the port was reopened) is e-stopped again; an e-stop it has not confirmed
        is retried by the loop's idle ticks instead."""
        tel, frames = self.loop.link.telemetry, self.loop.link.stats.frames
        if not self.estopped or not self.loop.stop_confirmed:
            self._frames_at_estop = frames
            return
        # two frames after the confirmation (its ack may come before the telemetry shows it)
        if (tel is not None and tel.state != mav.RIG_STATE_ESTOP and frames > self._frames_at_estop + 2
                and self.loop.link.connected):
            conf = self.loop.estop("the rig no longer reports the host's latched e-stop: re-asserted")
            print(f"rigd serve: the rig no longer reported the latched e-stop: re-asserted: {conf.text}",
                  file=sys.stderr, flush=True)
            self._frames_at_estop = self.loop.link.stats.frames

    def _watch_link(self) -> None:
        """Link up/down from frames arriving (wall clock), for status and the record."""
        frames, now = self.loop.link.stats.frames, time.monotonic()
        if frames != self._frames:
            self._frames, self._last_rx = frames, now
            if not self._connected:
                self._connected = True
                self.link_back_at = time.time()
                self._limits_due = self.session.realtime
                self.loop.event("link back")
            tel = self.loop.link.telemetry
            if tel is not None:
                if self._last_tel_us is not None and tel.time_us < self._last_tel_us:
                    self._limits_due = self.session.realtime    # its clock went back: it reset
                    self.loop.event("the MCU reset (its clock went back): its limits are pushed again")
                self._last_tel_us = tel.time_us
        elif self._connected and now - self._last_rx > self.loop.s.link_loss_s and self.threaded:
            self._connected = False
            self.link_losses += 1
            self.link_lost_at = time.time()
            self.loop.event("link lost")

    def _execute(self, work: Work) -> None:
        cmd = work.req.cmd
        try:
            handler = getattr(self, "_do_" + cmd)
            reply = handler(work.req) if work.prepared is None else handler(work.req, work.prepared)
        except P.BadRequest as exc:                 # a bad value: refused, nothing moved, no trip
            reply = P.error(str(exc))
        except Exception as exc:                    # every reply is sent
            traceback.print_exc()
            cause = describe_exception(exc)
            if cmd in P.JOBS or cmd == "arm":
                self._trip(cause)
            reply = P.error(f"{cmd}: {cause}")
        finally:
            if work is self.current:
                self.current = None
                self.loop.preempt = None
        if cmd in P.JOBS and self.recorded is not None:
            try:                                    # the run folder says how each job ended
                self.recorded.job_ended(cmd, reply)
            except Exception:                       # ... but the reply is sent whatever it does
                traceback.print_exc()
        work.finish(reply)

    # -- urgent
    def _do_stop(self, req) -> dict:
        self.hold_speed = 0.0
        self.loop.preempt = None
        return confirmation(self.loop.stop("stop requested"), "stop")

    def _do_estop(self, req) -> dict:
        self.hold_speed = 0.0
        self.loop.preempt = None
        unkept = self._latch("e-stop requested")   # on the host whatever the rig says, on disk
        try:
            result = self.loop.estop()
        except Exception as exc:
            return P.error(f"e-stop NOT confirmed: {describe_exception(exc)}; cut power", confirmed=False,
                           text=f"e-stop NOT confirmed: {describe_exception(exc)}; cut power")
        self._frames_at_estop = self.loop.link.stats.frames   # what the rig says from now on counts
        out = confirmation(result, "e-stop")
        if unkept:
            out["text"] += f" ({unkept})"
        return out

    def _do_clear_estop(self, req) -> dict:
        if not self.estopped:                       # nothing to clear: the motor is left as it is
            return {"ok": True, "confirmed": None, "text": "no e-stop latched: nothing to clear"}
        out = confirmation(self.loop.clear_estop(), "clear_estop")
        if out["ok"]:
            unremoved = self.latch.clear() if self.latch is not None else None
            if unremoved:                           # still latched: the next start would re-assert it
                return P.error(f"clear_estop: {unremoved}", confirmed=True, text=f"clear_estop: {unremoved}")
            self.estopped = False
            self.last_trip = self.last_trip or "e-stop cleared"   # nothing moves until arm
            out["text"] = out["text"] + "; now `rigd arm` (arm)"
        return out

    def _storage_fault(self) -> str | None:
        return self.recorded.storage_fault() if self.recorded is not None else None

    def _do_arm(self, req) -> dict:
        fault = self._storage_fault()
        if fault:
            return P.error(f"arm: {fault}: refused (nothing could be recorded)", confirmed=False,
                           text=f"arm refused: {fault}")
        if self.estopped:
            return P.error("arm: e-stop latched: `rigd clear-estop` (clear_estop) first", confirmed=False,
                           text="arm refused: e-stop latched (`rigd clear-estop` first)")
        if self.loop.armed and not self.last_trip:
            return {"ok": True, "confirmed": True, "text": "already armed"}
        try:
            self.loop.start()                       # raises unless the rig confirmed the arm
        except RunAborted as exc:
            return P.error(f"arm: {exc}", confirmed=False, text=f"arm refused: {exc}")
        self.last_trip = None
        self.hold_speed = 0.0
        return {"ok": True, "confirmed": True, "text": "armed (confirmed by the rig)"}

    # -- jobs
    def _ready(self, cmd: str) -> dict | None:
        """The one gate for motion: None when it may start (arming a fresh or plainly stopped
        service), else the refusal."""
        if self.estopped:
            return P.error(f"{cmd}: e-stop latched: `rigd clear-estop` (clear_estop), then `rigd arm` (arm)")
        fault = self._storage_fault()
        if fault:                                   # the job would trip at its first tick
            return P.error(f"{cmd}: {fault}: the run cannot be recorded; free the disk and restart the daemon")
        if not self.loop.armed and not self.loop.stop_confirmed:
            self.last_trip = self.last_trip or f"the last stop was NOT confirmed by the rig ({self.loop.last_stop.text})"
        tel = self.loop.link.telemetry
        if (not self.loop.armed and self.loop.last_stop is not None and tel is not None
                and tel.state == mav.RIG_STATE_FAILSAFE):
            # this daemon drove the motor and the rig stopped it on its own: a trip (a failsafe
            # found by a fresh daemon, after a kill -9, is the old one's: its first job re-arms)
            self.last_trip = self.last_trip or "the rig's own failsafe latched (its command watchdog)"
        if self.last_trip:
            return P.error(f"{cmd}: tripped ({self.last_trip}): re-arm with `rigd arm` (arm)")
        if not self.loop.armed:
            try:
                self.loop.start()
            except RunAborted as exc:
                return P.error(f"{cmd}: could not arm: {exc}")
            except Preempted as exc:                # a stop while the limits were pushed
                self._serve_urgent()
                self.loop.preempt = None            # it ended this job; the next starts afresh
                return P.error(f"{cmd}: preempted by {exc} before it started; the motor was not driven "
                               "by this job", status="interrupted", stop_confirmed=None)
        return None

    def _do_set_speed(self, req) -> dict:
        P.check_speed("set_speed", "rad_s", req.rad_s, self.loop.s.max_speed_rad_s)
        refused = self._ready("set_speed")
        if refused:
            return refused
        self.hold_speed = req.rad_s
        return {"ok": True, "setpoint_rad_s": req.rad_s}

    def _do_mark(self, req) -> dict:
        self.loop.event(f"mark: {req.text}")
        return {"ok": True}

    def _segment_job(self, req) -> dict:
        fields = req.model_dump(exclude={"cmd", "end"})
        for f in ("speed_rad_s", "to_rad_s"):
            if f in fields:
                P.check_speed(req.cmd, f, fields[f], self.loop.s.max_speed_rad_s)
        try:
            seg = _SEGMENT.validate_python({"kind": req.cmd, **fields})
        except ValidationError as exc:
            raise P.BadRequest(P.describe(req.cmd, exc)) from None
        self._n += 1
        return self._run_job(req.cmd, Job(f"the {req.cmd} job", [(str(self._n), seg)], req.end))

    _do_hold = _do_ramp = _do_settle = _segment_job

    def _prepare_run(self, req) -> tuple[str, Job]:
        """A run request as (its schedule's name, its Job: parsed, expanded, checked), or
        BadRequest in one line. Any thread: it reads the loop's settings, changes nothing."""
        try:
            schedule = load_text(req.schedule, "run: schedule")
        except ScheduleError as exc:
            raise P.BadRequest("; ".join(str(exc).splitlines())) from None
        job = self.prepare_schedule(schedule, "run: schedule")
        if req.from_segment is not None:
            try:
                job = resumed(job, req.from_segment)
            except ValueError as exc:
                raise P.BadRequest(f"run: from_segment {req.from_segment}: {exc}") from None
        return schedule.name, job

    def prepare_schedule(self, schedule, source: str) -> Job:
        """A parsed schedule as this daemon would run it: its shapes resolved in place, every
        rule a run is refused by checked (`source` naming it in the one-line BadRequest), the
        Job built, nothing queued. The run's own checks, and the web page's dry run. Any thread."""
        # the daemon's own limit, not the loop's now (a running job may have lowered it)
        own = self.max_speed_rad_s
        limit = min(own, schedule.max_speed_rad_s)
        refused = schedule.speed_refusal(source, own)     # named as the file wrote it
        if refused:
            raise P.BadRequest(refused)
        twin = self.recorded.twin if self.recorded is not None else None
        try:
            self.resolve_shapes(schedule, source)
        except ScheduleError as exc:
            raise P.BadRequest(str(exc)) from None
        primitives = schedule.primitives()
        for path, seg in primitives:
            for f in ("speed_rad_s", "to_rad_s", "h0", "h1"):
                v = getattr(seg, f, None)
                if v is not None:
                    P.check_speed("run", f"segment {path} ({seg.kind}): {f}", v, limit)
        if schedule.has_pause() and not self.threaded:
            path = next(p for p, s in primitives if s.kind == "pause")
            raise P.BadRequest(f"{source}: segment {path} (pause): the in-process rig runs a job on the "
                               "caller's thread, so nothing could resume it; use `rigd serve` and `rigd resume`")
        where = schedule.needs_twin()
        if where and twin is None:
            raise P.BadRequest(f"{source}: {where}: tip radius and verticality come from the lockstep "
                               "twin, and this daemon runs none (rigd serve --twin-preset PRESET, with a "
                               "recording)")
        job = job_of(schedule, twin, self.recorded.cameras if self.recorded is not None else None,
                     rest=remaining(primitives))
        job.fingerprint = schedule.fingerprint()   # for the run folder: what a resume compares
        return job

    def resolve_shapes(self, schedule, source: str) -> None:
        """A schedule's shape segments planned on this daemon's own twin, within its limit and
        the schedule's (rigd.schedule.shape); ScheduleError in one line where one cannot be held."""
        if not schedule.shapes():
            return
        from rigd.schedule.shape import resolve
        twin = self.recorded.twin if self.recorded is not None else None
        try:
            resolve(schedule, twin.cfg if twin is not None else None,
                    min(self.max_speed_rad_s, schedule.max_speed_rad_s),
                    self._twin_preset_name(twin) if twin is not None else None, source,
                    cameras=self.recorded is not None and self.recorded.cameras is not None)
        except ScheduleError as exc:
            raise ScheduleError(str(exc).replace("--twin-preset PRESET", "rigd serve --twin-preset PRESET, "
                                                 "with a recording")) from None

    def _do_run(self, req, prepared=None) -> dict:
        name, job = prepared or self._prepare_run(req)
        try:
            return self._run_job(name, job)
        finally:
            self.paused = None

    def _run_job(self, label: str, job: Job) -> dict:
        """A job through the one engine (rigd.service.engine), from this daemon's gate; its
        reply from its Ending. An `end = "hold"` job hands the motor over to the loop's hold
        between jobs, until the next job or stop."""
        if (self.loop.armed and job.speed_limit is not None
                and max(self.hold_speed, self.loop.setpoint) > job.speed_limit):
            # lowering the limits under a faster hold would trip the rig's own overspeed
            return P.error(f"{label}: the motor holds {max(self.hold_speed, self.loop.setpoint):g} rad/s, above "
                           f"this schedule's max_speed_rad_s {job.speed_limit:g}: `rigd stop` first (or a "
                           "job that slows it)")
        refused = self._ready(label)
        if refused:
            return refused
        self.holding_after = None
        job.interrupted = "preempted: {}"         # another client's stop or e-stop, or shutdown
        job.completed = f"{job.name} completed (end = {job.end})"
        work = self.current
        hooks = Hooks(on_start=lambda cut, ahead: self._segment_started(work, job, cut, ahead),
                      on_segment=lambda stats: self._segment_ended(work, stats),
                      on_pause=lambda what: self._on_pause(what, work), resume=self._resumed,
                      on_preempted=self._serve_urgent, on_trip=self._trip,
                      on_lead_in=lambda stats: work is not None and work.emit({"event": "lead_in", "stats": stats}))
        self._job_t0 = self.loop.time_s
        try:
            ending = run_job(self.loop, job, hooks, hand_over=True)
        finally:
            self.job_progress = None
        reply = {**ending_fields(ending), "segments": ending.segments, "end": job.end}
        if job.fingerprint is not None:            # a schedule: what `rigd run --resume` checks
            reply["schedule"] = {"name": label, "sha256": job.fingerprint, "from_index": job.start}
        if ending.status != "completed":
            self.hold_speed = 0.0
            error = ending.cause if ending.status == "interrupted" else ending.ended
            return P.error(error, **reply)
        if ending.holding_rad_s is not None:       # end = hold: the motor stays with the daemon
            self.hold_speed, self.holding_after = ending.holding_rad_s, job.name
            return {"ok": True, **reply, "holding_rad_s": ending.holding_rad_s,
                    "text": f"{job.name} completed; holding {ending.holding_rad_s:g} rad/s until the next "
                            "job or stop (end = hold)"}
        self.hold_speed = 0.0
        return {"ok": True, **reply, "holding_rad_s": None, "text": ending.ended}

    def _serve_urgent(self) -> None:
        while True:
            with self._lock:
                if not self._urgent:
                    return
                work = self._urgent.popleft()
                work.state = "running"
            self._execute(work)

    # -- trips
    def _trip(self, cause: str) -> None:
        first = cause != self.last_trip
        self.last_trip = cause
        if cause.startswith("link lost") and self._connected:
            self._connected = False                 # "link back" once frames flow again
            self._frames, self._last_rx = self.loop.link.stats.frames, time.monotonic()
            self.link_losses += 1
            self.link_lost_at = time.time()
        self.hold_speed = 0.0
        self._stop_motor(f"trip: {cause}")
        if first:
            self.loop.event(f"trip: {cause}")
            print(f"rigd serve: trip at {self.loop.time_s:.3f} s: {cause}", file=sys.stderr, flush=True)

    def _stop_motor(self, cause: str):
        """Stop (confirmed) if armed; else the latest stop's confirmation (the job's ending
        retries one the rig did not confirm: ControlLoop.finish)."""
        try:
            return self.loop.stop(cause) if self.loop.armed else self.loop.last_stop
        except Exception:                          # the firmware's watchdog covers a dead link
            self.loop.armed = False
            return None

    # -- progress
    def _segment_started(self, work: Work | None, job: Job, cut: dict, ahead) -> None:
        """Loop thread: where the job is, for status and the client that asked."""
        self.job_progress = {"job": job.name, **cut, "started_s": self.loop.time_s, "ahead_s": ahead}
        if work is not None:
            work.emit({"event": "start", **cut, "remaining_s": ahead,
                       "elapsed_s": round(self.loop.time_s - self._job_t0, 3)})

    def _segment_ended(self, work: Work | None, stats: dict) -> None:
        if self.recorded is not None:             # a hold's camera measurement into its statistics
            self.recorded.camera_hold(stats, self.loop.time_s)
        if work is not None:
            work.emit({"event": "segment", "stats": stats})

    def progress_status(self) -> dict | None:
        """The running job's segment, its elapsed and remaining (nominal) time; any thread."""
        p, now = self.job_progress, self.loop.time_s
        if p is None:
            return None
        in_seg = max(now - p["started_s"], 0.0)
        ahead = p["ahead_s"] if isinstance(p["ahead_s"], list) else [p["ahead_s"]] * 2
        if p["kind"] == "pause":                 # waits for a person: counts nothing
            in_seg = 0.0
        left = [round(max(a - in_seg, 0.0), 3) for a in ahead]
        return {"job": p["job"], "segment": p["segment"], "kind": p["kind"], "index": p["index"], "of": p["of"],
                "segment_elapsed_s": round(in_seg, 3), "elapsed_s": round(now - self._job_t0, 3),
                "remaining_s": left[0] if left[0] == left[1] else left}

    def _on_sample(self, sample) -> None:
        if self.recorded is not None:
            self.recorded.on_sample(sample)
        if self._user_on_sample is not None:
            self._user_on_sample(sample)
        if self._subscribers:
            self._fan_out({"t": sample.t, "setpoint_rad_s": sample.setpoint, "speed_rad_s": sample.estimate,
                           "duty": sample.duty, "armed": True})

    def _publish_idle(self) -> None:
        if self._subscribers:
            tel = self.loop.link.telemetry
            self._fan_out({"t": tel.time_us / 1e6 if tel else None, "setpoint_rad_s": 0.0,
                           "speed_rad_s": self.loop.est.omega, "duty": 0.0, "armed": False,
                           "speed_is_stale": True})        # disarmed: the last estimate, not now

    def _fan_out(self, row: dict) -> None:
        with self._lock:
            subs = list(self._subscribers)
        for q in subs:
            if q.qsize() < 1000:                 # a slow subscriber loses samples, never the loop
                q.put(row)


__all__ = ["RigService", "Work", "confirmation", "enum_name", "fault_names", "describe_exception"]
