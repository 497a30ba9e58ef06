"""Cameras in a run: frames on the rig's clock, detections, the measured tip beside the twin
in the recording, a time series in the run folder, and per hold a fit in run.json.

Two clocks, as the runner has (rigd.service.runner): in virtual time (`--sim`) a rendered
camera is polled from the control loop at its frame rate of device time, so a run is
deterministic; in real time each camera has a capture thread (rigd.camera.capture) that
detects as it captures, and the control thread only drains results, so nothing a camera
does can hold up a control tick. A camera that fails is an event; the run goes on.
"""
from __future__ import annotations

import csv
import math
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rigd.camera.detect import Detection, DetectSettings, detect
from rigd.camera.measure import ArmPhase, TipFit, TipSample, fit_circle, tip_in_plane, triangulate

PHASE_WINDOW_S = 4.0          # the running phase fit for per-frame values: the last 4 s ...
PHASE_EVERY_S = 1.0           # ... refitted once a second
SETTLED_FRACTION = 0.5        # a hold's measurement: its settled last half (as the curves use)
PAIR_S = 0.004                # two cameras' frames this close in time are triangulated
# one camera's per-frame values hold in steady whirl only (the phase is the running fit's):
STEADY_SPEED_FRAC = 0.01      # ... the arm within 1 % of the speed the fit was made at
STEADY_RMS_PX = 1.5           # ... and the fit itself good (a changing line fits badly)


@dataclass
class CameraChannel:
    name: str
    source: object                              # a rigd.camera.frames.FrameSource
    calibration: object | None                  # rigd.camera.calibration.CameraCalibration
    detect_settings: DetectSettings = field(default_factory=DetectSettings)
    truth: object | None = None                 # rendered: () -> polyline (m) of the line drawn
    next_t: float = 0.0
    capture: object | None = None               # real time: its CaptureThread
    frames: int = 0
    detected: int = 0
    error: str | None = None


class CameraRun:
    def __init__(self, channels: list[CameraChannel], realtime: bool, folder: Path | None = None,
                 recording=None, timeline=None, markers: int = 1, marker_angle_rad: float = 0.0,
                 image_hz: float = 2.0, jpeg_quality: int = 70, on_event=None, mcu_clock=None):
        """`timeline(t_mcu)`: the recording's time for an MCU time; `on_event(t_mcu, text)`
        records an event (a camera that stops); `image_hz`: images to the recording per
        camera per second (compressed as JPEG); every frame is detected."""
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
        self.samples: list[TipSample] = []
        self._truth: list[tuple[float, float, float]] = []      # (t, tip radius, verticality)
        self._fit: TipFit | None = None
        self._fit_speed: float | None = None    # the arm's speed when the running fit was made
        self._fit_t = -math.inf
        self._fitting = False
        self._lock = threading.Lock()
        self._last_image: dict[str, float] = {}
        self._recent: dict[str, tuple[float, tuple]] = {}      # name -> (t, tip px): pairing
        self._t = 0.0
        self._csv = None
        if folder is not None:
            fh = open(Path(folder) / "camera.csv", "w", newline="", buffering=1)
            self._csv = (fh, csv.writer(fh))
            self._csv[1].writerow(["t_s", "camera", "tip_x_px", "tip_y_px", "tip_from", "arm_angle_rad",
                                   "tip_radius_m", "verticality_m", "method", "truth_tip_radius_m",
                                   "truth_verticality_m"])

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        if not self.realtime:
            return
        from rigd.camera.capture import CaptureThread
        for ch in self.channels:
            ch.capture = CaptureThread(ch.source, process=self._processor(ch),
                                       on_stop=lambda reason, ch=ch: self._stopped(ch, reason))
            getattr(ch.capture, "start", lambda: None)()

    def _processor(self, ch: CameraChannel):
        settings = ch.detect_settings

        def process(frame):
            det = detect(frame.image, settings)
            jpeg = self._maybe_jpeg(ch.name, frame.host_s, frame.image)
            return det, jpeg
        return process

    def _stopped(self, ch: CameraChannel, reason: str) -> None:
        ch.error = reason
        prefix = f"camera {ch.name} "
        if reason.startswith(prefix):             # the source's own message names it already
            reason = "it " + reason[len(prefix):]
        if self.on_event:
            self.on_event(self._t, f"camera {ch.name} stopped: {reason}; the run goes on without it")

    def close(self) -> dict:
        for ch in self.channels:
            if ch.capture is not None:
                ch.capture.stop()
            else:
                try:
                    ch.source.close()
                except Exception:
                    pass
        if self._csv:
            self._csv[0].close()
        out = {}
        for ch in self.channels:
            st = {"frames": ch.frames, "detected": ch.detected,
                  "calibrated": ch.calibration is not None}
            if ch.capture is not None:
                st.update({k: v for k, v in ch.capture.stats().items() if k not in st})
            if ch.error:
                st["error"] = ch.error
            out[ch.name] = st
        return out

    # ------------------------------------------------------------------ the control thread
    def on_tick(self, t_mcu: float, telemetry, twin_angle_rad: float | None = None,
                telemetry_host_s: float | None = None) -> None:
        """Once per control tick: the tach's edges into the arm's phase; in virtual time the
        cameras due are read; in real time what the capture threads have is drained."""
        self._t = t_mcu
        if telemetry is not None:
            self.phase.observe(telemetry)
            if self.mcu_clock is not None and telemetry_host_s is not None:
                self.mcu_clock.observe(telemetry_host_s, telemetry.time_us / 1e6)
        for ch in self.channels:
            if ch.error:
                continue
            if ch.capture is None:
                if t_mcu + 1e-9 < ch.next_t:
                    continue
                ch.next_t = max(ch.next_t + 1.0 / ch.source.fps, t_mcu)
                try:
                    frame = ch.source.read()
                except Exception as exc:           # a camera failing is an event, never the run's end
                    self._stopped(ch, str(exc))
                    continue
                if frame is None:
                    self._stopped(ch, "no more frames")
                    continue
                # virtual time: the frame is taken at this tick, whatever a replay's stamp says
                det = detect(frame.image, ch.detect_settings)
                jpeg = self._maybe_jpeg(ch.name, t_mcu, frame.image)
                truth = ch.truth() if ch.truth else None
                self._take(ch, frame, det, jpeg, t_mcu, 0.0, twin_angle_rad, truth)
            else:
                for frame, (det, jpeg) in ch.capture.get_all():
                    if self.mcu_clock is None:
                        continue
                    t, unc = self.mcu_clock.to_mcu(frame.host_s)
                    if not math.isfinite(t):       # no telemetry yet: no place on the rig's clock
                        continue
                    self._take(ch, frame, det, jpeg, t, unc, twin_angle_rad, None)
        self._maybe_refit(t_mcu)

    def _maybe_jpeg(self, name: str, t: float, image) -> bytes | None:
        if self.recording is None or t - self._last_image.get(name, -math.inf) < self.image_period:
            return None
        import cv2
        self._last_image[name] = t
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        return buf.tobytes() if ok else None

    def _take(self, ch: CameraChannel, frame, det: Detection, jpeg, t: float, unc: float,
              twin_angle: float | None, truth_polyline) -> None:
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
        if self._csv:
            self._csv[1].writerow([f"{t:.6f}", ch.name,
                                   *(f"{v:.3f}" for v in (det.tip_px or (math.nan, math.nan))), det.tip_from or "",
                                   "" if arm is None else f"{arm:.6f}",
                                   *(("", "") if values is None else (f"{values[0]:.6f}", f"{values[1]:.6f}")),
                                   method or "", *(("", "") if truth is None else (f"{truth[0]:.6f}", f"{truth[1]:.6f}"))])
        if self.recording is not None:
            tip3d = None
            if values is not None and twin_angle is not None and self._fit is not None:
                psi = twin_angle + self._fit.phase_rad + self.marker_angle
                tip3d = (values[0] * math.cos(psi), values[0] * math.sin(psi), -values[1])
            self.recording.camera(self.timeline(t), ch.name, jpeg, frame.image.shape[1::-1], det, values, tip3d)

    def _per_frame(self, ch: CameraChannel, sample: TipSample):
        """(tip radius, verticality) of this frame, and how: triangulated with another camera's
        frame at the same instant, or in the half-plane at the fitted phase."""
        if ch.calibration is None:
            return None, None
        for other, (t, px) in self._recent.items():
            cal = next((c.calibration for c in self.channels if c.name == other), None)
            if other != ch.name and cal is not None and abs(t - sample.t_s) <= PAIR_S:
                p = triangulate([ch.calibration, cal], [sample.tip_px, px])
                self._recent[ch.name] = (sample.t_s, sample.tip_px)
                return (float(math.hypot(p[0], p[1])), float(-p[2])), "triangulated"
        self._recent[ch.name] = (sample.t_s, sample.tip_px)
        fit, w_fit, w = self._fit, self._fit_speed, self.phase.speed_at(sample.t_s)
        if fit is None or w_fit is None or w is None or fit.rms_px > STEADY_RMS_PX \
                or abs(w - w_fit) > STEADY_SPEED_FRAC * w_fit:
            return None, None
        hit = tip_in_plane(ch.calibration, sample.tip_px, sample.arm_angle_rad + self._fit.phase_rad)
        return (hit, "plane") if hit else (None, None)

    def _maybe_refit(self, t: float) -> None:
        if t - self._fit_t < PHASE_EVERY_S or self._fitting:
            return
        self._fit_t = t
        with self._lock:
            window = [s for s in self.samples[-2000:] if s.t_s >= t - PHASE_WINDOW_S]
        cals = {c.name: c.calibration for c in self.channels if c.calibration is not None}
        if len(window) < 8 or not cals:
            return
        speed = self.phase.speed_at(t)

        def work():
            fit = fit_circle(window, cals, self._guess())
            if fit is not None:
                self._fit, self._fit_speed = fit, speed
        if not self.realtime:
            work()
            return

        def background():                         # off the control thread: ~10-100 ms of scipy
            try:
                work()
            finally:
                self._fitting = False
        self._fitting = True
        threading.Thread(target=background, name="rigd-camera-fit", daemon=True).start()

    def _guess(self):
        f = self._fit
        return (f.tip_radius_m, -f.verticality_m) if f else None

    # ------------------------------------------------------------------ per hold
    def hold_result(self, t0: float, t1: float) -> dict | None:
        """The measurement over a hold's settled part (its last half): the fit's (r, h) with
        1-sigma uncertainties, the per-frame spread, and (rendered cameras) the truth."""
        a = t1 - SETTLED_FRACTION * (t1 - t0)
        with self._lock:
            window = [s for s in self.samples if a <= s.t_s <= t1]
        cals = {c.name: c.calibration for c in self.channels if c.calibration is not None}
        fit = fit_circle(window, cals, self._guess()) if cals else None
        if fit is None:
            return {"frames": len(window), "measured": False,
                    "reason": "no calibrated camera" if not cals else "fewer than 8 detections with the arm's angle"}
        out = {"from_s": round(a, 6), "to_s": round(t1, 6), **fit.as_dict()}
        per = [tip_in_plane(cals[s.camera], s.tip_px, s.arm_angle_rad + fit.phase_rad) for s in window]
        per = np.array([p for p in per if p is not None])
        if len(per) >= 2:
            out["tip_radius_sd_m"] = float(np.std(per[:, 0], ddof=1))
            out["verticality_sd_m"] = float(np.std(per[:, 1], ddof=1))
        truth = np.array([(r, h) for t, r, h in self._truth if a <= t <= t1])
        if len(truth):
            out["truth_tip_radius_m"] = float(truth[:, 0].mean())
            out["truth_verticality_m"] = float(truth[:, 1].mean())
        return out
