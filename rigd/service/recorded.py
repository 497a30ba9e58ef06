"""A run with its record and its twin: the run folder, the Rerun stream, and the MuJoCo
twin in lockstep, all hanging off the control loop's sample stream."""
from __future__ import annotations

import shutil
import time

from rigd.control.loop import RunAborted
from rigd.record.run_folder import RunFolder
from rigd.record.run_recording import RunRecording

MIN_FREE_BYTES = 64 * 2 ** 20        # below this the recording cannot be trusted to land


class RecordedRun:
    def __init__(self, folder: RunFolder, twin=None, serve_port: int | None = None, link_summary=None):
        """`link_summary()` (the link's statistics) is logged once a second if given."""
        self.folder = folder
        self.recording = RunRecording(folder.rrd, serve_port=serve_port)
        self.twin = twin
        self._last_twin_t = None
        self._t0: float | None = None       # timeline "time": seconds since run start, MCU clock
        self._disk_checked = -1e9
        self.link_summary = link_summary
        self._link_logged = -1e9

    def _rel(self, t: float) -> float:
        if self._t0 is None:
            self._t0 = t
        return t - self._t0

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
        rec, t = self.recording, self._rel(s.t)
        rec.rig(t, s.estimate, s.setpoint, s.duty, s.angle)
        if self.link_summary is not None and t - self._link_logged >= 1.0:
            self._link_logged = t
            rec.link(t, self.link_summary())
        if self.twin is not None:
            self.twin.post(s.t, s.angle, s.estimate)
            obs = self.twin.latest
            if obs is not None and obs.time_s != self._last_twin_t:
                self._last_twin_t = obs.time_s
                rec.twin(t, obs)

    def on_event(self, t: float, text: str) -> None:
        self.recording.event(self._rel(t), text)

    def link_stats(self, t: float, summary: dict) -> None:
        self.recording.link(self._rel(t), summary)

    def close(self, ended: str, **fields) -> None:
        extra = {}
        if self.twin is not None:
            extra = {"twin_lag_events": self.twin.lag_events, "twin_busy_s": round(self.twin.busy_s, 3),
                     "twin_resets": self.twin.resets, "twin_last_error": self.twin.last_error}
            self.twin.close()
        self.recording.close()
        self.folder.close(ended, recording_dropped=self.recording.dropped, **extra, **fields)
