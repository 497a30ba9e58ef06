"""The calibration board (a printed ChArUco board: the modern form of the thesis's hanging
measuring chart) and where it hangs in the rig's frame.

`BoardSpec` is the board as printed: squares, their size, the markers' size and dictionary.
Its object points are OpenCV's: the origin is the board's top-left outer corner as printed
(`BoardSpec.image`: row 0 at the top), x along the first row of squares (to the right on the
print), y down the print, z into the board (away from whoever looks at its face).

`BoardPose` is where the board is for the one image that locates the camera in the rig's
frame. The stated procedure (as the thesis hung its measuring chart):

  1. Hang the board flat in the vertical plane through the rotation axis, its face towards
     the camera (or clamp it flat against the arm, the arm stopped at a known angle), its
     top edge level. With the arm at angle 0 along +x, that plane is y = 0 for a camera on
     the -y side; the board's x axis is then (1, 0, 0) and its y axis (0, 0, -1) (the print's
     "down" is down).
  2. Measure where the board's origin corner (the printed top-left outer corner) is
     relative to the axis and the arm: how far out from the axis along the arm (x), how far
     off the arm's vertical plane (y, 0 when it hangs in it), and how far above (+) or below
     (-) the arm's height (z). Metres, in the rig's frame (z up the axis, origin on the axis
     at the arm's height).
  3. Take one image of the board there with the camera in its measuring place
     (`rigd camera calibrate --pose-image IMAGE --board-origin X,Y,Z --board-x-axis 1,0,0
     --board-y-axis 0,0,-1`); the camera must not move afterwards.

The error in the measured origin goes straight into the camera's position (a 1 mm error in
the tape measure is a 1 mm error in every point measured); a tilt of the board goes into
its rotation, so hang it plumb (a small spirit level on its top edge).
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

# The predefined ArUco dictionaries OpenCV ships (cv2.aruco.DICT_*), checked without cv2.
_DICTS = tuple(f"DICT_{b}X{b}_{n}" for b in (4, 5, 6, 7) for n in (50, 100, 250, 1000)) + (
    "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_16h5", "DICT_APRILTAG_25h9", "DICT_APRILTAG_36h10",
    "DICT_APRILTAG_36h11", "DICT_ARUCO_MIP_36h12")


class BoardSpec(BaseModel):
    """A ChArUco board: squares_x by squares_y squares of square_m, ArUco markers of marker_m
    in the white squares, from `dictionary` (OpenCV's name, e.g. "DICT_5X5_100")."""
    model_config = ConfigDict(extra="forbid")

    squares_x: int = Field(7, ge=3, le=40)
    squares_y: int = Field(5, ge=3, le=40)
    square_m: float = Field(0.040, gt=0.0, le=2.0)
    marker_m: float = Field(0.030, gt=0.0)
    dictionary: str = "DICT_5X5_100"

    @field_validator("dictionary")
    @classmethod
    def _known_dictionary(cls, v):
        if v not in _DICTS:
            raise ValueError(f"unknown ArUco dictionary {v!r} (e.g. DICT_5X5_100, DICT_4X4_50)")
        return v

    @model_validator(mode="after")
    def _fits(self):
        if not self.marker_m < self.square_m:
            raise ValueError(f"marker_m {self.marker_m:g} must be smaller than square_m {self.square_m:g}")
        if self.marker_m < 0.3 * self.square_m:
            raise ValueError(f"marker_m {self.marker_m:g} is under 0.3 of square_m {self.square_m:g}: "
                             "too small to read")
        markers = self.squares_x * self.squares_y // 2
        size = int(self.dictionary.rsplit("_", 1)[1]) if self.dictionary[5].isdigit() else None
        if size is not None and markers > size:
            raise ValueError(f"{self.squares_x}x{self.squares_y} squares need {markers} markers; "
                             f"{self.dictionary} has {size}")
        return self

    # ------------------------------------------------------------------ derived
    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @property
    def corner_count(self) -> int:
        """Inner (ChArUco) corners: the points calibration uses."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    def describe(self) -> str:
        return (f"{self.squares_x}x{self.squares_y} ChArUco, {self.square_m * 1e3:g} mm squares, "
                f"{self.marker_m * 1e3:g} mm markers, {self.dictionary}")

    def cv_board(self):
        import cv2
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, d)

    def image(self, pixels_per_m: float, margin_m: float = 0.0) -> np.ndarray:
        """The board to print (or to texture a rendered board with): (H, W) uint8 grey, the
        object-point origin at the top-left corner of the squares, `margin_m` of white around.
        A square is a whole number of pixels so the print's scale is exact."""
        sq = int(round(self.square_m * pixels_per_m))
        if sq < 8:
            raise ValueError(f"{pixels_per_m:g} pixels per metre gives {sq} px squares; at least 8 needed")
        margin = int(round(margin_m * sq / self.square_m))
        w, h = self.squares_x * sq + 2 * margin, self.squares_y * sq + 2 * margin
        return self.cv_board().generateImage((w, h), marginSize=margin, borderBits=1)

    def detect(self, image: np.ndarray):
        """ChArUco corners in an image: (corners (N, 2) float32 px, ids (N,) int32), or None
        when no corner is found. Colour (BGR) or grey."""
        import cv2
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _, _ = cv2.aruco.CharucoDetector(self.cv_board()).detectBoard(grey)
        if corners is None or ids is None or len(ids) == 0:
            return None
        return corners.reshape(-1, 2).astype(np.float32), ids.reshape(-1).astype(np.int32)

    def object_points(self, ids) -> np.ndarray:
        """(N, 3) board-frame positions (m) of the ChArUco corners with these ids."""
        all_pts = np.asarray(self.cv_board().getChessboardCorners(), float).reshape(-1, 3)
        return all_pts[np.asarray(ids, int).reshape(-1)]

    def as_dict(self) -> dict:
        return self.model_dump()


def _unit3(v, what: str) -> list[float]:
    a = np.asarray(v, float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} needs three finite numbers")
    return [float(x) for x in a]


class BoardPose(BaseModel):
    """The board's placement in the rig's frame: `origin_m` its object-point origin (the
    printed top-left outer corner), `x_axis` and `y_axis` its x (along the first row) and y
    (down the print) directions as rig-frame unit vectors. Default: hanging in the plane
    y = 0, print upright, facing a camera on the -y side, its origin on the axis at the
    arm's height."""
    model_config = ConfigDict(extra="forbid")

    origin_m: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    x_axis: list[float] = Field(default_factory=lambda: [1.0, 0.0, 0.0])
    y_axis: list[float] = Field(default_factory=lambda: [0.0, 0.0, -1.0])

    TOLERANCE: ClassVar[float] = 0.01   # |x| and |y| within 1 % of 1, x.y within 0.01 (~0.6 degree)

    @field_validator("origin_m")
    @classmethod
    def _origin(cls, v):
        return _unit3(v, "origin_m")

    @field_validator("x_axis", "y_axis")
    @classmethod
    def _axis(cls, v, info):
        a = np.asarray(_unit3(v, info.field_name))
        if abs(np.linalg.norm(a) - 1.0) > cls.TOLERANCE:
            raise ValueError(f"{info.field_name} must be a unit vector (its length is {np.linalg.norm(a):.4g})")
        return [float(x) for x in a / np.linalg.norm(a)]

    @model_validator(mode="after")
    def _orthogonal(self):
        dot = float(np.dot(self.x_axis, self.y_axis))
        if abs(dot) > self.TOLERANCE:
            raise ValueError(f"x_axis and y_axis must be perpendicular (x.y = {dot:.4g})")
        return self

    @property
    def rotation(self) -> np.ndarray:
        """3x3: columns the board's x, y, z in the rig's frame (exactly orthonormal: y is
        made perpendicular to x, z = x cross y)."""
        x = np.asarray(self.x_axis)
        y = np.asarray(self.y_axis) - np.dot(self.y_axis, x) * x
        y /= np.linalg.norm(y)
        return np.column_stack([x, y, np.cross(x, y)])

    def transform(self) -> np.ndarray:
        """4x4 board -> rig: p_rig = T @ [p_board, 1]."""
        t = np.eye(4)
        t[:3, :3] = self.rotation
        t[:3, 3] = self.origin_m
        return t

    def to_rig(self, points_board) -> np.ndarray:
        """(N, 3) board-frame points -> rig frame."""
        p = np.asarray(points_board, float).reshape(-1, 3)
        return p @ self.rotation.T + np.asarray(self.origin_m)

    @classmethod
    def from_transform(cls, t) -> "BoardPose":
        t = np.asarray(t, float)
        return cls(origin_m=list(t[:3, 3]), x_axis=list(t[:3, 0]), y_axis=list(t[:3, 1]))
