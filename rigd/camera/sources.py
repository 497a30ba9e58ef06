"""FrameSource backends: a V4L2 device and a replayed video file or image folder.

cv2 is imported when a source opens, not with this module (`rigd --help` stays fast)."""
from __future__ import annotations

import os
import re
import time
from pathlib import Path

from rigd.camera.frames import CameraError, Frame

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
LIST_HINT = "see `rigd camera list`"


class V4L2Camera:
    """A V4L2 device through OpenCV. `device`: a /dev/videoN path (or a /dev/v4l/by-id link)
    or an index. The driver may grant another mode than the one asked: `granted` holds
    (width, height, fps) as it answered, and `width`/`height` are the frames' own."""

    def __init__(self, name: str, device: str | int, width: int = 640, height: int = 480, fps: float = 30):
        import cv2
        self.name = name
        self.device = device
        self.requested = (int(width), int(height), float(fps))
        path = f"/dev/video{device}" if isinstance(device, int) or str(device).isdigit() else str(device)
        self.path = path
        if not os.path.exists(path):
            raise CameraError(f"camera {name}: no device {path} ({LIST_HINT})")
        if not os.access(path, os.R_OK | os.W_OK):
            raise CameraError(f"camera {name}: {path} is not permitted to this user "
                              "(add the user to group video, then log in again)")
        self._cap = cv2.VideoCapture(int(device) if str(device).isdigit() else path, cv2.CAP_V4L2)
        self._closed = False
        if not self._cap.isOpened():
            self.close()
            raise CameraError(f"camera {name}: {path} exists but does not open: busy (another "
                              f"program has it?) or not a capture node ({LIST_HINT})")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self._cap.set(cv2.CAP_PROP_FPS, fps)
        self._cap.set(cv2.CAP_PROP_BUFFERSIZE, 2)      # a late reader gets fresh frames, not old ones
        self._pos_msec = cv2.CAP_PROP_POS_MSEC
        # the first frame proves the device streams (an opened but busy device fails here)
        if not self._cap.grab():
            self.close()
            raise CameraError(f"camera {name}: {path} opens but gives no frames: busy (another "
                              f"program streams from it?) or unplugged ({LIST_HINT})")
        self._first = self._retrieve(time.monotonic())
        if self._first is None:
            self.close()
            raise CameraError(f"camera {name}: {path} gives no image (busy or unsupported mode)")
        g_fps = self._cap.get(cv2.CAP_PROP_FPS) or fps
        self.height, self.width = self._first.image.shape[:2]
        self.fps = float(g_fps)
        self.granted = (self.width, self.height, self.fps)
        self._last_ms: float | None = self._driver_ms()
        self._last_index = 0

    def _driver_ms(self) -> float | None:
        # the V4L2 buffer's own time (ms): its steps give the frames the driver dropped
        try:
            ms = float(self._cap.get(self._pos_msec))
        except Exception:
            return None
        return ms if ms > 0 else None

    def _retrieve(self, host_s: float) -> Frame | None:
        ok, image = self._cap.retrieve()
        if not ok or image is None:
            return None
        if image.ndim == 2:                             # a grey camera: the same BGR for everyone
            import cv2
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        return Frame(image=image, host_s=host_s, index=0)

    def read(self) -> Frame | None:
        if self._closed:
            raise CameraError(f"camera {self.name} stopped: closed")
        if self._first is not None:
            f, self._first = self._first, None
            return f
        if not self._cap.grab():
            raise CameraError(f"camera {self.name} stopped: no frame from {self.path} (unplugged?)")
        host_s = time.monotonic()                       # right after the grab: the frame is in
        f = self._retrieve(host_s)
        if f is None:
            raise CameraError(f"camera {self.name} stopped: {self.path} gave no image")
        step = 1
        ms = self._driver_ms()
        if ms is not None and self._last_ms is not None and self.fps > 0:
            # step by step, not from the first: a camera's 29.97 for 30 must not add up to gaps
            step = max(1, round((ms - self._last_ms) * self.fps / 1000.0))
        self._last_ms = ms
        index = self._last_index = self._last_index + step
        return Frame(image=f.image, host_s=host_s, index=index)

    def close(self) -> None:
        if not getattr(self, "_closed", True):
            self._closed = True
            self._cap.release()


class ReplayCamera:
    """A recorded camera: a video file (anything OpenCV's FFmpeg reads) or a folder of images
    (.png/.jpg/.jpeg/.bmp, in name order, numbers compared as numbers). `realtime` paces reads
    at `fps` on the monotonic clock and stamps frames then, as a live camera would; without it
    frames come as fast as they are read, stamped with the file's own time (index / fps).
    `fps`: default the video's own rate (30 for a folder). `loop`: start again at the end (the
    index goes on counting), else read() returns None there."""

    def __init__(self, name: str, path: str | os.PathLike, fps: float | None = None,
                 realtime: bool = True, loop: bool = False):
        import cv2
        self._cv2 = cv2
        self.name = name
        self.path = Path(path)
        self.realtime = realtime
        self.loop = loop
        self._cap = None
        self._files: list[Path] = []
        self._closed = False
        if self.path.is_dir():
            self._files = sorted((p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                                 key=_natural)
            if not self._files:
                raise CameraError(f"camera {name}: no images ({'/'.join(IMAGE_SUFFIXES)}) in folder {self.path}")
            first = self._imread(self._files[0])
            own_fps = 30.0
        elif self.path.is_file():
            self._cap = self._open_video()
            own_fps = self._cap.get(cv2.CAP_PROP_FPS) or 30.0
            ok, first = self._cap.read()
            if not ok or first is None:
                self.close()
                raise CameraError(f"camera {name}: no frames in video {self.path}")
        else:
            raise CameraError(f"camera {name}: no such file or folder {self.path}")
        self.fps = float(fps or own_fps)
        if not self.fps > 0:
            raise CameraError(f"camera {name}: fps must be > 0 (got {fps})")
        self.height, self.width = first.shape[:2]
        self._pending = first                       # the first image, read to learn the size
        self._pos = 1                               # the next position in the file / folder
        self._index = 0
        self._t0: float | None = None

    def _open_video(self):
        cap = self._cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            cap.release()
            raise CameraError(f"camera {self.name}: cannot read video {self.path} (not a video OpenCV reads?)")
        return cap

    def _imread(self, p: Path):
        image = self._cv2.imread(str(p), self._cv2.IMREAD_COLOR)
        if image is None:
            raise CameraError(f"camera {self.name}: cannot read image {p}")
        return image

    def _next_image(self):
        if self._pending is not None:
            image, self._pending = self._pending, None
            return image
        for attempt in range(2):                   # at the end: once more from the start (loop)
            if self._cap is not None:
                ok, image = self._cap.read()
                if ok and image is not None:
                    return image
            elif self._pos < len(self._files):
                p = self._files[self._pos]
                self._pos += 1
                image = self._imread(p)
                if image.shape[:2] != (self.height, self.width):
                    raise CameraError(f"camera {self.name}: image {p} is {image.shape[1]}x{image.shape[0]}, "
                                      f"the folder's first is {self.width}x{self.height}")
                return image
            if not self.loop or attempt:
                return None
            if self._cap is not None:              # a fresh open rewinds every container reliably
                self._cap.release()
                self._cap = self._open_video()
            else:
                self._pos = 0
        return None

    def read(self) -> Frame | None:
        if self._closed:
            raise CameraError(f"camera {self.name} stopped: closed")
        image = self._next_image()
        if image is None:
            return None
        if image.shape[:2] != (self.height, self.width):
            raise CameraError(f"camera {self.name}: frame {self._index} of {self.path} changes size "
                              f"to {image.shape[1]}x{image.shape[0]}")
        index = self._index
        self._index += 1
        if not self.realtime:
            return Frame(image=image, host_s=index / self.fps, index=index)
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        due = self._t0 + index / self.fps
        if due > now:
            time.sleep(due - now)
        elif now - due > 1.0:
            self._t0 = now - index / self.fps      # far behind (the reader paused): pace on from now
        return Frame(image=image, host_s=time.monotonic(), index=index)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self._cap is not None:
                self._cap.release()


def open_source(name: str, spec: str, width: int = 640, height: int = 480, fps: float | None = None):
    """The FrameSource for `--camera NAME=SPEC`: /dev/videoN (or any /dev path) or N -> V4L2Camera;
    an existing video file or image folder -> ReplayCamera (realtime: it stands in for a live
    camera; its own size and rate, or `fps`). ("render:POSE" is handled before this.)"""
    spec = str(spec).strip()
    if spec.isdigit() or spec.startswith("/dev/"):
        return V4L2Camera(name, spec, width=width, height=height, fps=fps or 30)
    p = Path(spec).expanduser()
    if p.is_file() or p.is_dir():
        return ReplayCamera(name, p, fps=fps, realtime=True)
    why = f"no such file or folder {spec!r}" if ("/" in spec or "." in spec) else f"{spec!r} is not a camera"
    raise CameraError(f"camera {name}: {why}; give /dev/videoN or N (a V4L2 camera, {LIST_HINT}), "
                      "a video file or image folder (replayed), or render:POSE (the twin rendered)")


def _natural(p: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]
