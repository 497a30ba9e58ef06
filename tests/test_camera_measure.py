"""Detection and the geometry of measurement, on synthetic frames and exact projections:
the arm's phase from tach edges, the (r, h, phase) fit over a hold, the half-plane per
frame, triangulation, and the line-and-bead detector."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from rigd.camera.calibration import CameraCalibration
from rigd.camera.detect import DetectSettings, detect
from rigd.camera.measure import ArmPhase, TipSample, fit_circle, tip_in_plane, triangulate


def _camera(position, look_at=(0.0, 0.0, -0.7), f=600.0, size=(640, 480)) -> CameraCalibration:
    """An ideal camera at `position` looking at `look_at`, z up in the world."""
    c = np.asarray(position, float)
    z = np.asarray(look_at, float) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.vstack([x, y, z])                       # rows: camera axes in the rig's frame
    rvec = cv2.Rodrigues(R)[0].ravel()
    return CameraCalibration(width=size[0], height=size[1], camera_matrix=[[f, 0, size[0] / 2], [0, f, size[1] / 2],
                                                                           [0, 0, 1]],
                             rvec=list(rvec), tvec=list(-R @ c))


def _tel(count, ticks):
    return SimpleNamespace(edge_count=count, last_edge_ticks=ticks)


def test_the_arms_phase_is_one_pitch_per_edge_interpolated_between_them():
    phase = ArmPhase(markers=2)
    w = 15.0                                       # rad/s: an edge every pi / 15 s
    for k in range(1, 40):
        phase.observe(_tel(k, int(round(k * math.pi / w * 2e6))))
    t = 20.5 * math.pi / w
    assert phase.angle_at(t) == pytest.approx(w * t, abs=1e-5)
    assert phase.angle_at(39 * math.pi / w + 0.1) == pytest.approx(w * (39 * math.pi / w + 0.1), abs=1e-5)
    assert phase.angle_at(39 * math.pi / w + 1.0) is None      # long after the last edge: unknown
    assert phase.angle_at(0.0) is None                          # before the first edge
    phase.observe(_tel(1, 1000))                                # the MCU restarted
    assert phase.angle_at(t) is None


def _samples(cal, name, r, h, phi, omega, n, noise_px, rng, t0=0.0, fps=30.0):
    t = t0 + np.arange(n) / fps
    th = omega * t
    pts = np.column_stack([r * np.cos(th + phi), r * np.sin(th + phi), np.full(n, -h)])
    px = cal.project(pts) + rng.normal(0.0, noise_px, (n, 2))
    return [TipSample(name, float(a), 0.0, tuple(p), float(b)) for a, p, b in zip(t, px, th)]


@pytest.mark.parametrize("r, h, omega", [(0.456, 0.685, 12.0), (0.451, 0.220, 24.0), (0.30, 1.20, 3.0)])
def test_a_holds_circle_is_recovered_from_one_side_camera(r, h, omega):
    rng = np.random.default_rng(7)
    cal = _camera((0.0, -2.6, -0.6))
    fit = fit_circle(_samples(cal, "side", r, h, -0.7, omega, 90, 0.3, rng), {"side": cal})
    # measured: errors 0.02-0.2 mm at 0.3 px noise over 3 s at 30 fps
    assert fit.tip_radius_m == pytest.approx(r, abs=0.5e-3)
    assert fit.verticality_m == pytest.approx(h, abs=0.5e-3)
    assert abs(fit.tip_radius_m - r) < 4 * fit.tip_radius_unc_m + 1e-5
    assert abs(fit.verticality_m - h) < 4 * fit.verticality_unc_m + 1e-5
    assert fit.phase_rad == pytest.approx(-0.7, abs=5e-3)
    assert fit.rms_px == pytest.approx(0.3 * math.sqrt(2), rel=0.25)


def test_the_per_frame_half_plane_and_two_camera_triangulation_agree_with_the_truth():
    side, front = _camera((0.0, -2.6, -0.6)), _camera((2.4, -1.0, -0.3))
    r, h = 0.44, 0.55
    for psi in np.linspace(0, 2 * math.pi, 13)[:-1]:
        p = np.array([r * math.cos(psi), r * math.sin(psi), -h])
        hit = tip_in_plane(side, side.project([p])[0], psi)
        if abs(math.cos(psi)) > 0.4:              # the half-plane seen across, not edge-on
            assert hit == pytest.approx((r, h), abs=1e-6)
        elif abs(math.cos(psi)) < 0.3:
            assert hit is None                    # too close to edge-on to trust
        q = triangulate([side, front], [side.project([p])[0], front.project([p])[0]])
        assert q == pytest.approx(p, abs=1e-6)


def test_an_unknown_constant_frame_delay_is_taken_by_the_phase():
    rng = np.random.default_rng(3)
    cal = _camera((0.0, -2.6, -0.6))
    samples = _samples(cal, "side", 0.45, 0.37, 0.2, 18.0, 90, 0.2, rng)
    late = [TipSample(s.camera, s.t_s, 0.0, s.tip_px, s.arm_angle_rad - 18.0 * 0.040) for s in samples]   # 40 ms
    fit = fit_circle(late, {"side": cal})
    assert fit.tip_radius_m == pytest.approx(0.45, abs=0.3e-3)
    assert fit.verticality_m == pytest.approx(0.37, abs=0.3e-3)


def _frame(tip, top=(320, 40), bead=True, size=(480, 640)):
    img = np.full((*size, 3), 235, np.uint8)
    img += np.random.default_rng(0).integers(0, 6, img.shape, dtype=np.uint8)   # sensor noise
    cv2.line(img, top, (int(tip[0]), int(tip[1])), (40, 40, 40), 2, cv2.LINE_AA)
    if bead:
        # drawn at 1/16 px precision so the centre is known exactly
        cv2.circle(img, (int(round(tip[0] * 16)), int(round(tip[1] * 16))), 6 * 16, (30, 30, 220), -1,
                   cv2.LINE_AA, shift=4)
    return img


def test_the_bead_is_found_to_a_fraction_of_a_pixel():
    for tip in ((412.3, 301.7), (100.6, 420.2), (333.0, 200.5)):
        det = detect(_frame(tip))
        assert det.tip_from == "bead"
        assert det.tip_px == pytest.approx(tip, abs=0.1)        # measured: <= 0.05 px
        assert len(det.line_px) > 20


def test_without_a_bead_the_tip_is_the_lines_lowest_point():
    det = detect(_frame((420.0, 380.0), bead=False), DetectSettings(bead=False))
    assert det.tip_from == "line"
    assert det.tip_px == pytest.approx((420.0, 380.0), abs=1.5)


def test_a_frame_without_a_line_finds_nothing():
    det = detect(np.full((480, 640, 3), 230, np.uint8))
    assert not det.found and det.tip_px is None and len(det.line_px) == 0


def test_camera_detect_checks_a_frame_and_refuses_what_is_not_one(tmp_path, capsys):
    from rigd.cli import main
    frame = tmp_path / "frame.png"
    cv2.imwrite(str(frame), _frame((412.3, 301.7)))
    assert main(["camera", "detect", str(frame), "-o", str(tmp_path / "drawn.png"), "--json"]) == 0
    out = __import__("json").loads(capsys.readouterr().out)
    assert out["tip_from"] == "bead" and out["tip_px"] == pytest.approx([412.3, 301.7], abs=0.1)
    assert cv2.imread(str(tmp_path / "drawn.png")).shape == (480, 640, 3)
    cv2.imwrite(str(tmp_path / "empty.png"), np.full((480, 640, 3), 230, np.uint8))
    assert main(["camera", "detect", str(tmp_path / "empty.png")]) == 1        # nothing found: said so
    assert "no tip found" in capsys.readouterr().out
    (tmp_path / "not.png").write_text("not an image")
    assert main(["camera", "detect", str(tmp_path / "not.png")]) == 2
    assert capsys.readouterr().err.strip() == f"rigd: error: {tmp_path / 'not.png'}: not an image OpenCV can read"


def test_two_cameras_frames_apart_in_time_are_brought_to_one_instant_by_the_whirl():
    side, front = _camera((0.0, -2.6, -0.6)), _camera((2.4, -1.0, -0.3))
    r, h, w, dt = 0.45, 0.37, 24.0, 0.003          # 3 ms apart at 24 rad/s: the tip moves 32 mm
    psi = 0.8
    now = np.array([r * math.cos(psi), r * math.sin(psi), -h])
    before = np.array([r * math.cos(psi - w * dt), r * math.sin(psi - w * dt), -h])
    q = triangulate([side, front], [side.project([now])[0], front.project([before])[0]], [0.0, w * dt])
    assert q == pytest.approx(now, abs=1e-6)
    naive = triangulate([side, front], [side.project([now])[0], front.project([before])[0]])
    assert np.linalg.norm(naive - now) > 0.008               # what pairing them as one instant costs (8.8 mm)


def test_a_calibration_file_opencv_could_not_use_is_one_line(tmp_path):
    from rigd.config import ConfigError
    good = _camera((0.0, -2.6, -0.6))
    for field_, value, why in (("dist_coeffs", "[0.0, 0.0, 0.0]", "OpenCV takes 4, 5, 8, 12 or 14"),
                               ("tvec", "[0.0, nan, 1.0]", "must be finite"),
                               ("camera_matrix", "[[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 1.0, 1.0]]",
                                "pinhole camera matrix")):
        text = good.to_toml()
        text = "\n".join(f"{field_} = {value}" if line.startswith(field_ + " =") else line for line in text.splitlines())
        path = tmp_path / f"{field_}.toml"
        path.write_text(text)
        with pytest.raises(ConfigError) as err:
            CameraCalibration.load(path)
        assert str(path) in str(err.value) and field_ in str(err.value) and why in str(err.value)
        assert "\n" not in str(err.value)


class _Failing:
    name, width, height, fps = "bad", 640, 480, 10.0

    def read(self):
        raise RuntimeError("cable pulled")

    def close(self):
        pass


def test_a_camera_that_fails_on_the_tick_ends_itself_not_the_run():
    from rigd.camera.run import CameraChannel, CameraRun
    events = []
    run = CameraRun([CameraChannel("bad", _Failing(), None)], realtime=False,
                    on_event=lambda t, text: events.append(text))
    for k in range(5):
        run.on_tick(0.1 * k, None)                            # never raises
    assert events == ["camera bad stopped: RuntimeError: cable pulled; the run goes on without it"]
    assert run.close()["bad"]["error"] == "RuntimeError: cable pulled"


def test_a_hold_fitted_through_another_cameras_calibration_is_no_measurement():
    from rigd.camera.run import _hold_fit
    rng = np.random.default_rng(5)
    seen_by, told = _camera((0.0, -2.6, -0.6)), _camera((0.3, -2.2, -0.5))
    samples = _samples(seen_by, "side", 0.45, 0.37, 0.2, 18.0, 90, 0.2, rng)
    good = _hold_fit(samples, {"side": seen_by}, None, np.zeros((0, 2)))
    bad = _hold_fit(samples, {"side": told}, None, np.zeros((0, 2)))
    assert good["measured"] and good["rms_px"] < 0.4
    assert bad["measured"] is False and "not this camera's" in bad["reason"] and bad["rms_px"] > 3
