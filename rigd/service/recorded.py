"""A run with its record and its twin: the run folder, the Rerun stream, and the MuJoCo
twin in lockstep, all hanging off the control loop's sample stream.

Segments and the disk budget (the daemon turns them on with `enable_rotation`; `rigd run`
writes one run.rrd + link.tlog): a new segment starts at each motion job (when the live one
is at least `MIN_SEGMENT_S` old), and otherwise whenever the live one is `segment_s` old
(an hour) or holds more than an eighth of the budget. After each rotation the oldest
archived segments are removed, whole (.rrd and .tlog together), until the folder's
recordings fit `budget_mb`; the live segment is never removed. run.json lists the segments
kept, how many were removed, and the policy.
"""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

from rigd.control.loop import RunAborted
from rigd.record.hold_curves import HoldCurves
from rigd.record.run_folder import RunFolder, enforce_budget, recordings_bytes, segment_paths
from rigd.record.run_recording import SERVE_MEMORY_LIMIT, RunRecording

MIN_FREE_BYTES = 64 * 2 ** 20        # below this the recording cannot be trusted to land
DEFAULT_BUDGET_MB = 4096             # the daemon's recordings: about a day with the 5-link twin
SEGMENT_S = 3600.0
MIN_SEGMENT_S = 60.0                 # a burst of short jobs shares a segment


def rotate_tlog(link, archive: Path) -> bool:
    """Rename the link's live .tlog to `archive` and go on in a fresh file at its path,
    under the writer's lock (no frame is split or lost). False when it writes none."""
    rotate = getattr(link, "rotate_tlog", None)
    if rotate is not None:                      # a link that offers it publicly
        rotate(archive)
        return True
    writer = getattr(link, "_tlog", None)       # rigd.link.tlog.TlogWriter
    if writer is None:
        return False
    with writer._lock:
        writer._fh.close()
        os.replace(writer.path, archive)
        writer._fh = open(writer.path, "ab", buffering=0)
    return True


class RecordedRun:
    def __init__(self, folder: RunFolder, twin=None, serve_port: int | None = None, link_summary=None,
                 serve_memory_limit: str = SERVE_MEMORY_LIMIT, cameras: tuple[str, ...] = ()):
        """`link_summary()` (the link's statistics) is logged once a second if given;
        `cameras`: the names of the cameras that `attach_cameras` will bring."""
        self.folder = folder
        self.recording = RunRecording(folder.rrd, serve_port=serve_port, serve_memory_limit=serve_memory_limit,
                                      cameras=cameras)
        self.cameras = None                 # a rigd.camera.run.CameraRun, once attached
        self._link_for_cameras = None
        self._camera_holds: list[dict] = []  # the daemon's: its jobs' holds, for run.json
        self.twin = twin
        self._last_twin_t = None
        self._last_rel: float | None = None  # the latest time seen, on that timeline
        self._t0: float | None = None       # timeline "time": seconds since run start, MCU clock
        self._disk_checked = -1e9
        self.link_summary = link_summary
        self._link_logged = -1e9
        self.curves = HoldCurves()          # a point per hold, for the live curves view
        # segments (off until enable_rotation)
        self.rotating = False
        self.budget_mb = DEFAULT_BUDGET_MB
        self.segment_s = SEGMENT_S
        self._link = None
        self._clock = time.monotonic
        self._seg_index = 0                 # archived segments so far
        self._seg_started = 0.0
        self._seg_label = "start"
        self._seg_start_wall = time.time()
        self._seg_checked = -1e9
        self._kept: list[dict] = []
        self._removed = 0

    # ---------------------------------------------------------------- segments
    def enable_rotation(self, link=None, clock=None, budget_mb: float | None = None,
                        segment_s: float | None = None) -> None:
        """Segments and a disk budget for a long-lived process (see the module docstring);
        `link`'s .tlog rotates with the .rrd; `clock()` is the session's, in seconds."""
        self.rotating = True
        self._link = link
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
        except Exception:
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
        """At the start of a job: rotate unless the live segment is younger than MIN_SEGMENT_S."""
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
        self._seg_index += 1
        index, label, started = self._seg_index, self._seg_label, self._seg_start_wall
        rrd, tlog = segment_paths(self.folder.path, index)
        has_tlog = self._link is not None and rotate_tlog(self._link, tlog)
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

    def _segment_fields(self) -> dict:
        return {"segments": self._kept + [{"index": None, "rrd": self.folder.rrd.name, "tlog": self.folder.tlog.name,
                                           "label": self._seg_label, "start_wall": self._seg_start_wall}],
                "segments_removed": self._removed,
                "recordings_mb": round(recordings_bytes(self.folder.path) / 2 ** 20, 3)}

    # ---------------------------------------------------------------- samples
    def _rel(self, t: float) -> float:
        if self._t0 is None:
            self._t0 = t
        self._last_rel = t - self._t0
        return self._last_rel

    def check_disk(self) -> None:
        """A full disk is reported and the motor stopped, not ignored (once a second)."""
        now = time.monotonic()
        if now - self._disk_checked < 1.0:
            return
        self._disk_checked = now
        free = shutil.disk_usage(self.folder.path).free
        if free < MIN_FREE_BYTES:
            raise RunAborted(f"disk nearly full ({free / 2 ** 20:.0f} MB free at {self.folder.path}): "
                             "the recording cannot continue; motor stopped")

    def on_sample(self, s) -> None:
        self.check_disk()
        if self.rotating:
            self.maybe_rotate()
        rec, t = self.recording, self._rel(s.t)
        rec.rig(t, s.estimate, s.setpoint, s.duty, s.angle, true=getattr(s, "true", None))  # the plant's, --sim only
        if self.link_summary is not None and t - self._link_logged >= 1.0:
            self._link_logged = t
            rec.link(t, self.link_summary())
        if self.cameras is not None:
            tel, host_s = getattr(self._link_for_cameras, "telemetry_arrival", None) or (None, None)
            self.cameras.on_tick(s.t, tel, s.angle, host_s)
        if self.twin is not None:
            self.twin.post(s.t, s.angle, s.estimate)
            rec.lag(t, self.twin.lag_s)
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
        """Add the cameras' measurement of a hold that just ended to its statistics."""
        if self.cameras is None or stats.get("kind") != "hold":
            return
        stats["camera"] = self.cameras.hold_result(t_end - stats.get("duration_s", 0.0), t_end)
        if self.rotating:                   # the daemon: jobs' segments are not in run.json otherwise
            self._camera_holds.append({k: stats.get(k) for k in ("segment", "setpoint_rad_s", "mean_rad_s")}
                                      | {"camera": stats["camera"], "at_s": round(self._rel(t_end), 3)})
            self.folder.update(camera_holds=self._camera_holds)

    def on_event(self, t: float, text: str) -> None:
        t = self._rel(t)
        self.recording.event(t, text)
        if self.curves.on_event(t, text) is not None:
            self.recording.curves(t, self.curves.points)

    def link_stats(self, t: float, summary: dict) -> None:
        self.recording.link(self._rel(t), summary)

    def close(self, ended: str, **fields) -> None:
        extra = {}
        if self.cameras is not None:
            extra["cameras"] = self.cameras.close()        # waits for the holds' fits
            clock = self.cameras.clock_summary()
            if clock:
                extra["camera_clock"] = clock
            if self._camera_holds:
                extra["camera_holds"] = self._camera_holds
        if self.twin is not None:
            extra |= {"twin_lag": self.twin.lag_summary(), "twin_lag_events": self.twin.lag_events,
                     "twin_skipped_posts": self.twin.skipped, "twin_busy_s": round(self.twin.busy_s, 3),
                     "twin_resets": self.twin.resets, "twin_last_error": self.twin.last_error}
            self.twin.close()
            end = self._last_rel
            if end is not None and self.curves.end(end) is not None:
                self.recording.curves(end, self.curves.points)
        self.recording.close()
        if self.rotating:
            extra.update(self._segment_fields())
        self.folder.close(ended, recording_dropped=self.recording.dropped, **extra, **fields)
