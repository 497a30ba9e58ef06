"""Find the line and its tip in a frame: a dark thread hanging in front of a plain light
backdrop, and optionally a small coloured bead at its lower end.

The tip is the bead's centre when a bead is found (sub-pixel: the centroid of its pixels),
else the lowest pixel of the line (a hanging line's lower end is its lowest point in a
camera that is upright). A thread much thinner than a pixel barely darkens it: the bead is
what makes the tip measurable at lab distances (README, "Cameras").

Thresholds are relative to the backdrop's own brightness (its median), so a dimmer room
needs no retuning; what is darker than the backdrop by `line_contrast` is line.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class DetectSettings:
    bead: bool = True                    # look for a bead at the tip
    # the bead's colour as HSV ranges (OpenCV: H 0..180); red wraps around 0
    bead_hsv: tuple = (((0, 120, 70), (10, 255, 255)), ((170, 120, 70), (180, 255, 255)))
    bead_min_px: int = 6                 # smaller blobs are noise
    bead_max_px: int = 5000
    line_contrast: float = 0.35          # line: darker than the backdrop's median by this share
    line_min_px: int = 30                # a line component must have this many pixels
    roi: tuple | None = None             # (x0, y0, x1, y1): look only here (e.g. leave out the arm)
    max_points: int = 120                # line points kept for the overlay


@dataclass
class Detection:
    tip_px: tuple[float, float] | None   # (x, y) pixels, None when nothing was found
    tip_from: str | None                 # "bead" or "line"
    line_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))   # (N, 2) line pixels, top to bottom
    bead_area_px: int = 0
    line_area_px: int = 0

    @property
    def found(self) -> bool:
        return self.tip_px is not None


def detect(image: np.ndarray, settings: DetectSettings | None = None) -> Detection:
    """The line and its tip in one BGR frame."""
    import cv2
    s = settings or DetectSettings()
    h, w = image.shape[:2]
    x0, y0, x1, y1 = s.roi if s.roi else (0, 0, w, h)
    view = image[y0:y1, x0:x1]
    bead_mask = None
    tip, tip_from, bead_area = None, None, 0
    if s.bead:
        hsv = cv2.cvtColor(view, cv2.COLOR_BGR2HSV)
        bead_mask = np.zeros(view.shape[:2], np.uint8)
        for lo, hi in s.bead_hsv:
            bead_mask |= cv2.inRange(hsv, np.array(lo, np.uint8), np.array(hi, np.uint8))
        n, labels, stats, centroids = cv2.connectedComponentsWithStats(bead_mask, connectivity=8)
        areas = stats[1:, cv2.CC_STAT_AREA]
        ok = np.flatnonzero((areas >= s.bead_min_px) & (areas <= s.bead_max_px)) + 1
        if len(ok):
            best = ok[np.argmax(stats[ok, cv2.CC_STAT_AREA])]
            bead_area = int(stats[best, cv2.CC_STAT_AREA])
            cx, cy = centroids[best]
            tip, tip_from = (float(cx) + x0, float(cy) + y0), "bead"
    gray = cv2.cvtColor(view, cv2.COLOR_BGR2GRAY)
    backdrop = float(np.median(gray))
    dark = (gray < backdrop * (1.0 - s.line_contrast)).astype(np.uint8)
    if bead_mask is not None:
        dark[bead_mask > 0] = 0
    n, labels, stats, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
    line_px, line_area = np.zeros((0, 2)), 0
    if n > 1:
        areas = stats[1:, cv2.CC_STAT_AREA]
        best = int(np.argmax(areas)) + 1
        if areas[best - 1] >= s.line_min_px:
            ys, xs = np.nonzero(labels == best)
            line_area = int(len(xs))
            order = np.argsort(ys, kind="stable")
            xs, ys = xs[order], ys[order]
            if tip is None:
                low = ys == ys[-1]                 # the lowest row: its middle pixel
                tip, tip_from = (float(np.mean(xs[low])) + x0, float(ys[-1]) + y0), "line"
            # the overlay: the line's mean x in evenly spaced rows
            rows = np.unique(ys)
            take = rows[np.linspace(0, len(rows) - 1, min(s.max_points, len(rows))).round().astype(int)]
            line_px = np.array([[xs[ys == r].mean() + x0, r + y0] for r in take], float)
    return Detection(tip, tip_from, line_px, bead_area, line_area)


def draw(image: np.ndarray, det: Detection) -> np.ndarray:
    """A copy of the frame with the detection drawn on it (line green, tip a yellow circle)."""
    import cv2
    out = image.copy()
    if len(det.line_px) > 1:
        cv2.polylines(out, [det.line_px.round().astype(np.int32).reshape(-1, 1, 2)], False, (0, 200, 0), 1,
                      cv2.LINE_AA)
    if det.tip_px is not None:
        c = (int(round(det.tip_px[0])), int(round(det.tip_px[1])))
        cv2.circle(out, c, 9, (0, 230, 255), 2, cv2.LINE_AA)
        cv2.putText(out, det.tip_from or "", (c[0] + 12, c[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (0, 230, 255), 1, cv2.LINE_AA)
    return out
