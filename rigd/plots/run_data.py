"""A run folder read back for pictures and reports: run.json, the scalar channels, the
events, the tether shapes (the twin's `/twin/tether`, and a measured one at `/rig/shape/tether`
where a run records one), and the schedule's segments as windows on the recording's clock.

A segment's window starts at its event ("segment PATH (KIND)", logged as it starts) and lasts
its recorded duration (run.json); where run.json has none (a daemon's folder, a run that was
cut), it ends where the next segment starts or the data ends."""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

TWIN_SHAPE = "/twin/tether"
MEASURED_SHAPE = "/rig/shape/tether"          # the contract for a measured line (cameras)
_SEGMENT_EVENT = re.compile(r"^segment (\S+) \((\w+)\)$")


class RunDataError(ValueError):
    """A run folder that cannot be read: the message names the folder and why."""


@dataclass(frozen=True)
class Window:
    index: int                 # order in the run
    segment: str               # the schedule's path ("3", "2.1", ...)
    kind: str                  # ramp | hold | step | settle | pause | ...
    t0: float                  # s on the recording's clock
    t1: float
    setpoint_rad_s: float | None
    stats: dict                # run.json's figures for it ({} when it has none)

    @property
    def label(self) -> str:
        sp = f" {self.setpoint_rad_s:g} rad/s" if self.setpoint_rad_s is not None else ""
        return f"segment {self.segment} ({self.kind}{sp})"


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
        return cls(path, meta, list(recording_files(path)))

    # ------------------------------------------------------------------ channels
    @cached_property
    def scalars(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        from rigd.record.export import read_scalars
        return read_scalars(self.rrds)

    @cached_property
    def events(self) -> list[tuple[float, str]]:
        from rigd.record.export import read_events
        return read_events(self.rrds)

    def series(self, entity: str) -> tuple[np.ndarray, np.ndarray] | None:
        return self.scalars.get(entity)

    def shapes(self, entity: str = TWIN_SHAPE) -> tuple[np.ndarray, np.ndarray]:
        """(t (N,), polylines (N, P, 3)) of a line entity, in time order; (0,) and (0, 0, 3)
        when the run has none."""
        return self._shapes(entity)

    def _shapes(self, entity: str):
        cache = self.__dict__.setdefault("_shape_cache", {})
        if entity not in cache:
            cache[entity] = read_shapes(self.rrds, entity)
        return cache[entity]

    # ------------------------------------------------------------------ segments
    @cached_property
    def windows(self) -> list[Window]:
        stats = [s for s in self.meta.get("segments") or [] if isinstance(s, dict) and "kind" in s]
        starts = [(t, m.group(1), m.group(2)) for t, text in self.events
                  if (m := _SEGMENT_EVENT.match(text))]
        end_of_data = self.end_s
        out = []
        used = 0
        for k, (t0, path, kind) in enumerate(starts):
            st = {}
            for j in range(used, len(stats)):       # run.json's figures, matched in order
                if str(stats[j].get("segment")) == path and stats[j].get("kind") == kind:
                    st, used = stats[j], j + 1
                    break
            nxt = starts[k + 1][0] if k + 1 < len(starts) else end_of_data
            t1 = t0 + float(st["duration_s"]) if st.get("duration_s") is not None else nxt
            out.append(Window(k, path, kind, t0, t1, st.get("setpoint_rad_s"), st))
        return out

    def holds(self) -> list[Window]:
        return [w for w in self.windows if w.kind == "hold"]

    def hold_at(self, speed_rad_s: float) -> Window:
        """The hold segment at a speed (the nearest setpoint within 2 %, or 0.05 rad/s)."""
        holds = [w for w in self.holds() if w.setpoint_rad_s is not None]
        if not holds:
            raise RunDataError(f"{self.path}: the run has no hold segments")
        best = min(holds, key=lambda w: abs(w.setpoint_rad_s - speed_rad_s))
        if abs(best.setpoint_rad_s - speed_rad_s) > max(0.02 * abs(speed_rad_s), 0.05):
            have = ", ".join(f"{w.setpoint_rad_s:g}" for w in holds)
            raise RunDataError(f"{self.path}: no hold segment at {speed_rad_s:g} rad/s (holds at: {have} rad/s)")
        return best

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


def read_shapes(rrd, entity: str = TWIN_SHAPE) -> tuple[np.ndarray, np.ndarray]:
    """(t, polylines) of a LineStrips3D entity (its first strip per row) from an .rrd or a
    list of segment files; rows whose strip has another point count are left out."""
    from rigd.record.export import _chunks
    times, lines = [], []
    for chunk in _chunks(rrd):
        if str(chunk.entity_path) != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        col = next((n for n in names if n.endswith("LineStrips3D:strips")), None)
        if col is None or "time" not in names:
            continue
        t = batch.column("time").to_numpy().astype("timedelta64[ns]").astype(np.int64) / 1e9
        for ti, strips in zip(t, batch.column(col).to_pylist()):
            if strips:
                times.append(float(ti))
                lines.append(np.asarray(strips[0], dtype=float))
    if not lines:
        return np.zeros(0), np.zeros((0, 0, 3))
    n = max(set(len(p) for p in lines), key=[len(p) for p in lines].count)   # the usual count
    keep = [(t, p) for t, p in zip(times, lines) if len(p) == n]
    order = np.argsort([t for t, _ in keep], kind="stable")
    return (np.asarray([keep[i][0] for i in order]), np.stack([keep[i][1] for i in order]))
