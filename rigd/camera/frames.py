"""The one small interface every camera backend implements (the python-can virtual-bus idea:
a V4L2 device, a replayed file and the rendered twin look the same to everything else)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class CameraError(RuntimeError):
    """A camera that cannot be used (missing, busy, stopped, a bad file); one line naming it."""


@dataclass(frozen=True)
class Frame:
    image: np.ndarray          # (height, width, 3) uint8, BGR (OpenCV's order)
    host_s: float              # when it was captured: time.monotonic() (real time), or the
                               # session's clock (virtual time: the device's own time)
    index: int                 # the source's frame number, from 0; a gap is a dropped frame

    @property
    def image_shape(self) -> tuple:
        """As rigd.camera.capture_process.FrameInfo has it (a frame captured in another process)."""
        return self.image.shape


class FrameSource(Protocol):
    """A camera.

    `name`            the name runs and recordings use (`--camera NAME=DEVICE`).
    `width`, `height` pixels of every frame it returns.
    `fps`             the nominal frame rate.
    `read()`          the next frame, blocking until it is there; None at the end of a finite
                      source (a replayed file); CameraError when the device fails or stops.
    `close()`         release the device; idempotent.
    """
    name: str
    width: int
    height: int
    fps: float

    def read(self) -> Frame | None: ...
    def close(self) -> None: ...
