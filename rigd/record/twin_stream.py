"""Rerun recording of a twin run: the tether in 3D over time and its scalar observables.

Samples are buffered and sent as columns (`send_columns`) in batches, because one `log`
call costs ~0.1 ms; the 3D tether is logged per sample at a capped rate.
Entity paths are a contract shared with the live service (README, "Rerun entities").
The arm is `/twin/arm` (axis to tow point, with each shape), z is up.
The node (Observation.find_node) is `/twin/node`, a point logged with each shape (an empty
one while there is none), and `/twin/node_radius_m`, a scalar for the samples that have one.
"""
from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import rerun as rr

from rigd.record.timeline import duration_column
from rigd.twin.engine import Observation

TIMELINE = "time"
SCALARS = {
    "/twin/tip_radius_m": "tip_radius_m",
    "/twin/verticality_m": "verticality_m",
    "/twin/load_torque_Nm": "load_torque_Nm",
    "/twin/omega_rad_s": "omega_rad_s",
    "/twin/arm_angle_rad": "arm_angle_rad",
}
NODE = "/twin/node"
NODE_RADIUS = "/twin/node_radius_m"
_NO_POINTS = np.zeros((0, 3))


class TwinStream:
    """Buffer observations and write them to a Rerun recording stream."""

    def __init__(self, recording: rr.RecordingStream, shape_hz: float = 50.0,
                 tip_trail: int = 200, batch: int = 500):
        self.rec = recording
        self._shape_period = 1.0 / shape_hz if shape_hz > 0 else 0.0
        self._last_shape_t = -np.inf
        self._trail: deque = deque(maxlen=tip_trail)
        self._batch = batch
        self._times: list[float] = []
        self._values: dict[str, list[float]] = {k: [] for k in SCALARS}
        self._node_times: list[float] = []
        self._node_radii: list[float] = []

    def add(self, obs: Observation) -> None:
        self._times.append(obs.time_s)
        for path, attr in SCALARS.items():
            self._values[path].append(getattr(obs, attr))
        self._trail.append(obs.tip_position_m)
        node_r = getattr(obs, "node_radius_m", None)
        if node_r is not None:
            self._node_times.append(obs.time_s)
            self._node_radii.append(node_r)
        if self._last_shape_t == -np.inf:
            self.rec.log("/twin", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if obs.time_s - self._last_shape_t >= self._shape_period - 1e-9:
            self._last_shape_t = obs.time_s
            self.rec.set_time(TIMELINE, duration=obs.time_s)
            self.rec.log("/twin/tether", rr.LineStrips3D([obs.polyline_m], radii=0.002,
                                                         colors=[[60, 110, 230]]))
            # the arm (axis to tow point, the polyline's first segment), as in a run's recording
            self.rec.log("/twin/arm", rr.LineStrips3D([obs.polyline_m[:2]], radii=0.005,
                                                      colors=[[150, 150, 160]]))
            self.rec.log("/twin/tip", rr.Points3D(np.asarray(self._trail), radii=0.003,
                                                 colors=[[230, 80, 60]]))
            node = getattr(obs, "node_position_m", None)
            self.rec.log(NODE, rr.Points3D(_NO_POINTS if node is None else [node], radii=0.004,
                                           colors=[[250, 200, 40]]))
        if len(self._times) >= self._batch:
            self.flush()

    def flush(self) -> None:
        if not self._times:
            return
        index = [duration_column(TIMELINE, self._times)]
        for path, values in self._values.items():
            self.rec.send_columns(path, indexes=index,
                                  columns=rr.Scalars.columns(scalars=np.asarray(values)))
            values.clear()
        self._times.clear()
        if self._node_times:
            self.rec.send_columns(NODE_RADIUS,
                                  indexes=[duration_column(TIMELINE, self._node_times)],
                                  columns=rr.Scalars.columns(scalars=np.asarray(self._node_radii)))
            self._node_times.clear()
            self._node_radii.clear()


def file_recording(path: str | Path, application_id: str = "rigd") -> rr.RecordingStream:
    """A recording stream that writes an .rrd file (the caller flushes and drops it)."""
    rec = rr.RecordingStream(application_id)
    rec.save(str(path))
    return rec
