"""Camera calibration on rendered frames (ground truth from CameraPose.calibration): the
intrinsics from board views at varied tilts, the pose in the rig's frame from the board at
its stated place, the refusals, and the `rigd camera board` / `calibrate` commands."""
import json

import cv2
import numpy as np
import pytest

from rigd.camera.board import BoardPose, BoardSpec
from rigd.camera.calibrate import calibrate, calibrate_intrinsics, locate_camera
from rigd.camera.calibration import CameraCalibration
from rigd.camera.render import CameraPose, Scene
from rigd.cli import main
from rigd.config import ConfigError

# A 9x6 board of 60 mm squares (a 0.54 x 0.36 m poster) hanging in the arm's vertical plane,
# its origin corner 30 mm out along the arm and 100 mm below it; a 640x480 camera 0.9 m off
# that plane. Further off, one frontal view's tilt is less certain: at 1.2 m with fovy 40
# the position came out 2.5 mm off even with the true intrinsics.
BOARD = BoardSpec(squares_x=9, squares_y=6, square_m=0.06, marker_m=0.045)
STATED = BoardPose(origin_m=[0.03, 0.0, -0.1])
POSE = CameraPose(position_m=[0.25, -0.9, -0.35], look_at_m=[0.25, 0.0, -0.35], fovy_deg=50)
ARM_ONLY = np.array([[0.0, 0.0, 0.0], [0.229, 0.0, 0.0], [0.229, 0.0, -0.01]])
# (tilt about the camera's x, about its y (rad), distance along the view (m), offsets right, down)
TILTS = [(0.8, 0, 0.65, 0, 0), (-0.8, 0, 0.65, 0, 0), (0, 0.8, 0.65, 0, 0), (0, -0.8, 0.65, 0, 0),
         (0.6, 0.6, 0.75, 0.1, 0.05), (-0.6, 0.6, 0.75, -0.1, 0.05), (0.6, -0.6, 0.8, 0.1, -0.05),
         (-0.6, -0.6, 0.8, -0.1, -0.05), (0.3, 0.8, 0.6, 0, 0), (0.8, -0.3, 0.6, 0, 0)]


def held(board, pose, ax, ay, d, dx, dy) -> BoardPose:
    """The board held in front of the camera, tilted, its centre d along the view."""
    r = pose.rotation
    rb = r.T @ cv2.Rodrigues(np.array([ax, ay, 0.0]))[0]
    c = np.asarray(pose.position_m) + d * r[2] + dx * r[0] + dy * r[1]
    w, h = board.size_m
    o = c - rb @ np.array([w / 2, h / 2, 0.0])
    return BoardPose(origin_m=list(o), x_axis=list(rb[:, 0]), y_axis=list(rb[:, 1]))


@pytest.fixture(scope="module")
def shots():
    """The views (varied tilts), the pose image (board at its stated place), and a frame with
    no board; ~1.5 s of rendering."""
    with Scene(POSE, board=BOARD, bead=False) as scene:
        views = []
        for t in TILTS:
            scene.set_board_pose(held(BOARD, POSE, *t))
            views.append(scene.render(ARM_ONLY, 0.0))
        scene.set_board_pose(STATED)
        pose_image = scene.render(ARM_ONLY, 0.0)
    with Scene(POSE, bead=False) as bare:
        empty = bare.render(ARM_ONLY, 0.0)
    return views, pose_image, empty


def errors(cal: CameraCalibration, truth: CameraCalibration):
    pos_mm = np.linalg.norm(cal.position_m - truth.position_m) * 1e3
    rot_deg = np.degrees(np.linalg.norm(cv2.Rodrigues(cal.R @ truth.R.T)[0]))
    return pos_mm, rot_deg


def test_rendered_board_corners_land_where_the_ideal_camera_projects_them(shots):
    _, pose_image, _ = shots
    corners, ids = BOARD.detect(pose_image)
    assert len(ids) == BOARD.corner_count
    truth = POSE.calibration().project(STATED.to_rig(BOARD.object_points(ids)))
    err = corners - truth
    # achieved: 0.105 px RMS, mean under 0.01 px (no half-pixel offset)
    assert np.sqrt(np.mean(np.sum(err ** 2, axis=1))) < 0.15
    assert np.all(np.abs(err.mean(axis=0)) < 0.05)


def test_calibration_recovers_the_cameras_pose_and_focal_length(shots):
    views, pose_image, _ = shots
    truth = POSE.calibration()
    cal = calibrate(views, pose_image, BOARD, STATED, name="side")
    pos_mm, rot_deg = errors(cal, truth)
    # achieved (Mesa llvmpipe): position 1.4 mm, rotation 0.05 deg, focal length +0.6/+0.2 px
    # of 515 px, principal point within 0.1 px, RMS 0.1 px; the bar is 2 mm and 0.5 deg
    assert pos_mm < 2.0
    assert rot_deg < 0.15
    assert np.allclose(np.diag(cal.K)[:2], np.diag(truth.K)[:2], atol=1.5)
    assert np.allclose(cal.K[:2, 2], truth.K[:2, 2], atol=0.5)
    assert cal.reprojection_error_px < 0.2 and cal.pose_reprojection_error_px < 0.2
    assert cal.images_used == len(TILTS) and cal.board["dictionary"] == "DICT_5X5_100"
    # with the true intrinsics the pose alone is as good (achieved 1.0 mm)
    rv, tv, rms = locate_camera(pose_image, BOARD, STATED, truth.K, truth.dist)
    alone = CameraCalibration(width=640, height=480, camera_matrix=truth.camera_matrix, rvec=list(rv), tvec=list(tv))
    assert errors(alone, truth)[0] < 1.5 and rms < 0.2


def test_an_image_without_the_board_or_with_another_dictionary_is_a_one_line_error(shots):
    views, pose_image, empty = shots
    with pytest.raises(ConfigError, match=r"^image 3: no board found \(expected 9x6 ChArUco") as e:
        calibrate_intrinsics([views[0], views[1], empty], BOARD)
    assert "\n" not in str(e.value)
    other = BOARD.model_copy(update={"dictionary": "DICT_4X4_50"})
    with pytest.raises(ConfigError, match=r"^image 1: no DICT_4X4_50 board found, but \d+ DICT_5X5_100 markers"):
        calibrate_intrinsics(views[:3], other)
    blurred = cv2.GaussianBlur(pose_image, (0, 0), 6.0)
    with pytest.raises(ConfigError, match=r"^pose: .*(no board found|blurred)"):
        locate_camera(blurred, BOARD, STATED, POSE.calibration().K, np.zeros(5), name="pose")


def test_a_calibration_over_the_limit_is_refused_with_its_figure(shots):
    views, _, _ = shots
    with pytest.raises(ConfigError, match=r"reprojection error \d\.\d\d px; the calibration's RMS 0\.\d\d px "
                                          r"exceeds 0\.01 px"):
        calibrate_intrinsics(views, BOARD, max_rms_px=0.01)


def test_board_pose_is_validated():
    with pytest.raises(ValueError, match="perpendicular"):
        BoardPose(x_axis=[1, 0, 0], y_axis=[0.5, 0, -0.866])
    with pytest.raises(ValueError, match="unit vector"):
        BoardPose(x_axis=[2, 0, 0])
    with pytest.raises(ValueError, match="smaller than square_m"):
        BoardSpec(square_m=0.03, marker_m=0.03)
    t = STATED.transform()
    assert np.allclose(t[:3, :3] @ [0, 0, 1], [0, 1, 0])      # the board's z: away from a -y camera
    assert np.allclose(STATED.to_rig([[0.06, 0.06, 0]]), [[0.09, 0.0, -0.16]])


def test_board_and_calibrate_commands(shots, tmp_path, capsys):
    views, pose_image, empty = shots
    assert main(["camera", "board", "-o", str(tmp_path / "board.png"), "--squares", "9x6",
                 "--square-mm", "60", "--marker-mm", "45", "--dpi", "150"]) == 0
    printed = cv2.imread(str(tmp_path / "board.png"), cv2.IMREAD_GRAYSCALE)
    assert printed.shape == (6 * 354 + 2 * 59, 9 * 354 + 2 * 59)      # 60 mm at 150 dpi: 354 px
    assert "354" not in capsys.readouterr().err
    files = []
    for i, v in enumerate(views):
        files.append(str(tmp_path / f"view{i}.png"))
        cv2.imwrite(files[-1], v)
    cv2.imwrite(str(tmp_path / "pose.png"), pose_image)
    cv2.imwrite(str(tmp_path / "empty.png"), empty)
    board = ["--squares", "9x6", "--square-mm", "60", "--marker-mm", "45"]
    where = ["--pose-image", str(tmp_path / "pose.png"), "--board-origin", "0.03,0,-0.1",
             "--board-x-axis", "1,0,0", "--board-y-axis", "0,0,-1"]
    out = tmp_path / "cam.toml"
    capsys.readouterr()
    assert main(["camera", "calibrate", *files, *where, *board, "--name", "side", "-o", str(out), "--json"]) == 0
    reported = json.loads(capsys.readouterr().out)
    cal = CameraCalibration.load(out)
    assert cal.name == "side" and reported["images_used"] == len(views)
    assert np.linalg.norm(cal.position_m - POSE.calibration().position_m) < 2e-3

    # refusals: one line, exit 2, nothing written
    bad = tmp_path / "bad.toml"
    for extra, why in (([str(tmp_path / "empty.png")], "empty.png: no board found"),
                       ([str(tmp_path / "nope.png")], "nope.png: no such image")):
        assert main(["camera", "calibrate", *files[:3], *extra, *where, *board, "-o", str(bad)]) == 2
        err = capsys.readouterr().err
        assert why in err and err.count("\n") == 1 and not bad.exists()
    assert main(["camera", "calibrate", *files, *where, "-o", str(bad)]) == 2   # the default 7x5 board
    err = capsys.readouterr().err
    assert "view0.png" in err and err.count("\n") == 1 and not bad.exists()
    assert main(["camera", "calibrate", *files, *where[:4], "--board-y-axis", "0.5,0,-0.866", *board,
                 "-o", str(bad)]) == 2
    assert "perpendicular" in capsys.readouterr().err and not bad.exists()
