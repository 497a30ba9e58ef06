"""A calibrated camera: its intrinsics (OpenCV's pinhole model with distortion) and its pose in
the rig's frame, saved as TOML by `rigd camera calibrate` and read by runs and measurements.

The rig's frame is the twin's world frame: z up along the rotation axis, the origin on the axis
at the arm's height, the tow point at (tow_radius, 0, 0) when the arm's angle is 0. SI units.
The pose is OpenCV's: a point x in the rig's frame is x_cam = R x + t in the camera's frame
(z along the optical axis, x right, y down in the image), R = Rodrigues(rvec)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from rigd.config import ConfigError, read_toml, validate


class CameraCalibration(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = "camera"
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    camera_matrix: list[list[float]]                 # 3x3, pixels
    dist_coeffs: list[float] = Field(default_factory=lambda: [0.0] * 5)
    rvec: list[float] = Field(min_length=3, max_length=3)    # rig -> camera rotation (Rodrigues)
    tvec: list[float] = Field(min_length=3, max_length=3)    # rig -> camera translation, m
    reprojection_error_px: float | None = None       # RMS of the intrinsic calibration
    pose_reprojection_error_px: float | None = None  # RMS of the board image that gave the pose
    images_used: int | None = None
    board: dict | None = None                        # the board it was calibrated with

    @field_validator("camera_matrix")
    @classmethod
    def _three_by_three(cls, v):
        if len(v) != 3 or any(len(row) != 3 for row in v):
            raise ValueError("must be 3x3")
        if not all(math.isfinite(x) for row in v for x in row) or v[0][0] <= 0 or v[1][1] <= 0:
            raise ValueError("needs finite entries and positive focal lengths")
        if list(v[2]) != [0.0, 0.0, 1.0] or v[1][0] != 0.0:
            raise ValueError("must be a pinhole camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
        return v

    @field_validator("dist_coeffs")
    @classmethod
    def _opencv_lengths(cls, v):
        if len(v) not in (4, 5, 8, 12, 14):          # the lengths OpenCV's models take
            raise ValueError(f"has {len(v)} coefficients; OpenCV takes 4, 5, 8, 12 or 14")
        if not all(math.isfinite(x) for x in v):
            raise ValueError("must be finite")
        return v

    @field_validator("rvec", "tvec")
    @classmethod
    def _finite(cls, v):
        if not all(math.isfinite(x) for x in v):
            raise ValueError("must be finite")
        return v

    # ------------------------------------------------------------------ geometry
    @property
    def K(self) -> np.ndarray:
        return np.asarray(self.camera_matrix, float)

    @property
    def dist(self) -> np.ndarray:
        return np.asarray(self.dist_coeffs, float)

    @property
    def R(self) -> np.ndarray:
        import cv2
        return cv2.Rodrigues(np.asarray(self.rvec, float))[0]

    @property
    def t(self) -> np.ndarray:
        return np.asarray(self.tvec, float)

    @property
    def position_m(self) -> np.ndarray:
        """The camera's centre in the rig's frame."""
        return -self.R.T @ self.t

    @property
    def view_direction(self) -> np.ndarray:
        """Unit vector of the optical axis in the rig's frame."""
        return self.R.T @ np.array([0.0, 0.0, 1.0])

    def project(self, points_m) -> np.ndarray:
        """(N, 3) points in the rig's frame -> (N, 2) pixels."""
        import cv2
        pts = np.asarray(points_m, float).reshape(-1, 1, 3)
        px, _ = cv2.projectPoints(pts, np.asarray(self.rvec, float), self.t, self.K, self.dist)
        return px.reshape(-1, 2)

    def rays(self, pixels) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) pixels -> (origin (3,), unit directions (N, 3)) in the rig's frame."""
        import cv2
        px = np.asarray(pixels, float).reshape(-1, 1, 2)
        norm = cv2.undistortPoints(px, self.K, self.dist).reshape(-1, 2)
        d_cam = np.column_stack([norm, np.ones(len(norm))])
        d = d_cam @ self.R                        # R^T d for each row
        return self.position_m, d / np.linalg.norm(d, axis=1, keepdims=True)

    def pixel_size_m(self, distance_m: float) -> float:
        """The size one pixel covers at this distance along the optical axis."""
        return distance_m / float(self.K[0, 0])

    # ------------------------------------------------------------------ files
    def to_toml(self) -> str:
        def num(x):
            return repr(float(x))

        lines = ["# rigd camera calibration (rigd camera calibrate): intrinsics and the pose in the rig's",
                 "# frame (x_cam = R(rvec) x_rig + tvec; metres, pixels)",
                 f"name = {json.dumps(self.name)}",        # a TOML basic string is a JSON string
                 f"width = {self.width}", f"height = {self.height}",
                 "camera_matrix = [" + ", ".join("[" + ", ".join(num(x) for x in row) + "]"
                                                 for row in self.camera_matrix) + "]",
                 "dist_coeffs = [" + ", ".join(num(x) for x in self.dist_coeffs) + "]",
                 "rvec = [" + ", ".join(num(x) for x in self.rvec) + "]",
                 "tvec = [" + ", ".join(num(x) for x in self.tvec) + "]"]
        for key in ("reprojection_error_px", "pose_reprojection_error_px"):
            if getattr(self, key) is not None:
                lines.append(f"{key} = {num(getattr(self, key))}")
        if self.images_used is not None:
            lines.append(f"images_used = {self.images_used}")
        pos = self.position_m
        lines.append(f"# camera centre in the rig's frame: ({pos[0]:.4f}, {pos[1]:.4f}, {pos[2]:.4f}) m")
        if self.board:
            lines.append("")
            lines.append("[board]")
            for k, v in self.board.items():
                lines.append(f"{k} = {json.dumps(v)}")
        return "\n".join(lines) + "\n"

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_toml())

    @classmethod
    def load(cls, path: str | Path) -> "CameraCalibration":
        path = Path(path)
        if not path.exists():
            raise ConfigError(f"{path}: no such calibration file (rigd camera calibrate writes one)")
        return validate(read_toml(path), str(path), cls)
