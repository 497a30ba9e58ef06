"""Recording of a live run: rig and twin to Rerun (an .rrd file, and a gRPC server a
viewer can attach to at any time), batched from a background thread so that logging never
runs on the control thread. Entity paths and timelines are a contract (README).

Two streams share one recording id: the file stream (whose file `rotate()` closes and
replaces, so a long-lived daemon writes segments) and the served stream (one for the life
of the process, so an attached viewer is never cut off). The served stream's buffer for
late viewers is bounded by `serve_memory_limit` (Rerun drops the oldest data past it; the
files keep everything). The files have no RRD footer (see FILE_FOOTER): the recording's
memory does not grow with the length of a run.

Storage faults (rigd.record.storage) are latched in `faults`, never raised to the caller: an
OSError or a Rerun file writer that gave up (on a full disk its flush raises "File-writer
thread shut down prematurely"), run.rrd deleted under it, less than `min_free_bytes` free, or
the recording thread dead. `stalled()` names a thread that has not come round for STALL_S
(Rerun's flush can hang when the disk fills: every wait on it is bounded). Nothing the
control thread calls waits on the recording thread.
"""
from __future__ import annotations

import atexit
import errno
import os
import queue
import threading
import time
import uuid
from collections import deque
from pathlib import Path

import numpy as np
import rerun as rr

from rigd.record.storage import FaultLatch, describe, free_bytes, writer_failed
from rigd.record.timeline import duration_column, timestamp_column

RIG_SCALARS = ("speed_rad_s", "setpoint_rad_s", "duty", "arm_angle_rad", "speed_error_rad_s")
# the plant's own speed, only where the run has the plant's truth (an in-process simulated rig,
# `--sim`: a rig on a port, even `rigd sim`'s, sends none), and its error against the setpoint
TRUE_SCALARS = ("true_speed_rad_s", "true_speed_error_rad_s")
TWIN_SCALARS = ("tip_radius_m", "verticality_m", "load_torque_Nm")
# the twin's node (Observation.find_node): a point with each shape, empty while there is none,
# and its radius as a scalar for the samples that have one
_NO_POINTS = np.zeros((0, 3))
SERVE_MEMORY_LIMIT = "64MB"      # the live view's backlog for late viewers (~20 min with the 5-link twin)
FLUSH_TIMEOUT_S = 5.0            # a flush of run.rrd takes milliseconds; this long is a stalled disk
STALL_S = 10.0                   # the recording thread comes round every flush_s; this long is a fault
CLOSE_WAIT_S = 10.0              # close() waits this long for the thread to write the last batch
FAULTED_CLOSE_WAIT_S = 2.0       # ... and this long after a storage fault (it may never land)
# No footer in the .rrd files: Rerun's footer is a manifest of every chunk in the file, and its
# file writer holds it in memory until the file is closed, ~1.3 KB a chunk. A batch per entity
# every flush_s is ~165 chunks a second at real time (~0.7 GB an hour; issue 22: `rigd run` grew
# 240 -> 387 MB over an hour at --speedup max). Without it the file is still a whole .rrd that
# rigd export, the plots, the report and the viewer read in order (as a killed run's always
# was); only Rerun's lazy `RrdReader(path).store()` needs one (`.stream()` reads it;
# `rerun rrd optimize` writes a copy with a footer).
FILE_FOOTER = False


class RunRecording:
    def __init__(self, rrd_path: Path, application_id: str = "rigd", serve_port: int | None = None,
                 flush_s: float = 0.1, shape_hz: float = 25.0, serve_memory_limit: str = SERVE_MEMORY_LIMIT,
                 cameras: tuple[str, ...] = (), faults: FaultLatch | None = None, min_free_bytes: int = 0):
        """`cameras`: the names of the run's cameras (a view each in the blueprint); `faults`:
        where storage faults are latched (the run folder's); `min_free_bytes`: less free space
        than this on run.rrd's disk is a fault (checked once a second)."""
        self.application_id = application_id
        self.faults = faults if faults is not None else FaultLatch()
        self.min_free_bytes = min_free_bytes
        self.cameras = tuple(cameras)
        self.recording_id = str(uuid.uuid4())
        self.rrd_path = Path(rrd_path)
        self.serve_memory_limit = serve_memory_limit
        self.rec = self._file_stream()
        self.url = None
        self._served: rr.RecordingStream | None = None
        if serve_port is not None:
            from rigd.record.blueprint import run_blueprint
            # served from this process on loopback, so a viewer can attach at any time, and an
            # absent or slow viewer costs the control loop nothing (memory-capped backlog)
            self._served = rr.RecordingStream(application_id, recording_id=self.recording_id)
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=serve_port, server_memory_limit=serve_memory_limit)
            self._served.set_sinks(server, default_blueprint=run_blueprint(live=True, cameras=self.cameras))
            self.url = server.uri
        self._streams = [s for s in (self.rec, self._served) if s is not None]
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
        self.rotations = 0
        self.beat = time.monotonic()        # the recording thread's last round
        self._broken = False                # its own file failed: nothing more is written
        self._checked = -1e9
        self._geometry: tuple[float, float] | None = None   # (tow radius, line length), from the twin
        self._thread.start()

    def _file_stream(self) -> rr.RecordingStream:
        from rigd.record.blueprint import run_blueprint
        rec = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
        rec.set_sinks(self._file_sink(), default_blueprint=run_blueprint(cameras=self.cameras))
        return rec

    def _file_sink(self) -> rr.FileSink:
        return rr.FileSink(str(self.rrd_path), write_footer=FILE_FOOTER)

    # ---- called from the control thread: cheap, never blocks
    @property
    def fault(self) -> str | None:
        return self.faults.cause

    def stalled(self) -> str | None:
        """A recording thread that has not come round for STALL_S, in words (else None)."""
        late = time.monotonic() - self.beat
        if late > STALL_S and not self._stop.is_set():
            return (f"storage: the recording has not reached {self.rrd_path.name} for {late:.0f} s "
                    "(the disk stalled?)")
        return None

    def _put(self, item) -> None:
        if self._broken:
            return                          # nothing more lands: the run is ending on it
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def rig(self, t: float, speed: float, setpoint: float, duty: float, angle: float,
            true: float | None = None) -> None:
        """`true`: the plant's speed where the run has it (a simulated rig), else None."""
        self._put(("rig", t, time.time(), (speed, setpoint, duty, angle, true)))

    def twin(self, t: float, obs) -> None:
        self._put(("twin", t, time.time(), obs))

    def lag(self, t: float, lag_s: float) -> None:
        """The twin's lag behind the rig (s) at rig time t: /twin/lag_s."""
        self._put(("lag", t, time.time(), lag_s))

    def event(self, t: float, text: str) -> None:
        self._put(("event", t, time.time(), text))

    def link(self, t: float, stats: dict) -> None:
        self._put(("link", t, time.time(), stats))

    def curves(self, t: float, points: list[dict]) -> None:
        """The hold points so far (rigd.record.hold_curves) for the curves view, at time t."""
        self._put(("curves", t, time.time(), [dict(p) for p in points]))

    def camera(self, t: float, name: str, jpeg: bytes | None, size, det, measured, tip3d) -> None:
        """A camera frame's results at rig time t: the compressed image when one is due, the
        detection drawn over it, and the measured tip radius and verticality (and the tip in
        the twin's 3D frame) where the frame gave them."""
        self._put(("camera", t, time.time(), (name, jpeg, size, det, measured, tip3d)))

    def rotate(self, archive: Path, then=None) -> None:
        """Close the current file (its last batch written), rename it to `archive`, and go on in
        a fresh file at the same path; everything queued before this call lands in the old
        one. `then()` runs on the recording thread afterwards (budget, run.json). Never
        lost: a queue too full to take it (the disk has stalled for minutes) is a fault, as the
        control thread never waits for room."""
        try:
            self._q.put_nowait(("rotate", 0.0, 0.0, (Path(archive), then)))
        except queue.Full:
            self.faults.report(f"storage: the recording is {self._q.qsize()} items behind, "
                               f"{self.rrd_path.name} could not be rotated (the disk stalled?)")

    # ---- the recording thread
    def _log(self, entity: str, value) -> None:
        for s in self._streams:
            s.log(entity, value)

    def _run(self) -> None:
        try:
            self._record()
        except BaseException as exc:        # a dead recording thread is a fault, whatever killed it
            self._broken = True
            if isinstance(exc, OSError):
                self.faults.report(describe(exc, f"writing {self.rrd_path.name}"))
            elif isinstance(exc, RuntimeError):     # Rerun's writer gave up (it does not say why)
                self.faults.report(writer_failed(self.rrd_path, exc))
            else:
                self.faults.report(f"recording: the recording thread died ({type(exc).__name__}: {exc})")
            self._stop.wait()               # a live viewer keeps its stream until close()
        finally:
            self._finish()

    def _finish(self) -> None:
        """Flush and close each stream (the file gets its last batch), bounded: on the thread,
        never on the caller's."""
        for s in self._streams:
            try:
                if not (self._broken and s is self.rec):
                    s.flush(timeout_sec=FLUSH_TIMEOUT_S)
                s.disconnect()
            except RuntimeError as exc:
                if s is self.rec:
                    self.faults.report(writer_failed(self.rrd_path, exc))

    def _check(self) -> None:
        """Once a second, on this thread: run.rrd still there, and room left on its disk."""
        now = time.monotonic()
        if now - self._checked < 1.0:
            return
        self._checked = now
        if not self.rrd_path.exists():
            raise FileNotFoundError(errno.ENOENT, f"{self.rrd_path.name} was deleted under the recording")
        free = free_bytes(self.rrd_path.parent)
        if free is not None and free < self.min_free_bytes:
            self.faults.report(f"storage: disk nearly full ({free / 2 ** 20:.0f} MB free at "
                               f"{self.rrd_path.parent}): stopped before the recording fails")

    def _record(self) -> None:
        rig_t, rig_wall, rig_v = [], [], []
        true_t, true_wall, true_v = [], [], []
        twin_t, twin_wall, twin_v = [], [], []
        lag_t, lag_wall, lag_v = [], [], []
        node_t, node_wall, node_v = [], [], []
        batches = ((rig_t, rig_wall, rig_v), (true_t, true_wall, true_v), (twin_t, twin_wall, twin_v),
                   (lag_t, lag_wall, lag_v), (node_t, node_wall, node_v))

        def send():
            self._send("/rig", RIG_SCALARS, rig_t, rig_wall, rig_v)
            self._send("/rig", TRUE_SCALARS, true_t, true_wall, true_v)
            self._send("/twin", TWIN_SCALARS, twin_t, twin_wall, twin_v)
            self._send("/twin", ("lag_s",), lag_t, lag_wall, [[v] for v in lag_v])
            self._send("/twin", ("node_radius_m",), node_t, node_wall, [[v] for v in node_v])
            for batch in batches:
                for lst in batch:
                    lst.clear()

        while True:
            self.beat = time.monotonic()
            self._check()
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
                    speed, setpoint, duty, angle, true = payload
                    rig_t.append(t), rig_wall.append(wall)
                    rig_v.append((speed, setpoint, duty, angle, speed - setpoint))
                    if true is not None:
                        true_t.append(t), true_wall.append(wall), true_v.append((true, true - setpoint))
                elif kind == "lag":
                    lag_t.append(t), lag_wall.append(wall), lag_v.append(payload)
                elif kind == "twin":
                    twin_t.append(t), twin_wall.append(wall)
                    twin_v.append([getattr(payload, k) for k in TWIN_SCALARS])
                    node_r = getattr(payload, "node_radius_m", None)
                    if node_r is not None:
                        node_t.append(t), node_wall.append(wall), node_v.append(node_r)
                    if self._geometry is None:
                        self._log_geometry(payload.polyline_m)
                    if t - self._last_shape >= self._shape_period:
                        self._last_shape = t
                        self._set_time(t, wall)
                        self._log("/twin/tether", rr.LineStrips3D([payload.polyline_m], radii=0.002))
                        self._log("/twin/arm", rr.LineStrips3D([payload.polyline_m[:2]], radii=0.005,
                                                               colors=[[150, 150, 160]]))
                        self._tip_path.append(payload.tip_position_m)
                        self._log("/twin/tip", rr.Points3D(np.asarray(self._tip_path), radii=0.004))
                        node = getattr(payload, "node_position_m", None)
                        self._log("/twin/node", rr.Points3D(_NO_POINTS if node is None else [node],
                                                            radii=0.005, colors=[[250, 200, 40]]))
                elif kind == "event":
                    self._set_time(t, wall)
                    self._log("/rig/events", rr.TextLog(payload))
                elif kind == "link":
                    self._set_time(t, wall)
                    for k, v in payload.items():
                        if isinstance(v, (int, float)) and not isinstance(v, bool):
                            self._log(f"/rig/link/{k}", rr.Scalars(float(v)))
                elif kind == "curves":
                    self._set_time(t, wall)
                    self._log_curves(payload)
                elif kind == "camera":
                    self._set_time(t, wall)
                    self._log_camera(*payload)
                elif kind == "rotate":
                    send()
                    self._rotate(*payload)
            send()
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)     # a full disk shows here
            if stopping:
                return

    def _log_camera(self, name: str, jpeg, size, det, measured, tip3d) -> None:
        from rigd.record.blueprint import MEASURED_ROOT, MEASURED_TIP, camera_entity
        root = camera_entity(name)
        if jpeg is not None:
            self._log(f"{root}/image", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
        tip = [] if det.tip_px is None else [det.tip_px]
        self._log(f"{root}/image/tip", rr.Points2D(tip, radii=4.0, colors=[[255, 220, 0]],
                                                    labels=[det.tip_from] if tip else None))
        self._log(f"{root}/image/line", rr.Points2D(det.line_px, radii=0.7, colors=[[0, 200, 0]]))
        if measured is not None:
            self._log(f"{MEASURED_ROOT}/tip_radius_m", rr.Scalars(measured[0]))
            self._log(f"{MEASURED_ROOT}/verticality_m", rr.Scalars(measured[1]))
        if tip3d is not None:
            self._log(MEASURED_TIP, rr.Points3D([tip3d], radii=0.008, colors=[[230, 40, 40]]))

    def _log_geometry(self, polyline) -> None:
        """Static, once, from the twin's first shape (axis, tow point, link ends): the axis of
        rotation, and a 0.5 m scale bar with 0.1 m ticks on the ground grid's plane."""
        from rigd.record.blueprint import GRID_SPACING_M, ground_z
        p = np.asarray(polyline, dtype=float)
        tow_radius = float(np.hypot(*p[1, :2]))
        length = float(np.linalg.norm(np.diff(p[1:], axis=0), axis=1).sum())
        self._geometry = (tow_radius, length)
        z0 = ground_z(length)
        for s in self._streams:
            s.log("/twin", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            s.log("/twin/axis", rr.LineStrips3D([[[0, 0, 0.1 * length], [0, 0, z0]]], radii=0.0015,
                                                colors=[[90, 90, 90]], labels=["axis"]), static=True)
            x0, y0, bar = -0.25, -(tow_radius + 0.5 * length), 0.5
            ticks = [[[x0 + k * GRID_SPACING_M, y0, z0], [x0 + k * GRID_SPACING_M, y0 + 0.03, z0]]
                     for k in range(int(round(bar / GRID_SPACING_M)) + 1)]
            s.log("/twin/scale", rr.LineStrips3D([[[x0, y0, z0], [x0 + bar, y0, z0]], *ticks], radii=0.003,
                                                 colors=[[230, 140, 20]], labels=["0.5 m (ticks and grid 0.1 m)"]
                                                 + [""] * len(ticks)), static=True)

    def _log_curves(self, points: list[dict]) -> None:
        """Tip radius and verticality against speed as 2D points (x: CURVE_X_PER_RAD_S per
        rad/s, y: centimetres, up; rerun's 2D y runs down, hence the sign), each labelled with
        its figures, over axes with ticks (5 rad/s, 10 cm)."""
        from rigd.record.blueprint import CURVE_X_PER_RAD_S, CURVES
        xs = [p["speed_rad_s"] * CURVE_X_PER_RAD_S for p in points]
        for q, colour, short in (("tip_radius_m", [31, 95, 191], "Rd"), ("verticality_m", [217, 72, 15], "h")):
            pos = [[x, -100.0 * p[q]] for x, p in zip(xs, points)]
            labels = [f"{p['speed_rad_s']:.2f} rad/s: {short} {100 * p[q]:.1f} cm" for p in points]
            self._log(f"{CURVES}/{q}", rr.Points2D(pos, radii=1.2, colors=[colour], labels=labels))
        top_w = 5 * (int(max(p["speed_rad_s"] for p in points) / 5) + 1)
        top_cm = 10 * (int(max(100 * max(p["tip_radius_m"], p["verticality_m"]) for p in points) / 10) + 1)
        strips = [[[0, 0], [top_w * CURVE_X_PER_RAD_S, 0]], [[0, 0], [0, -top_cm]]]
        strips += [[[w * CURVE_X_PER_RAD_S, 0], [w * CURVE_X_PER_RAD_S, 2]] for w in range(5, top_w + 1, 5)]
        strips += [[[0, -c], [-2, -c]] for c in range(10, top_cm + 1, 10)]
        labels = ["rad/s", "cm"] + [f"{w}" for w in range(5, top_w + 1, 5)] + [f"{c}" for c in range(10, top_cm + 1, 10)]
        self._log(f"{CURVES}/axes", rr.LineStrips2D(strips, radii=0.3, colors=[[120, 120, 120]], labels=labels))

    def _rotate(self, archive: Path, then) -> None:
        # One stream for life, its file sink replaced: a new RecordingStream per segment, or
        # a default blueprint per set_sinks, leaks ~0.4-1 MB each in rerun-sdk 0.41 (so
        # only the first segment carries the blueprint; blueprint.rbl in the folder has it).
        # The open file is renamed first; the replaced sink closes it.
        self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        try:
            os.replace(self.rrd_path, archive)
        except OSError as exc:
            self._broken = True
            self.faults.report(describe(exc, f"renaming {self.rrd_path.name} to {archive.name}"))
            raise
        self.rec.set_sinks(self._file_sink())
        self.rotations += 1
        if then is not None:
            try:
                then()
            except OSError as exc:           # removing old segments: the budget cannot hold
                self.faults.report(describe(exc, "removing old segments"))
            except Exception as exc:         # other housekeeping must never stop the recording
                self._set_time(0.0, time.time())
                self.rec.log("/rig/events", rr.TextLog(f"recording housekeeping failed: {exc}"))

    def _set_time(self, t: float, wall: float) -> None:
        for s in self._streams:
            s.set_time("time", duration=t)
            s.set_time("wall", timestamp=wall)

    def _send(self, root, names, t, wall, values) -> None:
        if not t:
            return
        arr = np.asarray(values, dtype=float)
        index = [duration_column("time", t), timestamp_column("wall", wall)]
        for i, name in enumerate(names):
            cols = rr.Scalars.columns(scalars=arr[:, i])
            for s in self._streams:
                s.send_columns(f"{root}/{name}", indexes=index, columns=cols)

    def close(self) -> None:
        """Never raises: the thread writes what is queued and closes the streams (the .rrd
        gets its last batch); one that does not finish within CLOSE_WAIT_S is a fault."""
        # No second blueprint at close (to carry the run's end as the time selection): in
        # rerun 0.41's web viewer a file with two blueprint stores opened on the welcome page
        # (tests/test_viewer_browser.py), so the file keeps the one it was opened with (paused).
        self._stop.set()
        wait = CLOSE_WAIT_S if self.faults.cause is None else FAULTED_CLOSE_WAIT_S
        self._thread.join(wait)
        if self._thread.is_alive():
            self.faults.report(f"storage: the recording did not finish writing {self.rrd_path.name} "
                               f"within {wait:g} s")
            # stuck inside Rerun (its disconnect can hang for good once the disk has filled):
            # Rerun's own shutdown at exit would wait on the same stream, and the process
            # would never end
            atexit.unregister(rr.rerun_shutdown)
