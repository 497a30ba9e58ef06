"""Find the line and its tip in a frame: a dark thread hanging in front of a plain light
backdrop, and optionally a small coloured bead at its lower end.

The tip is the bead's centre (sub-pixel: its pixels weighted by colour), or, with
`bead=False`, the lowest pixel of the line (a hanging line's lower end is its lowest point in
a camera that is upright). Looking for a bead and not finding one gives no tip: the line's
lowest pixel is no stand-in, since a faint sub-pixel line ends where its contrast fades. A thread much thinner than a pixel barely darkens it: the bead is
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
    bead_min_px: int = 2                 # smaller blobs are noise (a 4 mm bead at 3 m is ~5 px)
    bead_max_px: int = 5000
    line_contrast: float = 0.2           # line: darker than the backdrop's median by this share (a
                                         # sub-pixel line darkens its pixels by a fraction only)
    line_min_px: int = 30                # a line component must have this many pixels
    roi: tuple | None = None             # (x0, y0, x1, y1): look only here (e.g. leave out the arm)
    max_points: int = 300                # line pixels kept for the overlay


@dataclass
class Detection:
    tip_px: tuple[float, float] | None   # (x, y) pixels, None when nothing was found
    tip_from: str | None                 # "bead" or "line"
    line_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))   # (N, 2) line pixels, a sample, unordered
    bead_area_px: int = 0
    line_area_px: int = 0

    @property
    def found(self) -> bool:
        return self.tip_px is not None


def _components(mask: np.ndarray):
    """Connected components of a mostly empty mask, on the crop that holds its pixels (the
    whole frame costs ~3 ms a call): (labels, stats, offset (x, y)) or None when empty."""
    import cv2
    x, y, w, h = cv2.boundingRect(mask)
    if w == 0 or h == 0:
        return None
    crop = mask[y:y + h, x:x + w]
    _, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(crop, 8, cv2.CV_32S, cv2.CCL_BBDT)
    return labels, stats, (x, y)


def detect(image: np.ndarray, settings: DetectSettings | None = None) -> Detection:
    """The line and its tip in one BGR frame (~7-9 ms of CPU at 640x480 here: bench/bench_camera.py)."""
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
        found = _components(bead_mask)
        if found is not None:
            labels, stats, (ox, oy) = found
            areas = stats[1:, cv2.CC_STAT_AREA]
            ok = np.flatnonzero((areas >= s.bead_min_px) & (areas <= s.bead_max_px)) + 1
            if len(ok):
                best = ok[np.argmax(stats[ok, cv2.CC_STAT_AREA])]
                bead_area = int(stats[best, cv2.CC_STAT_AREA])
                blob = np.zeros(view.shape[:2], bool)
                blob[oy:oy + labels.shape[0], ox:ox + labels.shape[1]] = labels == best
                st = stats[best].copy()
                st[0] += ox
                st[1] += oy
                cx, cy = _weighted_centre(view, blob, st)
                tip, tip_from = (cx + x0, cy + y0), "bead"
    gray = cv2.cvtColor(view, cv2.COLOR_BGR2GRAY)
    backdrop = float(np.median(gray[::7, ::7]))       # a sample is plenty for a plain backdrop
    _, dark = cv2.threshold(gray, backdrop * (1.0 - s.line_contrast), 1, cv2.THRESH_BINARY_INV)
    if bead_mask is not None and bead_area:
        dark = cv2.subtract(dark, bead_mask)       # saturates: bead pixels are not line
    line_px, line_area = np.zeros((0, 2)), 0
    found = _components(dark)
    if found is not None and len(found[1]) > 1:
        labels, stats, (ox, oy) = found
        areas = stats[1:, cv2.CC_STAT_AREA]
        best = int(np.argmax(areas)) + 1
        if areas[best - 1] >= s.line_min_px:
            ys, xs = np.nonzero(labels == best)
            xs, ys = xs + ox, ys + oy
            line_area = int(len(xs))
            order = np.argsort(ys, kind="stable")
            xs, ys = xs[order], ys[order]
            if tip is None and not s.bead:         # looking for a bead and not finding it: no tip
                low = ys == ys[-1]                 # the lowest row: its middle pixel
                tip, tip_from = (float(np.mean(xs[low])) + x0, float(ys[-1]) + y0), "line"
            # the overlay: an even sample of the line's pixels (a whirling line doubles back on
            # itself in a side view, so no one ordering of rows or columns traces it)
            take = np.linspace(0, len(xs) - 1, min(s.max_points, len(xs))).round().astype(int)
            line_px = np.column_stack([xs[take] + x0, ys[take] + y0]).astype(float)
    return Detection(tip, tip_from, line_px, bead_area, line_area)


def _weighted_centre(view: np.ndarray, blob: np.ndarray, stat) -> tuple[float, float]:
    """The bead's centre weighted by colourfulness (max - min of B, G, R) over the blob grown
    by 2 px: its anti-aliased rim counts by how much bead each pixel holds, which a binary
    mask's centroid cannot (0.15 px off against ~0.02 px)."""
    import cv2
    x, y, w, h = (int(v) for v in stat[:4])
    xa, ya = max(x - 3, 0), max(y - 3, 0)
    xb, yb = min(x + w + 3, view.shape[1]), min(y + h + 3, view.shape[0])
    patch = view[ya:yb, xa:xb].astype(np.float32)
    chroma = patch.max(axis=2) - patch.min(axis=2)
    grown = cv2.dilate(blob[ya:yb, xa:xb].astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    background = float(np.median(chroma[~grown])) if (~grown).any() else 0.0
    wts = np.where(grown, np.clip(chroma - background, 0.0, None), 0.0)
    total = float(wts.sum())
    if total <= 0:
        ys, xs = np.nonzero(blob[ya:yb, xa:xb])
        return float(xs.mean()) + xa, float(ys.mean()) + ya
    ys, xs = np.mgrid[ya:yb, xa:xb]
    return float((wts * xs).sum() / total), float((wts * ys).sum() / total)


def draw(image: np.ndarray, det: Detection) -> np.ndarray:
    """A copy of the frame with the detection drawn on it (line pixels green, tip a yellow circle)."""
    import cv2
    out = image.copy()
    for x, y in det.line_px.round().astype(int):
        out[y, x] = (0, 200, 0)
    if det.tip_px is not None:
        c = (int(round(det.tip_px[0])), int(round(det.tip_px[1])))
        cv2.circle(out, c, 9, (0, 230, 255), 2, cv2.LINE_AA)
        cv2.putText(out, det.tip_from or "", (c[0] + 12, c[1] + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (0, 230, 255), 1, cv2.LINE_AA)
    return out


def register(csub) -> None:
    p = csub.add_parser("detect", help="find the line and its tip in a camera image (check a setup)")
    p.add_argument("image", help="a frame from the camera (PNG or JPEG), e.g. saved from `rigd view`")
    p.add_argument("--no-bead", action="store_true", help="the line has no bead: its lowest point is the tip")
    p.add_argument("-o", "--output", metavar="OUT.png", help="write the image with the detection drawn on it")
    p.add_argument("--json", action="store_true", help="the detection as JSON")
    p.set_defaults(func=cmd_detect)


def cmd_detect(args) -> int:
    import json
    from pathlib import Path

    import cv2

    from rigd.config import ConfigError
    from rigd.plots.output import check_output
    out = check_output(args.output, "-o", (".png", ".jpg", ".jpeg")) if args.output else None
    path = Path(args.image)
    if not path.is_file():
        raise ConfigError(f"{path}: no such image file")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ConfigError(f"{path}: not an image OpenCV can read")
    det = detect(image, DetectSettings(bead=not args.no_bead))
    if out is not None and not cv2.imwrite(str(out), draw(image, det)):
        raise ConfigError(f"-o {out}: could not write the image")
    if args.json:
        print(json.dumps({"image": str(path), "tip_px": det.tip_px, "tip_from": det.tip_from,
                          "bead_area_px": det.bead_area_px, "line_area_px": det.line_area_px,
                          "line_px": det.line_px.round(2).tolist()}, indent=2))
    elif det.found:
        print(f"{path}: tip at ({det.tip_px[0]:.2f}, {det.tip_px[1]:.2f}) px from the {det.tip_from} "
              f"({det.bead_area_px} bead px, {det.line_area_px} line px)" + (f"; drawn in {out}" if out else ""))
    else:
        print(f"{path}: no tip found ({det.bead_area_px} bead px, {det.line_area_px} line px): a plain light "
              "backdrop behind the line, and a red bead at its end, are what detection needs"
              + (f"; drawn in {out}" if out else ""))
    return 0 if det.found else 1
