"""The rendered camera: its exact calibration (the bead's centre projects onto the rendered
bead), the side view's field, the FrameSource it implements, rendering after mujoco was
imported without MUJOCO_GL, and `rigd camera render`."""
import math
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from rigd.camera.render import CameraPose, RenderedCamera, Scene, side_view
from rigd.cli import main

L, TOW = 58 * 0.0254, 9 * 0.0254         # spiderwire-58in


def hanging(tip, n=8):
    """A straight line from the tow point (at arm angle 0) to `tip`, as Observation.polyline_m."""
    tow = np.array([TOW, 0.0, 0.0])
    return np.vstack([[0.0, 0.0, 0.0], tow + np.linspace(0, 1, n + 1)[:, None] * (np.asarray(tip) - tow)])


def bead_centre(image):
    b, g, r = (image[..., i].astype(int) for i in range(3))
    ys, xs = np.nonzero((r > 120) & (g < 90) & (b < 90))
    assert len(xs) > 20
    return np.array([xs.mean(), ys.mean()])


def test_a_rendered_beads_centre_projects_onto_it():
    pose = CameraPose(position_m=[0.1, -1.6, -0.7], look_at_m=[0.1, 0.0, -0.7], fovy_deg=40)
    cal = pose.calibration()
    tips = [[0.45, 0.0, -1.0], [-0.3, 0.25, -0.4], [0.05, -0.3, -0.9]]
    with Scene(pose, bead_radius_m=0.01) as scene:          # ~8 px across
        found = np.array([bead_centre(scene.render(hanging(t), 0.0)) for t in tips])
    err = np.linalg.norm(found - cal.project(tips), axis=1)
    # achieved: 0.06-0.07 px; the other half-pixel convention ((W/2, H/2)) is 0.65-0.72 px off
    assert err.max() < 0.1
    shifted = cal.model_copy(update={"camera_matrix": (cal.K + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]).tolist()})
    assert np.linalg.norm(found - shifted.project(tips), axis=1).min() > 0.6


def test_side_view_holds_the_whole_whirl():
    pose = side_view(TOW, L)
    assert pose.position_m == pytest.approx([0.0, -3.0, -L / 2])
    assert pose.look_at_m[2] == pytest.approx(-L / 2)
    cal = pose.calibration()
    assert cal.view_direction == pytest.approx([0, 1, 0], abs=1e-12)
    ring = [[0.62 * math.cos(a), 0.62 * math.sin(a), z] for a in np.linspace(0, 2 * math.pi, 37)
            for z in (0.0, -L)]
    px = cal.project(ring)
    assert px.min() > 0 and px[:, 0].max() < 640 and px[:, 1].max() < 480
    assert cal.project([[1, 0, -L / 2]])[0] == pytest.approx([319.5 + cal.K[0, 0] / 3, 239.5])  # +x is right


def test_rendered_camera_is_a_frame_source():
    pose = CameraPose(position_m=[0.2, -1.5, -0.5], look_at_m=[0.2, 0, -0.5], width=160, height=120, fps=25)
    t = {"now": 0.0}

    def state():
        t["now"] += 0.04
        return t["now"], 2.0 * t["now"], hanging([0.3, 0.1, -1.2])

    cam = RenderedCamera("side", Scene(pose, bead=False, line_radius_m=8e-3), state)
    assert (cam.name, cam.width, cam.height, cam.fps) == ("side", 160, 120, 25.0)
    frames = [cam.read() for _ in range(3)]
    cam.close()
    cam.close()                                            # idempotent
    assert [f.index for f in frames] == [0, 1, 2]
    assert [f.host_s for f in frames] == pytest.approx([0.04, 0.08, 0.12])
    img = frames[0].image
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert img[5, 5].min() > 180                            # the light backdrop
    assert img.min() < 60                                   # the dark line


def test_renders_when_mujoco_was_imported_first_without_mujoco_gl():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    code = ("import mujoco, os; assert 'MUJOCO_GL' not in os.environ\n"
            "from rigd.camera.render import CameraPose, Scene\n"
            "img = Scene(CameraPose(position_m=[0, -1, 0], width=32, height=24)).render([[0, 0, 0], [0.2, 0, 0]], 0)\n"
            "print(img.shape, int(img.max()))")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("(24, 32, 3)")


def test_render_command(tmp_path, capsys):
    out = tmp_path / "frame.png"
    assert main(["camera", "render", "--preset", "spiderwire-58in", "--omega", "15", "--board",
                 "--settle-s", "1", "-o", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img.shape == (480, 640, 3)
    assert "tip radius" in capsys.readouterr().out
    pose = side_view(TOW, L)
    (x0, y0), (x1, y1) = np.round(pose.calibration().project([[0.05, 0, -0.08], [0.27, 0, -0.22]])).astype(int)
    board = img[y0:y1, x0:x1]                               # inside the board's squares
    assert board.min() < 60 and board.max() > 180
    # one-line errors, nothing written
    bad = tmp_path / "bad.png"
    (tmp_path / "pose.toml").write_text('position_m = [0, -2, 0]\nfovy = 40\n')
    for args, why in ((["--omega", "-1"], "--omega -1"), (["--omega", "5", "--pose", str(tmp_path / "pose.toml")], "fovy"),
                      (["--omega", "5", "--pose", str(tmp_path / "none.toml")], "no such file")):
        assert main(["camera", "render", "--preset", "spiderwire-58in", *args, "-o", str(bad)]) == 2
        err = capsys.readouterr().err
        assert why in err and err.count("\n") == 1 and not bad.exists()
    assert main(["camera", "render", "--preset", "spiderwire-58in", "--omega", "5", "-o", str(tmp_path / "f.txt")]) == 2
    assert "must end in .png" in capsys.readouterr().err
