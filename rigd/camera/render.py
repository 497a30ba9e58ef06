"""A camera you can test without a camera: the rig rendered by MuJoCo's offscreen renderer as
a camera at a chosen pose would see it, with the exact calibration of that camera, so
calibration and detection can be checked against ground truth.

The scene: a plain light backdrop behind the rig (opposite the camera), optionally the
calibration board at a `BoardPose` (textured from `BoardSpec.image`), the arm (a grey bar from
the axis to the tow point at the arm's angle, a short hub above it), the line as dark
capsules along the twin's polyline, and optionally a coloured bead at the tip.

The line's visual radius is not its real one: a 0.24 mm line is a tenth of a pixel at the
side view's 3 m (~4 mm a pixel), so it would not render at all; it is drawn 1.5 mm thick by
default (`line_radius_m`), about what a camera sees of a thin line through blur and
blooming against a lit backdrop.

Headless rendering: MuJoCo picks its OpenGL backend from MUJOCO_GL when `mujoco` is first
imported, and the twin imports it for physics before any rendering. So the renderer here
does not rely on that: it makes its own context from MUJOCO_GL as it is when the first frame
is rendered (unset means "egl", the headless one; "osmesa" and "glfw" are honoured). What a
caller must not do is import PyOpenGL (`OpenGL`) for another platform first: EGL then fails
to load, and rendering raises one CameraError line saying so.

Pixel convention (checked by the tests against a rendered sphere): OpenCV's, pixel (0, 0)'s
centre at (0, 0), so the principal point of a W x H render is ((W - 1) / 2, (H - 1) / 2).
"""
from __future__ import annotations

import argparse
import math
import os
from pathlib import Path
from typing import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from rigd.camera.board import BoardPose, BoardSpec
from rigd.camera.calibration import CameraCalibration
from rigd.camera.frames import CameraError, Frame
from rigd.config import ConfigError, validate

LINE_RADIUS_M = 1.5e-3        # visual radius of the line (a real 0.24 mm line is sub-pixel)
BEAD_RADIUS_M = 6e-3          # the optional tip bead
ARM_RADIUS_M = 6e-3
LINE_RGBA = (0.08, 0.08, 0.08, 1.0)
BEAD_RGBA = (0.85, 0.05, 0.05, 1.0)
ARM_RGBA = (0.55, 0.55, 0.58, 1.0)
BACKDROP_RGBA = (0.88, 0.88, 0.86, 1.0)
MAX_EXTRA_GEOMS = 2000        # per-frame geoms (line segments, arm, bead)


def _mujoco():
    """mujoco, with MUJOCO_GL defaulting to the headless backend (effective only if nothing
    imported mujoco before; the renderer below does not depend on it)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco
    return mujoco


def _vec3(v, what: str) -> list[float]:
    a = np.asarray(v, float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} needs three finite numbers")
    return [float(x) for x in a]


class CameraPose(BaseModel):
    """An ideal pinhole camera in the rig's frame: at `position_m`, looking at `look_at_m`,
    image "up" towards `up`; `fovy_deg` the full vertical field of view; square pixels,
    no distortion."""
    model_config = ConfigDict(extra="forbid")

    position_m: list[float]
    look_at_m: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    up: list[float] = Field(default_factory=lambda: [0.0, 0.0, 1.0])
    fovy_deg: float = Field(40.0, gt=1.0, lt=170.0)
    width: int = Field(640, ge=16, le=8192)
    height: int = Field(480, ge=16, le=8192)
    fps: float = Field(30.0, gt=0.0, le=1000.0)

    @field_validator("position_m", "look_at_m", "up")
    @classmethod
    def _three(cls, v, info):
        return _vec3(v, info.field_name)

    @model_validator(mode="after")
    def _not_degenerate(self):
        f = np.subtract(self.look_at_m, self.position_m)
        if np.linalg.norm(f) < 1e-6:
            raise ValueError("look_at_m must differ from position_m")
        if np.linalg.norm(np.cross(f / np.linalg.norm(f), self.up)) < 1e-3 * np.linalg.norm(self.up) + 1e-12:
            raise ValueError("up must not be parallel to the viewing direction")
        return self

    # ------------------------------------------------------------------ geometry
    @property
    def rotation(self) -> np.ndarray:
        """OpenCV's R, rig -> camera: rows the camera's x (right), y (down), z (forward)."""
        f = np.subtract(self.look_at_m, self.position_m)
        f /= np.linalg.norm(f)
        right = np.cross(f, self.up)
        right /= np.linalg.norm(right)
        down = np.cross(f, right)
        return np.vstack([right, down, f])

    @property
    def camera_matrix(self) -> np.ndarray:
        fy = 0.5 * self.height / math.tan(math.radians(self.fovy_deg) / 2)
        return np.array([[fy, 0.0, (self.width - 1) / 2],
                         [0.0, fy, (self.height - 1) / 2],
                         [0.0, 0.0, 1.0]])

    def calibration(self, name: str = "camera") -> CameraCalibration:
        """The exact calibration of this camera (ground truth for tests)."""
        import cv2
        r = self.rotation
        rvec = cv2.Rodrigues(r)[0].reshape(3)
        tvec = -r @ np.asarray(self.position_m)
        return CameraCalibration(name=name, width=self.width, height=self.height,
                                 camera_matrix=self.camera_matrix.tolist(), dist_coeffs=[0.0] * 5,
                                 rvec=[float(x) for x in rvec], tvec=[float(x) for x in tvec])

    @classmethod
    def load(cls, path: str | Path) -> "CameraPose":
        from rigd.config import read_toml
        return validate(read_toml(Path(path)), str(path), cls)


def side_view(tow_radius_m: float, length_m: float, distance_m: float = 3.0, *,
              reach_m: float | None = None, width: int = 640, height: int = 480,
              fps: float = 30.0) -> CameraPose:
    """The thesis's arrangement: a camera level with the middle of the hanging line, on the
    -y side, looking horizontally at the rotation axis (image right = rig +x, the arm's
    direction at angle 0), with a field of view that holds the whole whirl: the line from
    the arm's height to a line's length below it, and out to `reach_m` from the axis
    (default the tow radius plus 0.3 line lengths: 0.67 m for the 58 in line, whose tip
    radius stays under ~0.6 m), with 10 % to spare, even on the near side of the whirl."""
    if not (tow_radius_m >= 0 and length_m > 0 and distance_m > 0):
        raise ConfigError(f"side view: tow radius {tow_radius_m:g}, length {length_m:g} and "
                          f"distance {distance_m:g} m must be positive")
    reach = tow_radius_m + 0.3 * length_m if reach_m is None else reach_m
    if distance_m <= 1.2 * reach:
        raise ConfigError(f"side view: a camera {distance_m:g} m from the axis is inside the whirl "
                          f"(reach {reach:.3g} m); stand it further off")
    near = distance_m - reach
    half_v = math.atan(1.1 * 0.5 * length_m / near)
    half_h = math.atan(1.1 * reach / near)
    half_v = max(half_v, math.atan(math.tan(half_h) * height / width))
    z = -0.5 * length_m
    return CameraPose(position_m=[0.0, -distance_m, z], look_at_m=[0.0, 0.0, z],
                      fovy_deg=math.degrees(2 * half_v), width=width, height=height, fps=fps)


# ---------------------------------------------------------------------- the scene
def _mjcf(pose: CameraPose, board: BoardSpec | None, tex_size: tuple[int, int] | None, samples: int = 4) -> str:
    r = pose.rotation
    xaxis, yaxis = r[0], -r[1]          # MuJoCo's camera: x right, y up, looking along -z
    fwd = r[2]
    cam = np.asarray(pose.position_m)
    # the backdrop: a plane square to the view, 1 m behind what the camera looks at
    dist = float(np.dot(np.subtract(pose.look_at_m, cam), fwd)) + 1.0
    half_h = 1.3 * dist * math.tan(math.radians(pose.fovy_deg) / 2)
    half_w = half_h * pose.width / pose.height
    centre = cam + dist * fwd
    f3 = " ".join

    def s(v):
        return f3(f"{x:.9g}" for x in v)

    assets, board_body = "", ""
    if board is not None:
        bw, bh = board.size_m
        assets = (f'<texture name="board" type="2d" builtin="flat" width="{tex_size[0]}" '
                  f'height="{tex_size[1]}" rgb1="1 1 1" rgb2="1 1 1"/>'
                  '<material name="board" texture="board" texrepeat="1 1" texuniform="false" '
                  'specular="0" shininess="0" reflectance="0" emission="0.35"/>')
        board_body = (f'<body name="board" mocap="true"><geom name="board" type="plane" '
                      f'size="{bw / 2:.9g} {bh / 2:.9g} 0.01" material="board" contype="0" '
                      'conaffinity="0"/></body>')
    return f"""<mujoco model="rigd-camera">
  <statistic extent="2" center="0 0 -0.5"/>
  <visual>
    <global offwidth="{pose.width}" offheight="{pose.height}" fovy="{pose.fovy_deg:.9g}"/>
    <quality offsamples="{samples}"/>
    <map znear="0.005" zfar="50"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <asset>{assets}</asset>
  <worldbody>
    <camera name="cam" pos="{s(cam)}" xyaxes="{s(xaxis)} {s(yaxis)}" fovy="{pose.fovy_deg:.9g}"/>
    <geom name="backdrop" type="box" pos="{s(centre)}" size="{half_w:.6g} {half_h:.6g} 0.001"
          xyaxes="{s(xaxis)} {s(yaxis)}" rgba="{s(BACKDROP_RGBA)}" contype="0" conaffinity="0"/>
    <geom name="hub" type="cylinder" fromto="0 0 0 0 0 0.12" size="0.012" rgba="{s(ARM_RGBA)}"
          contype="0" conaffinity="0"/>
    {board_body}
  </worldbody>
</mujoco>"""


class _Offscreen:
    """MuJoCo's offscreen pipeline on a GL context of its own (what mujoco.Renderer does, but
    with the backend chosen now rather than when mujoco was imported)."""

    def __init__(self, mujoco, model, width: int, height: int):
        backend = os.environ.get("MUJOCO_GL", "egl").strip().lower() or "egl"
        try:
            if backend == "osmesa":
                from mujoco.osmesa import GLContext
            elif backend == "glfw":
                from mujoco.glfw import GLContext
            else:
                from mujoco.egl import GLContext
            self.gl = GLContext(width, height)
            self.gl.make_current()
            self.ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        except Exception as exc:       # ImportError, RuntimeError, mujoco.FatalError, GLError
            why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise CameraError(f"cannot render offscreen (MUJOCO_GL={backend}): {why} "
                              "(headless needs Debian's libegl1; import nothing that loads "
                              "PyOpenGL for another platform first)") from None
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self.ctx)
        self.rect = mujoco.MjrRect(0, 0, width, height)
        self.rgb = np.empty((height, width, 3), np.uint8)

    def draw(self, mujoco, scene) -> np.ndarray:
        self.gl.make_current()
        mujoco.mjr_render(self.rect, scene, self.ctx)
        mujoco.mjr_readPixels(self.rgb, None, self.rect, self.ctx)
        return self.rgb[::-1, :, ::-1].copy()     # GL rows run bottom-up; RGB -> BGR

    def close(self) -> None:
        if self.ctx is not None:
            self.gl.make_current()
            self.ctx.free()
            self.ctx = None
            self.gl.free()


class Scene:
    """The rig at a camera pose. `render(polyline_m, arm_angle_rad)` -> (H, W, 3) uint8 BGR.

    `polyline_m` is the twin's `Observation.polyline_m`: the axis point, the tow point, then
    each link's lower end (rig frame, m); the line is drawn from the tow point on, the arm
    from the axis to the tow point's radius at `arm_angle_rad`. The board (if given) hangs
    at `board_pose` (default BoardPose()) and can be moved between frames
    (`set_board_pose`). The GL context is made on the first render, on the thread that
    renders, and reused for every frame; use a Scene from one thread at a time."""

    def __init__(self, pose: CameraPose, board: BoardSpec | None = None,
                 board_pose: BoardPose | None = None, bead: bool = True,
                 line_radius_m: float = LINE_RADIUS_M, bead_radius_m: float = BEAD_RADIUS_M,
                 bead_rgba=BEAD_RGBA, board_texels_per_square: int = 128, samples: int = 8):
        """`samples`: multisampling (anti-aliasing) of the offscreen buffer; reading it back
        is most of a frame's cost in software GL (640x480: ~65 ms at 4, ~20 ms at 0)."""
        if not (line_radius_m > 0 and bead_radius_m > 0):
            raise ConfigError("line and bead radii must be > 0")
        mujoco = _mujoco()
        self.pose = pose
        self.board = board
        self.bead = bead
        self.line_radius_m = line_radius_m
        self.bead_radius_m = bead_radius_m
        self.bead_rgba = tuple(bead_rgba)
        tex = None
        if board is not None:
            # a power of two texels a square: the texture's mipmaps then halve exactly (odd
            # sizes in the chain shifted the rendered corners by ~0.1 px)
            tex = board.image(board_texels_per_square / board.square_m)
        self.model = mujoco.MjModel.from_xml_string(
            _mjcf(pose, board, None if tex is None else (tex.shape[1], tex.shape[0]), int(samples)))
        if tex is not None:
            tid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_TEXTURE, "board")
            adr = self.model.tex_adr[tid]
            rgb = np.repeat(tex[:, :, None], 3, axis=2)
            # row 0 of MuJoCo's texture data maps to the plane's +y edge: the print's top
            self.model.tex_data[adr:adr + rgb.size] = rgb.reshape(-1)
        self.data = mujoco.MjData(self.model)
        self._board_mocap = None if board is None else int(
            self.model.body_mocapid[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "board")])
        self.set_board_pose(board_pose or BoardPose())
        self.scene = mujoco.MjvScene(self.model, maxgeom=self.model.ngeom + MAX_EXTRA_GEOMS)
        self._opt = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = 0
        self._gl: _Offscreen | None = None
        self._mujoco = mujoco

    @property
    def width(self) -> int:
        return self.pose.width

    @property
    def height(self) -> int:
        return self.pose.height

    def set_board_pose(self, board_pose: BoardPose) -> None:
        """Move the board (no-op without one)."""
        self.board_pose = board_pose
        if self._board_mocap is None:
            return
        mujoco = _mujoco()
        r = board_pose.rotation
        # the plane's frame: its +z (the textured face) towards the viewer, i.e. -board z;
        # its x along the board's x, its y up the print (-board y)
        frame = np.column_stack([r[:, 0], -r[:, 1], -r[:, 2]])
        bw, bh = self.board.size_m
        centre = board_pose.to_rig([[bw / 2, bh / 2, 0.0]])[0]
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, frame.reshape(-1))
        self.data.mocap_pos[self._board_mocap] = centre
        self.data.mocap_quat[self._board_mocap] = quat

    def _add(self, gtype, size, pos, rgba, connect=None):
        mujoco = self._mujoco
        sc = self.scene
        if sc.ngeom >= sc.maxgeom:
            raise CameraError(f"render: more than {MAX_EXTRA_GEOMS} line segments")
        g = sc.geoms[sc.ngeom]
        mujoco.mjv_initGeom(g, gtype, np.asarray(size, float), np.asarray(pos, float),
                            np.eye(3).reshape(-1), np.asarray(rgba, np.float32))
        if connect is not None:
            mujoco.mjv_connector(g, gtype, connect[0], np.asarray(connect[1], float),
                                 np.asarray(connect[2], float))
        g.emission = 0.0
        g.specular = 0.0
        sc.ngeom += 1

    def render(self, polyline_m, arm_angle_rad: float) -> np.ndarray:
        mujoco = self._mujoco
        pts = np.asarray(polyline_m, float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2 or not np.all(np.isfinite(pts)):
            raise CameraError(f"render: polyline must be (n >= 2, 3) finite points, got shape {pts.shape}")
        if self._gl is None:
            self._gl = _Offscreen(mujoco, self.model, self.width, self.height)
        mujoco.mj_forward(self.model, self.data)
        mujoco.mjv_updateScene(self.model, self.data, self._opt, self._pert, self._cam,
                               mujoco.mjtCatBit.mjCAT_ALL.value, self.scene)
        cap = mujoco.mjtGeom.mjGEOM_CAPSULE
        tow_r = float(np.hypot(*pts[1, :2]))
        a = float(arm_angle_rad)
        tow = np.array([tow_r * math.cos(a), tow_r * math.sin(a), pts[1, 2]])
        zero = np.zeros(3)
        self._add(cap, zero, zero, ARM_RGBA, (ARM_RADIUS_M, pts[0], tow))
        for p, q in zip(pts[1:-1], pts[2:]):
            if np.linalg.norm(q - p) > 1e-9:
                self._add(cap, zero, zero, LINE_RGBA, (self.line_radius_m, p, q))
        if self.bead:
            self._add(mujoco.mjtGeom.mjGEOM_SPHERE, [self.bead_radius_m] * 3, pts[-1], self.bead_rgba)
        return self._gl.draw(mujoco, self.scene)

    def close(self) -> None:
        if self._gl is not None:
            self._gl.close()
            self._gl = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RenderedCamera:
    """A FrameSource (rigd.camera.frames) that renders the twin: `state()` gives
    (time_s, arm_angle_rad, polyline_m) now; each read() renders it and stamps the frame
    with that time (the session's clock)."""

    def __init__(self, name: str, scene: Scene, state: Callable[[], tuple]):
        self.name = name
        self.scene = scene
        self.state = state
        self.width = scene.width
        self.height = scene.height
        self.fps = float(scene.pose.fps)
        self._index = 0
        self._closed = False

    def read(self) -> Frame | None:
        if self._closed:
            raise CameraError(f"camera {self.name}: read after close")
        got = self.state()
        if got is None:            # the state's source has ended: a finite camera
            return None
        time_s, angle, polyline = got
        image = self.scene.render(polyline, angle)
        frame = Frame(image=image, host_s=float(time_s), index=self._index)
        self._index += 1
        return frame

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.scene.close()


# ---------------------------------------------------------------------- the command
def steady_polyline(cfg, omega: float, spinup_s: float = 3.0, settle_s: float = 5.0):
    """(time_s, arm_angle_rad, polyline_m) of the twin spun up smoothly to `omega` in
    `spinup_s` and left `settle_s` to settle (a few seconds suffice for a picture; `rigd twin
    steady` is the rigorous settling)."""
    from rigd.twin.engine import Twin
    from rigd.twin.motion import ConstantSpeed
    twin = Twin(cfg)
    if omega > 0:
        twin.follow(ConstantSpeed(omega, spinup_s), spinup_s + settle_s, None)
    o = twin.observe()
    return o.time_s, o.arm_angle_rad, o.polyline_m


def register(csub) -> None:
    p = csub.add_parser("render", help="render the steady twin as a camera would see it (MuJoCo, headless)")
    p.add_argument("--preset", default="spiderwire-58in", help="named tether preset (default %(default)s)")
    p.add_argument("--config", metavar="FILE.toml", help="twin TOML over the preset")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="SI override of one twin key (repeatable)")
    p.add_argument("--omega", type=float, required=True, metavar="W", help="arm speed, rad/s")
    p.add_argument("--pose", default="side", metavar="side|FILE.toml",
                   help="camera pose: the thesis's side view (default) or a TOML of CameraPose's fields")
    p.add_argument("--distance-m", type=float, default=3.0, help="side view: camera to axis, m (default %(default)s)")
    p.add_argument("--board", action="store_true",
                   help="hang the default board (7x5, 40 mm) in the plane of the axis, as for the pose image")
    p.add_argument("--no-bead", action="store_true", help="no bead at the tip")
    p.add_argument("--settle-s", type=float, default=5.0, help="s of settling after a 3 s spin-up (default %(default)s)")
    p.add_argument("--detect", action="store_true", help="draw the detection on the frame (line green, tip yellow)")
    p.add_argument("-o", "--output", required=True, metavar="FRAME.png", help="the image to write (.png or .jpg)")
    p.set_defaults(func=cmd_render)


def cmd_render(args: argparse.Namespace) -> int:
    from rigd.plots.output import check_output
    from rigd.twin.presets import load_twin_config
    out = check_output(args.output, "-o", (".png", ".jpg", ".jpeg"))
    if not (math.isfinite(args.omega) and 0 <= args.omega <= 200):
        raise ConfigError(f"--omega {args.omega:g}: speeds are 0 to 200 rad/s")
    if not (math.isfinite(args.settle_s) and 0 <= args.settle_s <= 600):
        raise ConfigError(f"--settle-s {args.settle_s:g}: 0 to 600 s")
    if not (math.isfinite(args.distance_m) and 0.1 <= args.distance_m <= 100):
        raise ConfigError(f"--distance-m {args.distance_m:g}: 0.1 to 100 m")
    cfg = load_twin_config(args.preset, args.config, args.overrides)
    if args.pose == "side":
        pose = side_view(cfg.tow_radius, cfg.tether.length, args.distance_m)
    else:
        pose = CameraPose.load(args.pose)
    board = BoardSpec() if args.board else None
    # the board hangs just off the axis, on the camera's side of the arm's plane, below the arm
    board_pose = BoardPose(origin_m=[0.02, 0.0, -0.05]) if args.board else None
    t, angle, line = steady_polyline(cfg, args.omega, settle_s=args.settle_s)
    import cv2
    with Scene(pose, board=board, board_pose=board_pose, bead=not args.no_bead) as scene:
        image = scene.render(line, angle)
    found = ""
    if args.detect:
        from rigd.camera.detect import DetectSettings, detect, draw
        det = detect(image, DetectSettings(bead=not args.no_bead))
        image = draw(image, det)
        true_px = pose.calibration().project([line[-1]])[0]
        found = (f", tip found ({det.tip_from}) {math.dist(det.tip_px, true_px):.2f} px from the true tip's "
                 "projection" if det.found else ", no tip found")
    if not cv2.imwrite(str(out), image):
        raise ConfigError(f"-o {out}: could not write the image")
    tip = line[-1]
    print(f"{out}: {pose.width}x{pose.height}, omega {args.omega:g} rad/s at t = {t:.2f} s, "
          f"tip radius {math.hypot(tip[0], tip[1]):.3f} m, camera at "
          f"({pose.position_m[0]:.3f}, {pose.position_m[1]:.3f}, {pose.position_m[2]:.3f}) m{found}")
    return 0
