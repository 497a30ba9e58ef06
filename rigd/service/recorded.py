"""A run with its record and its twin: the run folder, the Rerun stream, and the MuJoCo
twin in lockstep, all hanging off the control loop's sample stream.

Segments and the disk budget (the daemon turns them on with `enable_rotation`; `rigd run`
writes one run.rrd + link.tlog): a new segment starts at each motion job (when the live one
is at least `MIN_SEGMENT_S` old), and otherwise whenever the live one is `segment_s` old
(an hour) or holds more than an eighth of the budget. After each rotation the oldest
archived segments are removed, whole (.rrd and .tlog together), until the folder's
recordings fit `budget_mb`; the live segment is never removed. run.json lists the segments
kept, how many were removed, and the policy.

Storage faults (rigd.record.storage) of any of the run's files, from any thread (the
recording's, the link's .tlog, run.json, rotation), are latched in the run folder's `faults`;
`on_sample` raises the first as a RunAborted at the next control tick, so the loop stops the
motor on it. Nothing here raises an OSError, and close() never raises.
"""
from __future__ import annotations

import re
import sys
import time

from rigd.control.loop import RunAborted
from rigd.link.tlog import writer_at
from rigd.record.hold_curves import HoldCurves
from rigd.record.run_folder import RunFolder, enforce_budget, recordings_bytes, segment_paths
from rigd.record.run_recording import SERVE_MEMORY_LIMIT, RunRecording
from rigd.record.storage import describe
from rigd.schedule.events import TRIP, job_text

MIN_FREE_BYTES = 64 * 2 ** 20        # below this the recording cannot be trusted to land
DEFAULT_BUDGET_MB = 4096             # the daemon's recordings: about a day with the 5-link twin
SEGMENT_S = 3600.0
MIN_SEGMENT_S = 60.0                 # a burst of short jobs shares a segment


class RecordedRun:
    def __init__(self, folder: RunFolder, twin=None, serve_port: int | None = None, link_summary=None,
                 serve_memory_limit: str = SERVE_MEMORY_LIMIT, cameras: tuple[str, ...] = (),
                 min_free_bytes: int = MIN_FREE_BYTES):
        """`link_summary()` (the link's statistics) is logged once a second if given;
        `cameras`: the names of the cameras that `attach_cameras` will bring; less than
        `min_free_bytes` free on the run's disk is a storage fault."""
        self.folder = folder
        self.recording = RunRecording(folder.rrd, serve_port=serve_port, serve_memory_limit=serve_memory_limit,
                                      cameras=cameras, faults=folder.faults, min_free_bytes=min_free_bytes)
        self._tlog = None                   # the link's TlogWriter of folder.tlog, once it has one
        self.cameras = None                 # a rigd.camera.run.CameraRun, once attached
        self._link_for_cameras = None
        self._camera_holds: list[dict] = []  # the daemon's: its jobs' holds, for run.json
        self._pending_holds: list[dict] = []  # holds whose camera fit is still running (a few at most)
        self.twin = twin
        self._last_twin_t = None
        self._twin_resets_said = 0
        self._last_rel: float | None = None  # the latest time seen, on that timeline
        self._t0: float | None = None       # timeline "time": seconds since run start, MCU clock
        self.link_summary = link_summary
        self._link_logged = -1e9
        self.curves = HoldCurves()          # a point per hold, for the live curves view
        # segments (off until enable_rotation)
        self.rotating = False
        self.budget_mb = DEFAULT_BUDGET_MB
        self.segment_s = SEGMENT_S
        self._clock = time.monotonic
        self._seg_index = 0                 # archived segments so far
        self._seg_started = 0.0
        self._seg_label = "start"
        self._seg_start_wall = time.time()
        self._seg_checked = -1e9
        self._kept: list[dict] = []
        self._jobs: list[dict] = []     # the daemon's jobs as they ended (run.json "jobs")
        self._job_no = 0                # jobs so far (the daemon's: numbered from 1)
        self._job: dict | None = None   # the job under way: its number, trips, twin lag, cut setpoint
        self._trips: list[dict] = []    # every trip of the session (run.json "trips")
        self._link = None               # the daemon's link: its firmware version, once known
        self._late_ms = 0.0             # the worst tick lateness since the link was last logged
        self._removed = 0

    # ---------------------------------------------------------------- segments
    def enable_rotation(self, link=None, clock=None, budget_mb: float | None = None,
                        segment_s: float | None = None) -> None:
        """Segments and a disk budget for a long-lived process (see the module docstring);
        the .tlog rotates with the .rrd (the writer at folder.tlog, rigd.link.tlog.writer_at,
        so `link` itself is not needed); `clock()` is the session's, in seconds."""
        self.rotating = True
        self._link = link
        self._note_firmware()
        if clock is not None:
            self._clock = clock
        if budget_mb is not None:
            self.budget_mb = budget_mb
        if segment_s is not None:
            self.segment_s = segment_s
        self._seg_started = self._clock()
        try:                            # later segments carry no blueprint (run_recording.py)
            from rigd.record.blueprint import run_blueprint
            run_blueprint().save(self.recording.application_id, str(self.folder.path / "blueprint.rbl"))
        except Exception:               # a convenience copy: the first segment has it too
            pass
        self.folder.update(recording_policy=self.policy())

    def policy(self) -> dict:
        return {"segments": f"a new segment (run.rrd + link.tlog renamed run.NNNN.rrd + link.NNNN.tlog) at "
                            f"each motion job if the live one is {MIN_SEGMENT_S:g} s old, else every "
                            f"{self.segment_s:g} s or {self._segment_bytes() / 2 ** 20:.0f} MB",
                "budget_mb": self.budget_mb,
                "removal": "oldest archived segment first (.rrd and .tlog together) until the folder's "
                           "recordings fit the budget; the live segment is never removed",
                "live_view_memory_limit": self.recording.serve_memory_limit}

    def _segment_bytes(self) -> int:
        return max(int(self.budget_mb * 2 ** 20) // 8, 1 << 20)

    def new_segment(self, label: str) -> bool:
        """At the start of a job: rotate unless the live segment is younger than MIN_SEGMENT_S.
        The job is numbered, and "job N (LABEL)" marks its start in the recording (at its
        first sample or event) so that its segments are named by it (N/PATH)."""
        self._begin_job(label)
        if not self.rotating or self._clock() - self._seg_started < MIN_SEGMENT_S:
            return False
        self.rotate(label)
        return True

    def maybe_rotate(self) -> bool:
        """Rotate when the live segment is segment_s old or too big (checked once a second)."""
        if not self.rotating:
            return False
        now = self._clock()
        if now - self._seg_checked < 1.0:
            return False
        self._seg_checked = now
        big = False
        if now - self._seg_started < self.segment_s:
            size = 0
            for p in (self.folder.rrd, self.folder.tlog):
                try:
                    size += p.stat().st_size
                except FileNotFoundError:
                    pass
            big = size >= self._segment_bytes()
            if not big:
                return False
        self.rotate("hourly" if not big else "size")
        return True

    def rotate(self, next_label: str) -> None:
        """Never raises: a rename that fails is a storage fault (the next tick trips on it)."""
        if self.storage_fault() is not None:
            return                      # the run is ending on it: nothing to rotate into
        index = self._seg_index + 1
        label, started = self._seg_label, self._seg_start_wall
        rrd, tlog = segment_paths(self.folder.path, index)
        writer = self._tlog_writer()
        if writer is not None:
            try:
                writer.rotate(tlog)     # under the writer's lock: no frame split or lost
            except OSError:
                self.storage_fault()
                return
        self._seg_index = index
        has_tlog = writer is not None
        ended = time.time()
        self._seg_started, self._seg_label, self._seg_start_wall = self._clock(), next_label, ended

        def housekeeping():             # on the recording thread, after the .rrd is renamed
            self._kept.append({"index": index, "rrd": rrd.name, "tlog": tlog.name if has_tlog else None,
                               "label": label, "start_wall": started, "end_wall": ended})
            removed = enforce_budget(self.folder.path, int(self.budget_mb * 2 ** 20))
            if removed:
                self._removed += len(removed)
                self._kept = [s for s in self._kept if s["index"] not in removed]
            self.folder.update(**self._segment_fields())

        self.recording.rotate(rrd, then=housekeeping)

    JOBS_KEPT = 100                     # run.json's job list: the latest this many (run.json is
                                        # rewritten at each, on the loop thread: keep it small)

    def job_ended(self, cmd: str, reply: dict) -> None:
        """A daemon job's end, for run.json's `jobs`: how it ended, the segments it finished,
        the one a trip cut (to resume from), and the host's tick lateness over it."""
        job = {"job": cmd, "ended_wall": time.time(), "status": reply.get("status") or (
                   "completed" if reply.get("ok") else "aborted"),
               "ended": reply.get("ended") or reply.get("text") or reply.get("error"),
               "stop_confirmed": reply.get("stop_confirmed"),
               "segments_finished": len(reply.get("segments") or [])}
        for key in ("cut_segment", "tick_lateness", "schedule", "lead_in"):   # schedule: what a resume checks
            if reply.get(key):
                job[key] = reply[key]
        self._job_results(cmd, reply, job)
        self._jobs.append(job)
        del self._jobs[:-self.JOBS_KEPT]
        self._drop_old_tables()
        self.folder.update(jobs=self._jobs, trips=self._trips, **self._session_fields())

    SEGMENT_ROWS_KEPT = 400             # the jobs' segment tables in run.json, all together: the
                                        # latest jobs' whole (an older job keeps its summary)

    def _begin_job(self, cmd: str) -> None:
        self._job_no += 1
        self._job = {"job_no": self._job_no, "cmd": cmd, "marked": False, "trips": [], "lag_max_s": None,
                     "setpoint": None, "tripped": False, "from_s": None}

    def _mark_job(self, t_rel: float) -> None:
        """The running job's start in the recording, at its first sample or event."""
        job = self._job
        if job is not None and not job["marked"]:
            job["marked"], job["from_s"] = True, round(t_rel, 6)
            self.recording.event(t_rel, job_text(job["job_no"], job["cmd"]))

    def _job_results(self, cmd: str, reply: dict, job: dict) -> None:
        """What a job's record keeps of its results (issue 23): its number (its segments are
        named N/PATH in reports, plots and exports), its segment table (the reply's figures,
        the same objects: what is added to them later is in the next run.json), its trips,
        the setpoint of the segment it was cut in (the one it held, not the stop's 0), its
        window on the recording's clock and the twin's largest lag over it."""
        run = self._job if self._job is not None and self._job["cmd"] == cmd else None
        if run is None:                 # a job that moves nothing (mark, set_speed): numbered too
            self._begin_job(cmd)
            run = self._job
        self._job = None
        job["job_no"] = run["job_no"]
        job["segments"] = list(reply.get("segments") or [])
        job["trips"] = list(run["trips"])
        if job.get("cut_segment"):
            job["cut_segment"] = {**job["cut_segment"], "setpoint_rad_s": run["setpoint"]}
        if run["from_s"] is not None:
            job["from_s"], job["to_s"] = run["from_s"], round(self._last_rel, 6)
        if run["lag_max_s"] is not None:
            job["twin_lag_max_s"] = round(run["lag_max_s"], 6)

    def _drop_old_tables(self) -> None:
        rows = 0
        for job in reversed(self._jobs):
            rows += len(job.get("segments") or [])
            if rows > self.SEGMENT_ROWS_KEPT and job.get("segments"):
                job["segments"], job["segments_dropped"] = [], True

    def _note_firmware(self) -> None:
        version = self._link.firmware_version if self._link is not None else None
        if version and self.folder.meta.get("firmware_version") != version:
            self.folder.update(firmware_version=version)

    def _session_fields(self) -> dict:
        """run.json's session-wide figures so far (a daemon killed later keeps them): the
        firmware version once the link knows it, the twin's lag summary."""
        self._note_firmware()
        return {"twin_lag": self.twin.lag_summary()} if self.twin is not None else {}

    def _note_trip(self, t_rel: float, cause: str) -> None:
        # the stop's own event repeats the cause with what the rig said of the stop (not
        # confirmed yet, then confirmed on the retry): one trip, its cause only
        cause = re.sub(r"; (e-)?stop NOT confirmed.*$", "", cause)
        job = self._job
        if job is not None:
            job["tripped"] = True
            if cause in job["trips"]:
                return                  # the loop's and the daemon's word for one trip
            job["trips"].append(cause)
        elif self._trips and self._trips[-1]["cause"] == cause and self._trips[-1]["job"] is None:
            return
        self._trips.append({"at_s": round(t_rel, 6), "cause": cause,
                            "job": job["job_no"] if job is not None else None})
        del self._trips[:-self.JOBS_KEPT]

    def _segment_fields(self) -> dict:
        """The segments for run.json, naming only files that exist."""
        def there(name):
            return name if name is not None and (self.folder.path / name).exists() else None
        live = {"index": None, "rrd": self.folder.rrd.name, "tlog": self.folder.tlog.name,
                "label": self._seg_label, "start_wall": self._seg_start_wall}
        return {"segments": [s | {"rrd": there(s["rrd"]), "tlog": there(s["tlog"])} for s in self._kept + [live]],
                "segments_removed": self._removed,
                "recordings_mb": round(recordings_bytes(self.folder.path) / 2 ** 20, 3)}

    # ---------------------------------------------------------------- storage faults
    def _tlog_writer(self):
        if self._tlog is None:
            self._tlog = writer_at(self.folder.tlog)
        return self._tlog

    def storage_fault(self) -> str | None:
        """The run's first storage fault, in one line, or None: what the run folder, the
        recording and the link's .tlog latched, and a recording thread that stalled. Cheap
        (every tick); never raises."""
        faults = self.folder.faults
        if faults.cause is None:
            writer = self._tlog_writer()
            if writer is not None and writer.error is not None:
                faults.report(describe(*writer.error))
            stalled = self.recording.stalled()
            if stalled is not None:
                faults.report(stalled)
        return faults.cause

    # ---------------------------------------------------------------- samples
    def _rel(self, t: float) -> float:
        if self._t0 is None:
            self._t0 = t
        self._last_rel = t - self._t0
        return self._last_rel

    def on_sample(self, s) -> None:
        cause = self.storage_fault()
        if cause is not None:           # the loop stops the motor on it (ControlLoop.tick)
            raise RunAborted(cause)
        if self.rotating:
            self.maybe_rotate()
        rec, t = self.recording, self._rel(s.t)
        job = self._job
        if job is not None:
            self._mark_job(t)
            if not job["tripped"]:      # the setpoint it held until a trip (the stop's is 0)
                job["setpoint"] = s.setpoint
        rec.rig(t, s.estimate, s.setpoint, s.duty, s.angle, true=getattr(s, "true", None))  # the plant's, --sim only
        self._late_ms = max(self._late_ms, s.late_ms)
        if self.link_summary is not None and t - self._link_logged >= 1.0:
            self._link_logged = t
            # the host's worst tick lateness of the second, beside the link's figures
            rec.link(t, {**self.link_summary(), "tick_late_max_ms": self._late_ms})
            self._late_ms = 0.0
        if self.cameras is not None:
            tel, host_s = getattr(self._link_for_cameras, "telemetry_arrival", None) or (None, None)
            self.cameras.on_tick(s.t, tel, s.angle, host_s)
        if self.twin is not None:
            self.twin.post(s.t, s.angle, s.estimate)
            if self.twin.resets != self._twin_resets_said:     # said at once, not only in run.json
                self._twin_resets_said = self.twin.resets
                text = (f"the live twin restarted ({self.twin.resets} so far): {self.twin.last_error}; its "
                        "tip radius and verticality around now are from a tether restarted at rest")
                self.on_event(s.t, f"warning: {text}")
                print(f"rigd: warning: {text}", file=sys.stderr, flush=True)
            rec.lag(t, self.twin.lag_s)
            if job is not None:
                job["lag_max_s"] = max(job["lag_max_s"] or 0.0, self.twin.lag_s)
            obs = self.twin.latest
            if obs is not None and obs.time_s != self._last_twin_t:
                self._last_twin_t = obs.time_s
                rec.twin(t, obs)
                self.curves.add(t, s.estimate, obs.tip_radius_m, obs.verticality_m)

    def attach_cameras(self, cameras, link) -> None:
        """A CameraRun fed from the control loop's ticks, with `link`'s telemetry (the tach's
        edges for the arm's phase, arrival times for the clock mapping)."""
        self.cameras, self._link_for_cameras = cameras, link
        # the recording's time for a frame, without moving the run's latest time (_rel does)
        cameras.timeline = lambda t: t - (self._t0 if self._t0 is not None else t)
        cameras.recording = self.recording
        cameras.start()

    def camera_hold(self, stats: dict, t_end: float) -> None:
        """Add a hold's figures to its statistics as it ends (rigd run's and every daemon
        job's): the lockstep twin's tip radius and verticality over its settled part
        (`twin_tip_radius_m`, `twin_verticality_m`; None without a twin), as `self.curves`
        worked them out at the hold's done event (rigd.record.hold_curves: the definition
        `rigd export --segments` and the pictures use); and the cameras' measurement
        (`camera`, and `measured_tip_radius_m`, `measured_verticality_m` from its fit once
        the fit is in: at once in virtual time, at the latest when the run closes)."""
        if stats.get("kind") != "hold":
            return
        point = self.curves.take(str(stats.get("segment")))
        stats["twin_tip_radius_m"] = point["tip_radius_m"] if point else None
        stats["twin_verticality_m"] = point["verticality_m"] if point else None
        if self.cameras is None:
            return
        stats["camera"] = self.cameras.hold_result(t_end - stats.get("duration_s", 0.0), t_end)
        self._pending_holds = [d for d in self._pending_holds + [stats] if not _measured_figures(d)]
        if self.rotating:                   # the daemon: jobs' segments are not in run.json otherwise
            held = {k: stats.get(k) for k in ("segment", "setpoint_rad_s", "mean_rad_s", "twin_tip_radius_m",
                                              "twin_verticality_m")} \
                | {"camera": stats["camera"], "at_s": round(self._rel(t_end), 3)}
            if not _measured_figures(held):
                self._pending_holds.append(held)
            self._camera_holds.append(held)
            self.folder.update(camera_holds=self._camera_holds)

    def on_event(self, t: float, text: str) -> None:
        t = self._rel(t)
        self._mark_job(t)
        self.recording.event(t, text)
        if m := TRIP.match(text):
            self._note_trip(t, m.group(1))
        if self.curves.on_event(t, text) is not None:
            self.recording.curves(t, self.curves.points)

    def link_stats(self, t: float, summary: dict) -> None:
        self.recording.link(self._rel(t), summary)

    def close(self, ended: str, **fields) -> None:
        """The recording closed and run.json finalised (with `storage_fault` where there was
        one, and the files that exist); never raises on storage (folder.final_error says
        what could not be written)."""
        extra = {}
        if self.cameras is not None:
            extra["cameras"] = self.cameras.close()        # waits for the holds' fits
            for held in self._pending_holds:                # their fits are in now
                _measured_figures(held)
            self._pending_holds = []
            clock = self.cameras.clock_summary()
            if clock:
                extra["camera_clock"] = clock
            if self._camera_holds:
                extra["camera_holds"] = self._camera_holds
        if self.twin is not None:
            extra |= {"twin_lag": self.twin.lag_summary(), "twin_lag_events": self.twin.lag_events,
                     "twin_skipped_posts": self.twin.skipped, "twin_busy_s": round(self.twin.busy_s, 3),
                     "twin_resets": self.twin.resets, "twin_resyncs_after_idle": self.twin.resyncs,
                     "twin_last_error": self.twin.last_error}
            self.twin.close()
            end = self._last_rel
            if end is not None and self.curves.end(end) is not None:
                self.recording.curves(end, self.curves.points)
        self.recording.close()
        self.storage_fault()            # the .tlog's, if it failed after the last tick
        if self.rotating:
            extra.update(self._segment_fields())
        self.folder.close(ended, recording_dropped=self.recording.dropped, **extra, **fields)


def _measured_figures(hold: dict) -> bool:
    """`measured_tip_radius_m`, `measured_verticality_m` of a hold from its camera fit (None
    where the cameras did not measure it); False while the fit is still running."""
    cam = hold.get("camera") or {}
    if cam.get("pending"):
        return False
    ok = cam.get("measured") is True
    hold["measured_tip_radius_m"] = cam.get("tip_radius_m") if ok else None
    hold["measured_verticality_m"] = cam.get("verticality_m") if ok else None
    return True
