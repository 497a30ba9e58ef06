"""Cameras in a run: frames on the rig's clock, detections, the measured tip beside the twin
in the recording, a time series in the run folder, and per hold a fit in run.json.

Two clocks, as the runner has (rigd.service.runner): in virtual time (`--sim`) a camera is
polled from the control loop at its frame rate of device time, so a run is deterministic
(the loop's clock stands still meanwhile: nothing there can be late). In real time each
camera has a capture process (rigd.camera.capture_process; a thread, rigd.camera.capture, for
a source no other process can open) that detects as it captures; the control
thread only drains results and does arithmetic, and everything slower (the running phase
fit, a hold's fit, the CSV) happens on a worker thread, so nothing a camera does holds up a
control tick. A camera that fails is an event; the run goes on.
"""
from __future__ import annotations

import csv
import math
import queue
import threading
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rigd.camera.detect import Detection, DetectSettings, detect
from rigd.camera.measure import ArmPhase, TipFit, TipSample, fit_circle, tips_in_plane, triangulate

PHASE_WINDOW_S = 2.0          # the running phase fit for per-frame values: the last 2 s ...
PHASE_EVERY_S = 1.0           # ... refitted once a second
PHASE_MAX_SAMPLES = 120       # ... on at most this many of them (a fit's cost grows with them)
HOLD_MAX_SAMPLES = 600        # a hold's fit: an even sample of at most this many detections
SETTLED_FRACTION = 0.5        # a hold's measurement: its settled last half (as the curves use)
KEEP_SAMPLES = 40_000         # detections kept for the holds' fits: ~11 min of 2 cameras at 30 fps
PAIR_S = 0.004                # two cameras' frames this close in time are triangulated, the
                              # earlier ray turned with the whirl by the arm's speed times the gap
# one camera's per-frame values hold in steady whirl only (the phase is the running fit's):
STEADY_SPEED_FRAC = 0.01      # ... the arm within 1 % of the speed the fit was made at
STEADY_RMS_PX = 2.5           # ... and the fit itself good (a changing line fits badly)
MAX_HOLD_RMS_PX = 3.0         # a hold's fit worse than this is no measurement (a wrong calibration,
                              # a line that was not steady): its figures are kept, flagged
CSV_QUEUE = 10_000            # camera.csv rows waiting for the disk; past it rows are dropped, counted


@dataclass
class CameraChannel:
    name: str
    source: object                              # a rigd.camera.frames.FrameSource
    calibration: object | None                  # rigd.camera.calibration.CameraCalibration
    detect_settings: DetectSettings = field(default_factory=DetectSettings)
    truth: object | None = None                 # rendered: () -> polyline (m) of the line drawn
    next_t: float = 0.0
    capture: object | None = None               # real time: its CaptureProcess (or CaptureThread)
    frames: int = 0
    detected: int = 0
    failed_frames: int = 0                      # detection raised on them
    error: str | None = None
    error_t: float | None = None                # when it stopped (MCU clock, s)


@dataclass(frozen=True)
class _Running:
    fit: TipFit
    speed_rad_s: float                          # the arm's speed when it was made


class CameraRun:
    def __init__(self, channels: list[CameraChannel], realtime: bool, folder: Path | None = None,
                 recording=None, timeline=None, markers: int = 1, marker_angle_rad: float = 0.0,
                 image_hz: float = 2.0, jpeg_quality: int = 70, on_event=None, mcu_clock=None):
        """`timeline(t_mcu)`: the recording's time for an MCU time; `on_event(t_mcu, text)`
        records an event (a camera that stops; called on the control thread); `image_hz`:
        images to the recording per camera per second (compressed as JPEG); every frame is
        detected. `marker_angle_rad`: the arm's angle in the rig's frame when the tach's marker
        passes (0: the arm along +x)."""
        self.channels = channels
        self.realtime = realtime
        self.recording = recording
        self.timeline = timeline or (lambda t: t)
        self.phase = ArmPhase(markers)
        self.marker_angle = marker_angle_rad
        self.image_period = 1.0 / image_hz if image_hz > 0 else math.inf
        self.jpeg_quality = jpeg_quality
        self.on_event = on_event
        self.mcu_clock = mcu_clock
        self.samples: deque[TipSample] = deque(maxlen=KEEP_SAMPLES)
        self._truth: deque[tuple[float, float, float]] = deque(maxlen=KEEP_SAMPLES)   # (t, r, h)
        self._running: _Running | None = None
        self._fit_t = -math.inf
        self._lock = threading.Lock()
        self._last_image: dict[str, float] = {}
        self._recent: dict[str, tuple[float, tuple]] = {}      # name -> (t, tip px): pairing
        self._stops: queue.SimpleQueue = queue.SimpleQueue()   # (channel, reason) from capture threads
        self._t = 0.0
        self.csv_dropped = 0
        self._rows: queue.Queue | None = None
        self._pending: list[tuple[threading.Thread, dict]] = []   # holds' fits still running
        self._refit: threading.Thread | None = None
        self._writer: threading.Thread | None = None
        if folder is not None:
            self._rows = queue.Queue(maxsize=CSV_QUEUE)
            self._writer = threading.Thread(target=self._write_csv, args=(Path(folder) / "camera.csv",),
                                            name="rigd-camera-csv", daemon=True)
            self._writer.start()

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        if not self.realtime:
            return
        from rigd import realtime
        from rigd.camera.capture import CaptureThread
        from rigd.camera.capture_process import CaptureProcess, source_spec
        # the capture thread holds the interpreter lock while it detects: at nice +10 beside
        # busy programs it was pushed aside holding it, and the real-time loop waited 237 ms
        # (bench/bench_load.py, 4 busy loops). A loop at real-time priority needs no such help
        nice = None if realtime.permitted() else 10
        image_period = self.image_period if self.recording is not None else math.inf
        for ch in self.channels:
            on_stop = lambda reason, ch=ch: self._stops.put((ch, reason))    # noqa: E731
            if source_spec(ch.source) is not None:
                # a process of its own, for the GIL: a capture thread sharing it kept the FIFO
                # loop's p99 tick lateness at 10 ms against 5.5 ms with no camera (bench_load --load 4).
                # Nice 0 beside a FIFO loop: below rigd's lock holders at -10 (at -10 itself p99 17 ms,
                # one run), while +10 starved it to 1.3 fps beside the 4 busy loops (nice 0: 3-7) for
                # no p99 difference measurable on this shared machine; +10 beside a loop that is not FIFO
                ch.capture = CaptureProcess(ch.source, ch.detect_settings, image_period, self.jpeg_quality,
                                            on_stop=on_stop, start=False, nice=10 if nice else 0)
            else:
                ch.capture = CaptureThread(ch.source, process=self._processor(ch), start=False, nice=nice,
                                           on_stop=on_stop)
            ch.capture.start()

    def _processor(self, ch: CameraChannel):
        settings = ch.detect_settings

        def process(frame):
            det = detect(frame.image, settings)
            jpeg = self._maybe_jpeg(ch.name, frame.host_s, frame.image)
            return det, jpeg
        return process

    def _stopped(self, ch: CameraChannel, reason: str) -> None:
        """On the control thread: the camera is out of the run, and the run says so."""
        if ch.error:
            return
        ch.error, ch.error_t = reason, self._t
        for prefix in (f"camera {ch.name} stopped: ", f"camera {ch.name}: ", f"camera {ch.name} "):
            if reason.startswith(prefix):         # the source's own message names it already
                reason = ("it " if prefix.endswith(" ") and not prefix.endswith(": ") else "") + reason[len(prefix):]
                break
        if self.on_event:
            self.on_event(self._t, f"camera {ch.name} stopped: {reason}; the run goes on without it")

    def close(self) -> dict:
        """Stop the cameras, finish the holds' fits and the CSV; the cameras' figures."""
        for ch in self.channels:
            try:
                if ch.capture is not None:
                    ch.capture.stop()
                    self._poll(ch, self._t, None)          # what it had captured still counts
                else:
                    ch.source.close()
            except Exception:
                pass
        for thread, _ in self._pending:
            thread.join(30)
        if self._refit is not None:
            self._refit.join(10)
        if self._rows is not None:
            self._rows.put(None)
            self._writer.join(10)
        out = {}
        for ch in self.channels:
            st = {"frames": ch.frames, "detected": ch.detected, "calibrated": ch.calibration is not None}
            if ch.failed_frames:
                st["detection_failed"] = ch.failed_frames
            if ch.capture is not None:
                st.update({k: v for k, v in ch.capture.stats().items() if k not in st})
            if ch.error:
                st["error"] = ch.error
                st["stopped_at_s"] = round(self.timeline(ch.error_t), 3)
            if self.csv_dropped:
                st["csv_rows_dropped"] = self.csv_dropped
            out[ch.name] = st
        return out

    def clock_summary(self) -> dict | None:
        """The host-to-MCU clock mapping as it stands (real time only)."""
        return self.mcu_clock.offset() if self.mcu_clock is not None else None

    def _write_csv(self, path: Path) -> None:
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["t_s", "t_uncertainty_s", "camera", "tip_x_px", "tip_y_px", "tip_from", "arm_angle_rad",
                        "tip_radius_m", "verticality_m", "method", "truth_tip_radius_m", "truth_verticality_m"])
            while True:
                row = self._rows.get()
                if row is None:
                    return
                w.writerow(row)

    # ------------------------------------------------------------------ the control thread
    def on_tick(self, t_mcu: float, telemetry, twin_angle_rad: float | None = None,
                telemetry_host_s: float | None = None) -> None:
        """Once per control tick: the tach's edges into the arm's phase; in virtual time the
        cameras due are read; in real time what the capture threads have is drained. A
        camera's failure here is that camera's end, never the run's."""
        self._t = t_mcu
        if telemetry is not None:
            self.phase.observe(telemetry)
            if self.mcu_clock is not None and telemetry_host_s is not None:
                self.mcu_clock.observe(telemetry_host_s, telemetry.time_us / 1e6)
        while not self._stops.empty():
            ch, reason = self._stops.get()
            try:
                self._poll(ch, t_mcu, None)            # what it captured before it stopped counts
            except Exception:
                pass
            self._stopped(ch, reason)
        twin_offset = None
        if twin_angle_rad is not None:
            arm_now = self.phase.angle_at(t_mcu)
            if arm_now is not None:                # the twin's arm angle minus the tach's, now
                twin_offset = twin_angle_rad - (arm_now + self.marker_angle)
        for ch in self.channels:
            if ch.error:
                continue
            try:
                self._poll(ch, t_mcu, twin_offset)
            except Exception as exc:               # detection, a calibration, the recording
                self._stopped(ch, f"{type(exc).__name__}: {exc}")
        self._maybe_refit(t_mcu)

    def _poll(self, ch: CameraChannel, t_mcu: float, twin_offset) -> None:
        if ch.capture is None:
            if t_mcu + 1e-9 < ch.next_t:
                return
            ch.next_t = max(ch.next_t + 1.0 / ch.source.fps, t_mcu)
            frame = ch.source.read()
            if frame is None:
                self._stopped(ch, "no more frames")
                return
            # virtual time: the frame is taken at this tick, whatever a replay's stamp says
            det = detect(frame.image, ch.detect_settings)
            jpeg = self._maybe_jpeg(ch.name, t_mcu, frame.image)
            truth = ch.truth() if ch.truth else None
            self._take(ch, frame, det, jpeg, t_mcu, 0.0, twin_offset, truth)
            return
        for frame, result in ch.capture.get_all():
            if result is None:                     # detection raised on it (counted by the thread)
                ch.failed_frames += 1
                continue
            det, jpeg = result
            if self.mcu_clock is None:
                continue
            t, unc = self.mcu_clock.to_mcu(frame.host_s)
            if not math.isfinite(t):               # no telemetry yet: no place on the rig's clock
                continue
            self._take(ch, frame, det, jpeg, t, unc, twin_offset, None)

    def _maybe_jpeg(self, name: str, t: float, image) -> bytes | None:
        if self.recording is None or t - self._last_image.get(name, -math.inf) < self.image_period:
            return None
        import cv2
        self._last_image[name] = t
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        return buf.tobytes() if ok else None

    def _take(self, ch: CameraChannel, frame, det: Detection, jpeg, t: float, unc: float,
              twin_offset: float | None, truth_polyline) -> None:
        ch.frames += 1
        arm = self.phase.angle_at(t)
        values, method = None, None
        if det.found:
            ch.detected += 1
        if det.found and arm is not None:
            arm += self.marker_angle
            sample = TipSample(ch.name, t, unc, det.tip_px, arm)
            with self._lock:
                self.samples.append(sample)
            values, method = self._per_frame(ch, sample)
        truth = None
        if truth_polyline is not None:
            tip = np.asarray(truth_polyline)[-1]
            truth = (float(math.hypot(tip[0], tip[1])), float(-tip[2]))
            self._truth.append((t, *truth))
        if self._rows is not None:
            row = [f"{t:.6f}", f"{unc:.6f}", ch.name,
                   *(f"{v:.3f}" for v in (det.tip_px or (math.nan, math.nan))), det.tip_from or "",
                   "" if arm is None else f"{arm:.6f}",
                   *(("", "") if values is None else (f"{values[0]:.6f}", f"{values[1]:.6f}")),
                   method or "", *(("", "") if truth is None else (f"{truth[0]:.6f}", f"{truth[1]:.6f}"))]
            try:
                self._rows.put_nowait(row)
            except queue.Full:                     # the disk is behind: never wait on it here
                self.csv_dropped += 1
        if self.recording is not None:
            tip3d = None
            running = self._running
            if values is not None and twin_offset is not None and running is not None:
                # the frame's own tip azimuth, in the twin's frame (whose arm angle is the observer's)
                psi = arm + running.fit.phase_rad + twin_offset
                tip3d = (values[0] * math.cos(psi), values[0] * math.sin(psi), -values[1])
            self.recording.camera(self.timeline(t), ch.name, jpeg, frame.image_shape[1::-1], det, values, tip3d)

    def _per_frame(self, ch: CameraChannel, sample: TipSample):
        """(tip radius, verticality) of this frame, and how: triangulated with another camera's
        frame of the same instant, or in the half-plane at the fitted phase."""
        if ch.calibration is None:
            return None, None
        for other, (t, px) in self._recent.items():
            cal = next((c.calibration for c in self.channels if c.name == other), None)
            if other != ch.name and cal is not None and abs(t - sample.t_s) <= PAIR_S:
                w = self.phase.speed_at(sample.t_s)
                if w is None:
                    continue
                # steady whirl turns the tip by w * dt between the two frames: turn the other
                # camera with it, and both rays meet at this frame's tip
                p = triangulate([ch.calibration, cal], [sample.tip_px, px], [0.0, w * (sample.t_s - t)])
                self._recent[ch.name] = (sample.t_s, sample.tip_px)
                return (float(math.hypot(p[0], p[1])), float(-p[2])), "triangulated"
        self._recent[ch.name] = (sample.t_s, sample.tip_px)
        running, w = self._running, self.phase.speed_at(sample.t_s)
        if running is None or w is None or running.fit.rms_px > STEADY_RMS_PX \
                or abs(w - running.speed_rad_s) > STEADY_SPEED_FRAC * running.speed_rad_s:
            return None, None
        hit = tips_in_plane(ch.calibration, [sample.tip_px], [sample.arm_angle_rad + running.fit.phase_rad])[0]
        return (tuple(hit), "plane") if np.isfinite(hit).all() else (None, None)

    def _calibrations(self) -> dict:
        return {c.name: c.calibration for c in self.channels if c.calibration is not None}

    def _maybe_refit(self, t: float) -> None:
        if t - self._fit_t < PHASE_EVERY_S or (self._refit is not None and self._refit.is_alive()):
            return
        self._fit_t = t
        with self._lock:
            window = [s for s in self.samples if s.t_s >= t - PHASE_WINDOW_S]
        cals = self._calibrations()
        if len(window) < 8 or not cals:
            return
        window = _even(window, PHASE_MAX_SAMPLES)
        speed, previous = self.phase.speed_at(t), self._running

        def work():
            guess = (previous.fit.tip_radius_m, -previous.fit.verticality_m, previous.fit.phase_rad) \
                if previous else None
            fit = fit_circle(window, cals, guess)
            if fit is not None and speed is not None:
                self._running = _Running(fit, speed)      # one assignment: readers see all or none
        if not self.realtime:
            work()
            return
        # off the control thread (~10-40 ms of scipy; the GIL is shared, so kept small)
        self._refit = threading.Thread(target=work, name="rigd-camera-fit", daemon=True)
        self._refit.start()

    # ------------------------------------------------------------------ per hold
    def hold_result(self, t0: float, t1: float) -> dict:
        """The measurement over a hold's settled part (its last half): the fit's (r, h) with
        1-sigma uncertainties, the per-frame spread, and (rendered cameras) the truth. In real
        time the fit runs on a worker thread and fills the returned dict in place (`pending`
        until it has; close() waits for it)."""
        a = t1 - SETTLED_FRACTION * (t1 - t0)
        with self._lock:
            window = [s for s in self.samples if a <= s.t_s <= t1]
        truth = np.array([(r, h) for t, r, h in list(self._truth) if a <= t <= t1])
        out: dict = {"from_s": round(a, 6), "to_s": round(t1, 6)}
        cals = self._calibrations()
        running = self._running

        seen = {c.name: (c.frames, c.detected, c.error, c.error_t) for c in self.channels}
        timeline = self.timeline

        def work():
            result = _hold_fit(window, cals, running, truth)
            if result.get("measured") is False and not window:
                result["reason"] = _why_none(seen, a, timeline) or result["reason"]
            out.update(result)
            out.pop("pending", None)
        if not self.realtime:
            work()
            return out
        out["pending"] = True
        thread = threading.Thread(target=work, name="rigd-camera-hold", daemon=True)
        self._pending = [(th, d) for th, d in self._pending if th.is_alive()] + [(thread, out)]
        thread.start()
        return out


def _even(samples: list, n: int) -> list:
    """An even sample of at most n items, in order."""
    if len(samples) <= n:
        return samples
    idx = np.linspace(0, len(samples) - 1, n).round().astype(int)
    return [samples[i] for i in idx]


def _why_none(seen: dict, t0: float, timeline) -> str | None:
    """Why a hold had no detections: cameras that had stopped, or that saw no tip."""
    why = []
    for name, (frames, detected, error, error_t) in seen.items():
        if error and error_t is not None and error_t <= t0:
            why.append(f"camera {name} had stopped at {timeline(error_t):.2f} s ({error})")
        elif frames and not detected:
            why.append(f"camera {name} found no tip in any of its {frames} frames so far")
    return "; ".join(why) or None


def _hold_fit(window: list[TipSample], cals: dict, running: _Running | None, truth: np.ndarray) -> dict:
    frames = len(window)
    if not cals:
        return {"frames": frames, "measured": False, "reason": "no calibrated camera"}
    used = _even(window, HOLD_MAX_SAMPLES)
    guess = (running.fit.tip_radius_m, -running.fit.verticality_m, running.fit.phase_rad) if running else None
    fit = fit_circle(used, cals, guess)
    if fit is None:
        return {"frames": frames, "measured": False, "reason": "fewer than 8 detections with the arm's angle"}
    out = {"measured": fit.rms_px <= MAX_HOLD_RMS_PX, **fit.as_dict(), "frames": frames}
    if not out["measured"]:
        out["reason"] = (f"the fit's RMS is {fit.rms_px:.1f} px (over {MAX_HOLD_RMS_PX:g}): a calibration that "
                         "is not this camera's, or a line that was not in steady whirl")
    if len(used) < frames:
        out["frames_fitted"] = len(used)
    by_cam: dict[str, list[TipSample]] = {}
    for s in used:
        by_cam.setdefault(s.camera, []).append(s)
    per = np.vstack([tips_in_plane(cals[c], [s.tip_px for s in v], [s.arm_angle_rad + fit.phase_rad for s in v])
                     for c, v in by_cam.items() if c in cals])
    per = per[np.isfinite(per).all(axis=1)]
    if len(per) >= 2:
        out["tip_radius_sd_m"] = float(np.std(per[:, 0], ddof=1))
        out["verticality_sd_m"] = float(np.std(per[:, 1], ddof=1))
    if len(truth):
        out["truth_tip_radius_m"] = float(truth[:, 0].mean())
        out["truth_verticality_m"] = float(truth[:, 1].mean())
    return out
