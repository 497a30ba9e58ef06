"""A run folder read back for pictures and reports: run.json, the scalar channels, the
events, the tether shapes (the twin's `/twin/tether`, and a measured one at `/rig/shape/tether`
where a run records one), and the schedule's segments as windows on the recording's clock.

A segment's window starts at its event ("segment PATH (KIND)", logged as it starts) and ends
at its "segment PATH done at W rad/s" event (rigd.schedule.events); a recording without that
event (older rigd, a segment cut by a stop or an abort) ends it after its duration in
run.json, else where the next segment starts, the next job starts, a trip cut it or the data
ends. The setpoint is the done event's, else run.json's, else the recorded setpoint just
before the window's end (a cut hold's own, not the stop's 0 after it).

A daemon session marks each job's start ("job N (CMD)", rigd.schedule.events): its windows
carry their job's number and are named N/PATH (`Window.name`: "3/1.2#7"), their figures come
from run.json's `jobs[].segments`, so two runs of one schedule are told apart.

`trace()` is a channel for drawing: NaN where the recording has a gap of more than
BREAK_TICKS of its usual step (a daemon's idle time between jobs), so no line is drawn
across it."""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from rigd.config import ConfigError
from rigd.record.blueprint import MEASURED_SHAPE    # the contract for a measured line (cameras)
from rigd.schedule.events import JOB_START, SEGMENT_DONE, SEGMENT_START, TRIP, segment_name

TWIN_SHAPE = "/twin/tether"
BREAK_TICKS = 5            # a gap of more than this many usual steps is drawn as a break


def with_breaks(t: np.ndarray, v: np.ndarray, ticks: float = BREAK_TICKS) -> tuple[np.ndarray, np.ndarray]:
    """(t, v) with a NaN point inside every gap longer than `ticks` times the median step,
    so that a line drawn through them breaks there."""
    t, v = np.asarray(t, dtype=float), np.asarray(v, dtype=float)
    if len(t) < 3:
        return t, v
    step = np.diff(t)
    typical = float(np.median(step))
    gaps = np.flatnonzero(step > ticks * typical) if typical > 0 else np.zeros(0, dtype=int)
    if not len(gaps):
        return t, v
    at = gaps + 1
    return np.insert(t, at, (t[gaps] + t[at]) / 2), np.insert(v, at, np.nan)


class RunDataError(ConfigError):
    """A run folder that cannot be read: the message names the folder and why (a ConfigError:
    the CLI says it in one line, exit 2, wherever it is raised)."""


@dataclass(frozen=True)
class Window:
    index: int                 # order in the run
    segment: str               # the schedule's path ("3", "2.1", ...)
    kind: str                  # ramp | hold | step | settle | pause | ...
    t0: float                  # s on the recording's clock
    t1: float
    setpoint_rad_s: float | None
    stats: dict                # run.json's figures for it ({} when it has none)
    cut: bool = False          # it never ended (a stop, an abort, a kill): the data ends early
    job: int | None = None     # a daemon session's: the number of the job it ran in

    @property
    def name(self) -> str:
        """The segment's name: its path, in a daemon session N/PATH (its job's number N)."""
        return segment_name(self.job, self.segment)

    @property
    def label(self) -> str:
        sp = f" {self.setpoint_rad_s:g} rad/s" if self.setpoint_rad_s is not None else ""
        return f"segment {self.name} ({self.kind}{sp}" + (f", cut short at {self.t1:.2f} s)" if self.cut else ")")


class RunData:
    def __init__(self, path: Path, meta: dict, rrds: list[Path]):
        self.path, self.meta, self.rrds = path, meta, rrds

    @classmethod
    def load(cls, run_dir: str | Path) -> "RunData":
        from rigd.record.run_folder import recording_files
        path = Path(run_dir)
        meta_path = path / "run.json"
        if not meta_path.exists() or not (path / "run.rrd").exists():
            raise RunDataError(f"{path}: not a run folder (needs run.json and run.rrd)")
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise RunDataError(f"{meta_path}: unreadable ({exc})") from None
        if not isinstance(meta, dict):
            raise RunDataError(f"{meta_path}: not a JSON object")
        for field, kind in (("config", dict), ("schedule", dict), ("twin", dict), ("motor_model", dict),
                            ("segments", list), ("twin_lag", dict), ("status", str), ("name", str)):
            if meta.get(field) is not None and not isinstance(meta[field], kind):
                raise RunDataError(f"{meta_path}: field {field}: expected {'an object' if kind is dict else 'a list' if kind is list else 'a string'}, "
                                   f"got {type(meta[field]).__name__}")
        return cls(path, meta, list(recording_files(path)))

    # ------------------------------------------------------------------ channels
    @cached_property
    def _channels(self):
        # one pass over the recording for everything the pictures need
        from rigd.record.export import read_channels
        try:
            scalars, events, lines = read_channels(self.rrds, (TWIN_SHAPE, MEASURED_SHAPE))
        except RuntimeError as exc:          # rerun's reader on a damaged file
            raise RunDataError(f"{self.path / 'run.rrd'}: cannot be read ({str(exc).splitlines()[0]})") from None
        return scalars, events, {e: _stacked(rows) for e, rows in lines.items()}

    @property
    def scalars(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        return self._channels[0]

    @property
    def events(self) -> list[tuple[float, str]]:
        return self._channels[1]

    def series(self, entity: str) -> tuple[np.ndarray, np.ndarray] | None:
        return self.scalars.get(entity)

    def trace(self, entity: str) -> tuple[np.ndarray, np.ndarray] | None:
        """A channel for drawing: broken (NaN) across the recording's gaps (with_breaks)."""
        s = self.series(entity)
        return None if s is None else with_breaks(*s)

    def mean(self, entity: str, t0: float, t1: float) -> float | None:
        """The mean of a scalar channel over [t0, t1] (finite values), or None."""
        s = self.series(entity)
        if s is None:
            return None
        keep = (s[0] >= t0) & (s[0] <= t1) & np.isfinite(s[1])
        return float(s[1][keep].mean()) if keep.any() else None

    def shapes(self, entity: str = TWIN_SHAPE) -> tuple[np.ndarray, np.ndarray]:
        """(t (N,), polylines (N, P, 3)) of the twin's line or the measured one
        (MEASURED_SHAPE), in time order; (0,) and (0, 0, 3) when the run has none."""
        return self._channels[2][entity]

    # ------------------------------------------------------------------ segments
    @cached_property
    def windows(self) -> list[Window]:
        stats = [s for s in self.meta.get("segments") or [] if isinstance(s, dict) and "kind" in s]
        starts, dones, marks, trips = [], [], [], []
        for t, text in self.events:
            if m := SEGMENT_START.match(text):
                starts.append((t, m.group(1), m.group(2)))
            elif m := SEGMENT_DONE.match(text):
                dones.append((t, m.group(1), float(m.group(2))))
            elif m := JOB_START.match(text):
                marks.append((t, int(m.group(1))))
            elif TRIP.match(text):
                trips.append(t)
        jobs = self.jobs
        out, used = [], {}
        finished = self.meta.get("status") == "completed"
        for k, (t0, path, kind) in enumerate(starts):
            job = next((n for t, n in reversed(marks) if t <= t0), None)
            record = jobs.get(job, {}) if job is not None else {}
            figures = [s for s in record.get("segments") or [] if isinstance(s, dict)] if job is not None else stats
            st = {}
            for j in range(used.get(job, 0), len(figures)):     # run.json's figures, matched in order
                if str(figures[j].get("segment")) == path and figures[j].get("kind") == kind:
                    st, used[job] = figures[j], j + 1
                    break
            # where it ends at the latest: the next segment or job, a trip, the data's end
            nxt = min([starts[k + 1][0] if k + 1 < len(starts) else self.end_s]
                      + [t for t, _ in marks if t > t0] + [t for t in trips if t > t0])
            done = next(((t, sp) for t, p, sp in dones if p == path and t0 <= t <= nxt + 1e-9), None)
            if done is not None:
                (t1, sp), cut = done, False
            else:
                t1 = t0 + float(st["duration_s"]) if st.get("duration_s") is not None else nxt
                sp = st.get("setpoint_rad_s")
                # no end of its own: cut short, where the recording marks ends (newer rigd) or
                # where it is the last of a run that did not complete
                cut = not st and (bool(dones) or (not finished and k == len(starts) - 1))
                c = record.get("cut_segment") if cut else None
                if sp is None and isinstance(c, dict) and str(c.get("segment")) == path and c.get("kind") == kind:
                    sp = c.get("setpoint_rad_s")         # the job's record: the setpoint it held
            if sp is None:
                sp = self._setpoint_at(t1)
            out.append(Window(k, path, kind, t0, t1, sp, st, cut, job))
        return out

    @cached_property
    def jobs(self) -> dict[int, dict]:
        """A daemon session's job records (run.json `jobs`) by job number."""
        out = {}
        for j in self.meta.get("jobs") or []:
            if isinstance(j, dict) and isinstance(j.get("job_no"), int):
                out[j["job_no"]] = j
        return out

    def _setpoint_at(self, t: float) -> float | None:
        """The recorded setpoint just before `t` (at `t` itself only where nothing came before)."""
        sp = self.series("/rig/setpoint_rad_s")
        if sp is None or not len(sp[0]):
            return None
        i = max(int(np.searchsorted(sp[0], t, side="left")) - 1, 0)
        return float(sp[1][i])

    def holds(self) -> list[Window]:
        return [w for w in self.windows if w.kind == "hold"]

    def hold_at(self, speed_rad_s: float, segment: str | None = None) -> Window:
        """The hold segment at a speed (the nearest setpoint within 2 %, or 0.05 rad/s), or
        the one named by `segment` (its name, N/PATH in a daemon session, or a path that
        only one hold has); several holds at that speed, or by that path, must be named."""
        holds = [w for w in self.holds() if w.setpoint_rad_s is not None]
        if segment is not None:
            named = [w for w in self.holds() if w.name == segment] or \
                [w for w in self.holds() if w.segment == segment]
            if not named:
                have = ", ".join(w.name for w in self.holds()) or "none"
                raise RunDataError(f"{self.path}: --segment {segment}: no hold segment by that name (holds: {have})")
            if len(named) > 1:
                which = ", ".join(w.name for w in named)
                raise RunDataError(f"{self.path}: --segment {segment}: {len(named)} hold segments by that path "
                                   f"(in different jobs: {which}): name one as JOB/PATH")
            return named[0]
        if not holds:
            raise RunDataError(f"{self.path}: the run has no hold segments")
        near = [w for w in holds if abs(w.setpoint_rad_s - speed_rad_s) <= max(0.02 * abs(speed_rad_s), 0.05)]
        if not near:
            have = ", ".join(f"{w.setpoint_rad_s:g}" for w in holds)
            raise RunDataError(f"{self.path}: no hold segment at {speed_rad_s:g} rad/s (holds at: {have} rad/s)")
        if len(near) > 1:
            which = ", ".join(w.name for w in near)
            raise RunDataError(f"{self.path}: {len(near)} hold segments at {speed_rad_s:g} rad/s (segments {which}): "
                               "name one with --segment PATH")
        return near[0]

    @cached_property
    def end_s(self) -> float:
        ends = [t[-1] for t, _ in self.scalars.values() if len(t)]
        return float(max(ends)) if ends else 0.0

    @property
    def target(self) -> str:
        return str(self.meta.get("target") or "unknown")

    @property
    def name(self) -> str:
        return str(self.meta.get("name") or self.path.name)


def _stacked(rows: list) -> tuple[np.ndarray, np.ndarray]:
    """[(t, (P, 3))] as (t, (N, P, 3)) in time order; rows whose point count is not the
    usual one (a different line) are left out."""
    if not rows:
        return np.zeros(0), np.zeros((0, 0, 3))
    counts = [len(p) for _, p in rows]
    n = max(set(counts), key=counts.count)
    keep = sorted(((t, p) for t, p in rows if len(p) == n), key=lambda r: r[0])
    return np.asarray([t for t, _ in keep]), np.stack([p for _, p in keep])
