"""Camera calibration with a printed ChArUco board: the intrinsics from several views of the
board held at varied tilts and distances (cv2.calibrateCamera on the ChArUco corners), and the
camera's pose in the rig's frame from one view of the board hanging at its stated place
(rigd.camera.board: the procedure, and how the board's place is measured).

Every refusal is one line naming the image and the reason, with the reprojection error where
one was computed; nothing is written then."""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from rigd.camera.board import BoardPose, BoardSpec
from rigd.camera.calibration import CameraCalibration
from rigd.config import ConfigError, validate

MIN_CORNERS = 6           # fewer ChArUco corners in a view: skipped for the intrinsics
MIN_VIEWS = 3             # views needed for the intrinsics (use ~10 at varied tilts)
MAX_RMS_PX = 1.0          # default limit on either reprojection error
MIN_TILT_SPREAD_DEG = 5.0  # the views' board planes must differ by this much somewhere
MAX_PRINT_PX = 20_000     # a board image's side: an A0 print at 600 dpi is ~28 000; 20 000 at 400
# where no board is found, these are tried to tell a wrong board from no board
_OTHER_DICTS = ("DICT_4X4_50", "DICT_4X4_250", "DICT_5X5_100", "DICT_6X6_250", "DICT_7X7_250",
                "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_36h11")


def _load(item, i: int) -> tuple[str, np.ndarray]:
    """(name, BGR image) from a path or an array."""
    if isinstance(item, np.ndarray):
        return f"image {i + 1}", item
    import cv2
    path = Path(item)
    if not path.is_file():
        raise ConfigError(f"{path}: no such image" if not path.exists() else f"{path}: not a file")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ConfigError(f"{path}: not an image OpenCV can read")
    return str(path), img


def _why_no_board(image: np.ndarray, board: BoardSpec) -> str:
    import cv2
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    for name in _OTHER_DICTS:
        if name == board.dictionary:
            continue
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        _, ids, _ = cv2.aruco.ArucoDetector(d).detectMarkers(grey)
        if ids is not None and len(ids) >= 4:
            return (f"no {board.dictionary} board found, but {len(ids)} {name} markers are: "
                    f"a board of another dictionary? (give --dictionary {name} and its sizes)")
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, board.dictionary))
    _, ids, _ = cv2.aruco.ArucoDetector(d).detectMarkers(grey)
    if ids is not None and len(ids):
        return (f"only {len(ids)} {board.dictionary} markers and no ChArUco corner found: "
                f"a different layout than {board.squares_x}x{board.squares_y} squares, or too blurred?")
    return (f"no board found (expected {board.describe()}): out of view, too blurred or "
            "too dark, or another board?")


def _views(images, board: BoardSpec):
    """[(name, corners, ids)] of the views with at least MIN_CORNERS corners, the skipped
    [(name, count)], and the image size. An image with no board at all is an error."""
    views, skipped, size = [], [], None
    for i, item in enumerate(images):
        name, img = _load(item, i)
        h, w = img.shape[:2]
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            raise ConfigError(f"{name}: {w}x{h}, but the first image is {size[0]}x{size[1]}; "
                              "calibrate one camera mode at a time")
        got = board.detect(img)
        if got is None:
            raise ConfigError(f"{name}: {_why_no_board(img, board)}")
        corners, ids = got
        if len(ids) < MIN_CORNERS:
            skipped.append((name, len(ids)))
            continue
        views.append((name, corners, ids))
    return views, skipped, size


def _rms(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(np.asarray(err).reshape(-1, 2) ** 2, axis=1))))


def _tilt_spread(obj, img, size) -> float:
    """The largest angle between two views' board planes, deg, from each view's homography
    through a rough camera matrix (focal length the image's width, centre in the middle):
    enough to tell varied tilts from one picture given again."""
    import cv2
    w, h_px = size
    k_inv = np.linalg.inv(np.array([[w, 0, w / 2], [0, w, h_px / 2], [0, 0, 1.0]]))
    normals = []
    for o, c in zip(obj, img):
        h, _ = cv2.findHomography(o[:, :2].reshape(-1, 1, 2), c)
        if h is None:
            continue
        h = k_inv @ h
        n = np.cross(h[:, 0], h[:, 1])
        normals.append(n / np.linalg.norm(n))
    best = 0.0
    for i in range(len(normals)):
        for j in range(i + 1, len(normals)):
            best = max(best, math.degrees(math.acos(min(1.0, abs(float(normals[i] @ normals[j]))))))
    return best


def calibrate_intrinsics(images, board: BoardSpec, max_rms_px: float = MAX_RMS_PX,
                         fix_k3: bool = True):
    """Intrinsics from views of the board. `images`: paths or BGR arrays. Returns
    (K (3, 3), dist (5,), rms_px, used: the names of the views used). Views with fewer than
    MIN_CORNERS corners are skipped; an image with no board, fewer than MIN_VIEWS usable
    views, or an RMS reprojection error over `max_rms_px` is a ConfigError (one line)."""
    import cv2
    images = list(images)
    if not images:
        raise ConfigError("calibrate: no board images given")
    views, skipped, size = _views(images, board)
    if len(views) < MIN_VIEWS:
        few = "; ".join(f"{n}: {c} corners" for n, c in skipped)
        raise ConfigError(f"calibrate: {len(views)} usable board views, at least {MIN_VIEWS} needed "
                          f"(each with {MIN_CORNERS}+ corners; {few or 'none skipped'})")
    obj = [board.object_points(ids).astype(np.float32) for _, _, ids in views]
    img = [c.reshape(-1, 1, 2) for _, c, _ in views]
    spread = _tilt_spread(obj, img, size)
    if spread < MIN_TILT_SPREAD_DEG:               # one view many times: the focal length is unfixed
        raise ConfigError(f"calibrate: the {len(views)} views differ in tilt by {spread:.1f} deg at most "
                          f"(at least {MIN_TILT_SPREAD_DEG:g} needed): hold the board at varied tilts, "
                          "not the same picture again")
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    try:
        rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=flags)
    except cv2.error as exc:
        raise ConfigError(f"calibrate: OpenCV could not calibrate from {len(views)} views: "
                          f"{str(exc).strip().splitlines()[-1]}") from None
    per_view = []
    for (name, c, _), o, rv, tv in zip(views, obj, rvecs, tvecs):
        px, _ = cv2.projectPoints(o, rv, tv, k, dist)
        per_view.append((name, _rms(px.reshape(-1, 2) - c)))
    if not math.isfinite(rms) or rms > max_rms_px:
        worst = max(per_view, key=lambda v: v[1])
        raise ConfigError(f"{worst[0]}: reprojection error {worst[1]:.2f} px; the calibration's RMS "
                          f"{rms:.2f} px exceeds {max_rms_px:g} px (blurred, moved, or a board "
                          "that is not flat or not the size given?)")
    return k, dist.reshape(-1)[:5], float(rms), [n for n, _, _ in views]


def locate_camera(image, board: BoardSpec, board_pose: BoardPose, K, dist,
                  max_rms_px: float = MAX_RMS_PX, name: str | None = None):
    """The camera's pose in the rig's frame from one image of the board at `board_pose`:
    (rvec, tvec, rms_px), OpenCV's rig -> camera (x_cam = R(rvec) x_rig + tvec)."""
    import cv2
    label, img = _load(image, 0)
    label = name or label
    got = board.detect(img)
    if got is None:
        raise ConfigError(f"{label}: {_why_no_board(img, board)}")
    corners, ids = got
    if len(ids) < MIN_CORNERS:
        raise ConfigError(f"{label}: only {len(ids)} board corners found, at least {MIN_CORNERS} "
                          "needed to locate the camera")
    obj = board.object_points(ids)
    K = np.asarray(K, float)
    dist = np.asarray(dist, float)
    ok, rv, tv = cv2.solvePnP(obj, corners.astype(np.float64), K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ConfigError(f"{label}: OpenCV found no pose for the board")
    rv, tv = cv2.solvePnPRefineLM(obj, corners.astype(np.float64), K, dist, rv, tv)
    px, _ = cv2.projectPoints(obj, rv, tv, K, dist)
    rms = _rms(px.reshape(-1, 2) - corners)
    if not math.isfinite(rms) or rms > max_rms_px:
        raise ConfigError(f"{label}: the board's pose has a reprojection error of {rms:.2f} px, over "
                          f"{max_rms_px:g} px (blurred, or a board not flat?)")
    # board -> camera, composed with rig -> board (the stated placement)
    rb = cv2.Rodrigues(rv)[0]
    t_board = board_pose.transform()
    r = rb @ t_board[:3, :3].T
    t = tv.reshape(3) - r @ t_board[:3, 3]
    return cv2.Rodrigues(r)[0].reshape(3), t, rms


def calibrate(images, pose_image, board: BoardSpec, board_pose: BoardPose, name: str = "camera",
              max_rms_px: float = MAX_RMS_PX, pose_name: str | None = None) -> CameraCalibration:
    """Intrinsics from `images`, the pose from `pose_image` (the board at `board_pose`)."""
    k, dist, rms, used = calibrate_intrinsics(images, board, max_rms_px)
    _, img = _load(pose_image, 0)
    rvec, tvec, pose_rms = locate_camera(img, board, board_pose, k, dist, max_rms_px,
                                         name=pose_name or (None if isinstance(pose_image, np.ndarray)
                                                            else str(pose_image)))
    h, w = img.shape[:2]
    return CameraCalibration(name=name, width=w, height=h, camera_matrix=k.tolist(),
                             dist_coeffs=[float(x) for x in dist], rvec=[float(x) for x in rvec],
                             tvec=[float(x) for x in tvec], reprojection_error_px=rms,
                             pose_reprojection_error_px=pose_rms, images_used=len(used),
                             board=board.as_dict())


# ---------------------------------------------------------------------- commands
def _squares(text: str) -> tuple[int, int]:
    try:
        x, y = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected COLUMNSxROWS, e.g. 7x5, got {text!r}") from None
    return x, y


def _vector(text: str) -> list[float]:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise argparse.ArgumentTypeError(f"expected X,Y,Z (three numbers), got {text!r}")
    return v


def _add_board_args(p) -> None:
    p.add_argument("--squares", type=_squares, default="7x5", metavar="COLSxROWS",
                   help="squares across and down (default %(default)s)")
    p.add_argument("--square-mm", type=float, default=40.0, help="side of a square, mm (default %(default)s)")
    p.add_argument("--marker-mm", type=float, default=30.0, help="side of a marker, mm (default %(default)s)")
    p.add_argument("--dictionary", default="DICT_5X5_100", help="ArUco dictionary (default %(default)s)")


def _board(args) -> BoardSpec:
    data = {"squares_x": args.squares[0], "squares_y": args.squares[1],
            "square_m": args.square_mm / 1e3, "marker_m": args.marker_mm / 1e3,
            "dictionary": args.dictionary}
    return validate(data, "board options", BoardSpec)


def register(csub) -> None:
    p = csub.add_parser("board", help="write a ChArUco calibration board to print")
    _add_board_args(p)
    p.add_argument("--dpi", type=float, default=300.0, help="print resolution (default %(default)s)")
    p.add_argument("--margin-mm", type=float, default=10.0, help="white margin, mm (default %(default)s)")
    p.add_argument("-o", "--output", required=True, metavar="BOARD.png", help="the board image to print (.png)")
    p.set_defaults(func=cmd_board)

    p = csub.add_parser("calibrate", help="intrinsics from board views, and the camera's pose in the rig's frame")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="views of the board at varied tilts (~10)")
    p.add_argument("--pose-image", required=True, metavar="IMAGE",
                   help="the board at its measured place (rigd.camera.board describes the procedure)")
    p.add_argument("--board-origin", type=_vector, required=True, metavar="X,Y,Z",
                   help="the board's top-left outer corner in the rig's frame, m")
    p.add_argument("--board-x-axis", type=_vector, default="1,0,0", metavar="X,Y,Z",
                   help="the board's x (along its top row) in the rig's frame (default %(default)s)")
    p.add_argument("--board-y-axis", type=_vector, default="0,0,-1", metavar="X,Y,Z",
                   help="the board's y (down the print) in the rig's frame (default %(default)s)")
    _add_board_args(p)
    p.add_argument("--name", default="camera", help="the camera's name (default %(default)s)")
    p.add_argument("--max-rms-px", type=float, default=MAX_RMS_PX,
                   help=f"refuse a reprojection error over this, px (default %(default)s)")
    p.add_argument("-o", "--output", required=True, metavar="CAMERA.toml", help="the calibration to write (.toml)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_calibrate)


def cmd_board(args) -> int:
    from rigd.plots.output import check_output
    out = check_output(args.output, "-o", (".png",))
    board = _board(args)
    if not (math.isfinite(args.dpi) and 50 <= args.dpi <= 2400):
        raise ConfigError(f"--dpi {args.dpi:g}: 50 to 2400")
    if not (math.isfinite(args.margin_mm) and 0 <= args.margin_mm <= 500):
        raise ConfigError(f"--margin-mm {args.margin_mm:g}: 0 to 500")
    ppm = args.dpi / 0.0254
    w, h = board.size_m
    px = max(w, h) + 2 * args.margin_mm / 1e3
    if px * ppm > MAX_PRINT_PX:
        raise ConfigError(f"board: {px * 1e3:.0f} mm at {args.dpi:g} dpi is {px * ppm:.0f} pixels a side (at most "
                          f"{MAX_PRINT_PX}); lower --dpi, or print a smaller board")
    try:
        img = board.image(ppm, args.margin_mm / 1e3)
    except ValueError as exc:
        raise ConfigError(f"--dpi {args.dpi:g}: {exc}") from None
    from PIL import Image
    # the dpi goes into the PNG so it prints at scale
    Image.fromarray(img).save(out, dpi=(args.dpi, args.dpi))
    sq_mm = round(board.square_m * ppm) / ppm * 1e3
    w, h = board.size_m
    print(f"{out}: {board.describe()}, {w * 1e3:g} x {h * 1e3:g} mm at {args.dpi:g} dpi "
          f"(print at 100 %, then measure a square: it must be {sq_mm:.2f} mm)")
    return 0


def cmd_calibrate(args) -> int:
    from rigd.camera.setup import NAME
    from rigd.plots.output import check_output
    out = check_output(args.output, "-o", (".toml",))
    if out.exists():                               # a calibration may be replaced; nothing else
        try:
            CameraCalibration.load(out)
        except ConfigError:
            raise ConfigError(f"-o {out}: exists and is not a camera calibration; refusing to overwrite it") from None
    if not NAME.match(args.name):
        raise ConfigError(f"--name {args.name!r}: a letter then up to 31 letters, digits, - or _ "
                          "(as --camera NAME=... names it)")
    board = _board(args)
    if not (math.isfinite(args.max_rms_px) and args.max_rms_px > 0):
        raise ConfigError(f"--max-rms-px {args.max_rms_px:g}: must be > 0")
    pose = validate({"origin_m": args.board_origin, "x_axis": args.board_x_axis,
                     "y_axis": args.board_y_axis}, "--board-origin/--board-x-axis/--board-y-axis", BoardPose)
    for f in [*args.images, args.pose_image]:      # every file checked before any work
        if not Path(f).is_file():
            _load(f, 0)
    cal = calibrate(args.images, args.pose_image, board, pose, args.name, args.max_rms_px)
    cal.save(out)
    if args.json:
        d = cal.model_dump()
        d["position_m"] = [float(x) for x in cal.position_m]
        d["output"] = str(out)
        print(json.dumps(d, indent=2))
    else:
        pos = cal.position_m
        k = cal.K
        print(f"{out}: {cal.name}, {cal.width}x{cal.height}, f = {k[0, 0]:.1f}/{k[1, 1]:.1f} px, "
              f"RMS {cal.reprojection_error_px:.3f} px over {cal.images_used} views; pose RMS "
              f"{cal.pose_reprojection_error_px:.3f} px; camera at ({pos[0]:.4f}, {pos[1]:.4f}, "
              f"{pos[2]:.4f}) m in the rig's frame")
    return 0
