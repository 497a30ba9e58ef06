"""Recording of a live run: rig and twin to Rerun (an .rrd file, and a gRPC server a
viewer can attach to at any time), batched from a background thread so that logging never
runs on the control thread. Entity paths and timelines are a contract (README).
"""
from __future__ import annotations

import queue
from collections import deque
import threading
import time
from pathlib import Path

import numpy as np
import rerun as rr

RIG_SCALARS = ("speed_rad_s", "setpoint_rad_s", "duty", "arm_angle_rad")
TWIN_SCALARS = ("tip_radius_m", "verticality_m", "load_torque_Nm")


class RunRecording:
    def __init__(self, rrd_path: Path, application_id: str = "rigd", serve_port: int | None = None,
                 flush_s: float = 0.1, shape_hz: float = 25.0):
        from rigd.record.blueprint import run_blueprint
        self.rec = rr.RecordingStream(application_id)
        sinks = [rr.FileSink(str(rrd_path))]
        self.url = None
        if serve_port is not None:
            # served from this process on loopback, so a viewer can attach at any time, and an
            # absent or slow viewer costs the control loop nothing (memory-capped backlog)
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=serve_port, server_memory_limit="256MB")
            sinks.append(server)
            self.url = server.uri
        self.rec.set_sinks(*sinks, default_blueprint=run_blueprint())
        # bounded: if the disk stalls, samples are dropped and counted rather than the
        # control thread ever waiting (about 15 minutes of backlog at 100 Hz)
        self._q: queue.Queue = queue.Queue(maxsize=100_000)
        self._flush_s = flush_s
        self._shape_period = 1.0 / shape_hz
        self._last_shape = -1e9
        self._tip_path: deque = deque(maxlen=150)      # the recent tip path (about 6 s at 25 Hz)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rigd-record", daemon=True)
        self.dropped = 0
        self._thread.start()

    # ---- called from the control thread: cheap, never blocks
    def _put(self, item) -> None:
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def rig(self, t: float, speed: float, setpoint: float, duty: float, angle: float) -> None:
        self._put(("rig", t, time.time(), (speed, setpoint, duty, angle)))

    def twin(self, t: float, obs) -> None:
        self._put(("twin", t, time.time(), obs))

    def event(self, t: float, text: str) -> None:
        self._put(("event", t, time.time(), text))

    def link(self, t: float, stats: dict) -> None:
        self._put(("link", t, time.time(), stats))

    # ---- the recording thread
    def _run(self) -> None:
        rig_t, rig_wall, rig_v = [], [], []
        twin_t, twin_wall, twin_v = [], [], []
        while True:
            deadline = time.monotonic() + self._flush_s
            stopping = self._stop.is_set()
            while time.monotonic() < deadline or stopping:
                try:
                    kind, t, wall, payload = self._q.get(timeout=max(deadline - time.monotonic(), 0.001))
                except queue.Empty:
                    if stopping:
                        break
                    continue
                if kind == "rig":
                    rig_t.append(t), rig_wall.append(wall), rig_v.append(payload)
                elif kind == "twin":
                    twin_t.append(t), twin_wall.append(wall)
                    twin_v.append([getattr(payload, k) for k in TWIN_SCALARS])
                    if t - self._last_shape >= self._shape_period:
                        self._last_shape = t
                        self._set_time(t, wall)
                        self.rec.log("/twin/tether", rr.LineStrips3D([payload.polyline_m], radii=0.002))
                        self._tip_path.append(payload.tip_position_m)
                        self.rec.log("/twin/tip", rr.Points3D(np.asarray(self._tip_path), radii=0.004))
                elif kind == "event":
                    self._set_time(t, wall)
                    self.rec.log("/rig/events", rr.TextLog(payload))
                elif kind == "link":
                    self._set_time(t, wall)
                    for k, v in payload.items():
                        if isinstance(v, (int, float)) and not isinstance(v, bool):
                            self.rec.log(f"/rig/link/{k}", rr.Scalars(float(v)))
            self._send("/rig", RIG_SCALARS, rig_t, rig_wall, rig_v)
            self._send("/twin", TWIN_SCALARS, twin_t, twin_wall, twin_v)
            for lst in (rig_t, rig_wall, rig_v, twin_t, twin_wall, twin_v):
                lst.clear()
            self.rec.flush()
            if stopping:
                return

    def _set_time(self, t: float, wall: float) -> None:
        self.rec.set_time("time", duration=t)
        self.rec.set_time("wall", timestamp=wall)

    def _send(self, root, names, t, wall, values) -> None:
        if not t:
            return
        arr = np.asarray(values, dtype=float)
        index = [rr.TimeColumn("time", duration=np.asarray(t)), rr.TimeColumn("wall", timestamp=np.asarray(wall))]
        for i, name in enumerate(names):
            self.rec.send_columns(f"{root}/{name}", indexes=index, columns=rr.Scalars.columns(scalars=arr[:, i]))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(10)
        self.rec.flush()
        self.rec.disconnect()        # closes the file sink: the .rrd gets its footer
