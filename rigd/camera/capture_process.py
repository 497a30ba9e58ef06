"""A real-time camera's reading, detection and JPEG encoding in a process of its own.

Why (issue 22 item 3): in a real-time run the control loop thread is at SCHED_FIFO, but a
capture thread shares the interpreter lock with it: py-spy --gil had the camera holding it in
~14 % of samples, and bench/bench_load.py --load 4 --minutes 1 measured the loop's p99 tick
lateness at 10 ms with a replayed camera against 5.5 ms without one. In a child process the
camera's work holds a lock of its own; what crosses into rigd's process per frame is small (a
`FrameInfo`, the Detection, and every 1/image_hz s a JPEG), unpickled by a parent-side thread
into the same bounded queue CaptureThread keeps, behind the same interface (rigd.camera.run
cannot tell them apart).

The child is a fresh interpreter (`python -c` importing this module: fork+exec, never a bare
fork of a process with threads and MuJoCo / OpenGL state). Not multiprocessing's "spawn": it
runs the parent's main script again in the child, and a user's script without a __main__
guard would then open its rig a second time. Two pipes carry multiprocessing Connections:
the child's settings and, closed, the word to stop (rigd gone closes it too); and back, the
frames. The child opens the source again from a picklable description (`source_spec`): the
copy the parent opened to check it is closed first (a V4L2 device is one process's at a
time). A source with no such description (a rendered camera; a test's fake) stays with
CaptureThread. No orphans: the child asks the kernel for SIGTERM when the thread that
started it ends (PR_SET_PDEATHSIG: rigd killed ends that thread too), and it ends between
frames once its control pipe closes.
"""
from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from rigd.camera.frames import CameraError

log = logging.getLogger("rigd.camera")

START_TIMEOUT_S = 60.0            # a spawned interpreter importing numpy and cv2 on a loaded machine


@dataclass(frozen=True)
class FrameInfo:
    """What a consumer reads of a frame captured in the child: no pixels."""
    index: int
    host_s: float                 # time.monotonic() in the child: one clock for every process
    image_shape: tuple            # the image's shape, (height, width, channels)


def source_spec(source) -> tuple[str, dict] | None:
    """A picklable description from which the child opens `source` again, or None (a source
    only this process can have: a rendered camera, a fake)."""
    from rigd.camera.sources import ReplayCamera, V4L2Camera
    if type(source) is ReplayCamera:
        return "replay", {"name": source.name, "path": str(source.path), "fps": source.fps,
                          "realtime": source.realtime, "loop": source.loop}
    if type(source) is V4L2Camera:
        w, h, fps = source.requested
        return "v4l2", {"name": source.name, "device": source.device, "width": w, "height": h, "fps": fps}
    return None


def _open_spec(spec: tuple[str, dict]):
    from rigd.camera.sources import ReplayCamera, V4L2Camera
    kind, kw = spec
    return (ReplayCamera if kind == "replay" else V4L2Camera)(**kw)


class CaptureProcess:
    """CaptureThread's interface (`get_all()`, `stop()`, `stats()`, `alive`, `error`, `frames`,
    `dropped`, `skipped`, `process_errors`, `process_error`, `on_stop(reason)` with the same
    reasons), the work in a child process: it reads the source `source_spec(source)` describes,
    runs `detect(image, settings)` on every frame and JPEG-encodes one every `image_period` s
    (by the frames' host_s; never when it is inf). Items are (FrameInfo, (Detection, jpeg or
    None)), or (FrameInfo, None) where detection raised (counted). `source` (this process's
    copy) is closed when the child starts. `nice`: the child's nice value (its own: no lock is
    shared with the loop now)."""

    def __init__(self, source, settings=None, image_period: float = math.inf, jpeg_quality: int = 70,
                 queue_size: int = 4, on_stop: Callable[[str], None] | None = None, start: bool = True,
                 nice: int | None = 10, cv_threads: int | None = 1):
        if queue_size < 1:
            raise ValueError("queue_size must be >= 1")
        self.spec = source_spec(source)
        if self.spec is None:
            raise ValueError(f"camera {getattr(source, 'name', '?')}: {type(source).__name__} cannot be "
                             "opened in another process (use CaptureThread)")
        self.source = source
        self.name = getattr(source, "name", "camera")
        self.settings = settings
        self.image_period = image_period
        self.jpeg_quality = jpeg_quality
        self.on_stop = on_stop
        self.nice = nice
        self.cv_threads = cv_threads
        self.frames = 0
        self.dropped = 0
        self.skipped = 0
        self.process_errors = 0
        self.process_error: str | None = None
        self.error: str | None = None
        self.process_s = 0.0                      # detection and encoding, in total (in the child)
        self.images = 0                           # JPEGs encoded
        self.pid: int | None = None               # the child's
        self.exitcode: int | None = None
        self._queue: deque = deque()
        self._size = queue_size
        self._lock = threading.Lock()             # the queue and the counts
        self._proc_lock = threading.Lock()        # the child's start against stop()
        self._stop = threading.Event()
        self._first_s: float | None = None
        self._last_s: float | None = None
        self._proc = None
        self._ctrl = None                         # our end of the child's control pipe
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
        if start:
            self.start()

    def start(self) -> "CaptureProcess":
        if not self._thread.is_alive() and not self._stop.is_set():
            self._thread.start()
        return self

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # ------------------------------------------------------------------ the parent's thread
    def _run(self) -> None:
        # the child is started here, not in start(): PR_SET_PDEATHSIG follows the thread that
        # forked it, and this one lives as long as the child does
        reason = None
        try:
            reason = self._serve()
        except Exception as exc:                  # our own bug: the camera's end, said so
            reason = f"camera {self.name} stopped: {type(exc).__name__}: {exc}"
            log.exception("camera %s: capture process", self.name)
            if self._proc is not None:
                self._proc.terminate()
        finally:
            self._reap()
        if reason is not None and not self._stop.is_set():
            self.error = reason
            if self.on_stop is not None:
                try:
                    self.on_stop(reason)
                except Exception:
                    log.exception("camera %s: on_stop failed", self.name)

    def _serve(self) -> str | None:
        from multiprocessing.connection import Connection
        try:
            self.source.close()                   # a V4L2 device is one process's at a time
        except Exception as exc:
            log.warning("camera %s: close failed: %s", self.name, exc)
        data_r, data_w = os.pipe()
        ctrl_r, ctrl_w = os.pipe()
        data, ctrl = Connection(data_r, writable=False), Connection(ctrl_w, readable=False)
        with self._proc_lock:
            try:
                if self._stop.is_set():
                    data.close()
                    ctrl.close()
                    return None
                root = str(Path(__file__).resolve().parents[2])      # the rigd this one is
                boot = (f"import sys; sys.path.insert(0, {root!r}); "
                        f"from rigd.camera.capture_process import _main; _main({data_w}, {ctrl_r}, {os.getpid()})")
                proc = subprocess.Popen([sys.executable, "-c", boot], pass_fds=(data_w, ctrl_r),
                                        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
            except Exception as exc:
                data.close()
                ctrl.close()
                return f"camera {self.name} stopped: its capture process did not start: {type(exc).__name__}: {exc}"
            finally:
                os.close(data_w)                  # the child's ends: ours closed, so its exit is EOF here
                os.close(ctrl_r)
            try:                                  # a few hundred bytes: a pipe takes them at once
                ctrl.send((self.spec, self.settings, self.image_period, self.jpeg_quality, self.nice,
                           self.cv_threads))
            except OSError:                       # it died at once: EOF below says how
                pass
            self._proc, self._ctrl = proc, ctrl
        data_r = data
        last_index = None
        while True:
            try:
                msg = data_r.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            if kind == "frame":
                _, info, result, process_s, images, error = msg
                if last_index is not None and info.index > last_index + 1:
                    self.skipped += info.index - last_index - 1
                last_index = info.index
                self.process_s, self.images = process_s, images
                if result is None:
                    self.process_errors += 1
                    if self.process_error is None and error:
                        self.process_error = error
                        log.warning("camera %s: detection failed: %s", self.name, error)
                with self._lock:
                    if len(self._queue) >= self._size:
                        self._queue.popleft()
                        self.dropped += 1
                    self._queue.append((info, result))
                    self.frames += 1
                    self._last_s = info.host_s
                    if self._first_s is None:
                        self._first_s = info.host_s
            elif kind == "started":
                self.pid = msg[1]
            elif kind == "end":                   # the child's last word: it exits now
                data_r.close()
                return msg[1]
        data_r.close()
        if self._stop.is_set():
            return None
        try:
            code = proc.wait(2.0)
        except subprocess.TimeoutExpired:
            code = None
        how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        return f"camera {self.name} stopped: its capture process ended unexpectedly ({how})"

    def _reap(self, timeout: float = 5.0) -> None:
        """The child ended and waited for (terminated past `timeout`, killed past another 1 s)."""
        proc = self._proc
        if proc is None:
            return
        for end in (None, proc.terminate, proc.kill):
            if end is not None:
                end()
            try:
                self.exitcode = proc.wait(timeout if end is None else 1.0)
                return
            except subprocess.TimeoutExpired:
                pass

    # ------------------------------------------------------------------ the consumer's side
    def get_all(self) -> list[tuple[FrameInfo, object]]:
        """Every (frame, result) queued since the last call, oldest first; never blocks."""
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
        return items

    def stop(self, timeout: float = 2.0) -> None:
        """End the child (asked, then terminated past `timeout`: a read blocked in a driver
        ends with the process, and the OS releases the device) and the thread."""
        self._stop.set()
        with self._proc_lock:
            proc, ctrl = self._proc, self._ctrl
        if ctrl is not None:
            try:
                ctrl.close()                      # the child sees EOF between frames
            except OSError:
                pass
        # here the child is only signalled: the parent-side thread alone waits for it, and
        # ends once it has
        if self._thread.is_alive():
            self._thread.join(timeout)
        for end in ("terminate", "kill"):
            if proc is None or not self._thread.is_alive():
                break
            try:
                getattr(proc, end)()
            except OSError:
                pass
            self._thread.join(1.0)

    def stats(self) -> dict:
        with self._lock:
            span = (self._last_s - self._first_s) if self._first_s is not None else 0.0
            n, queued = self.frames, len(self._queue)
        return {"name": self.name, "frames": n, "dropped": self.dropped, "skipped": self.skipped,
                "queued": queued, "fps": round((n - 1) / span, 2) if n > 1 and span > 0 else None,
                "process_ms": round(1000 * self.process_s / n, 3) if n else None,
                "process_errors": self.process_errors, "process_error": self.process_error,
                "error": self.error, "alive": self._thread.is_alive(), "pid": self.pid}


# ---------------------------------------------------------------------- the child
def _main(data_fd: int, ctrl_fd: int, parent_pid: int) -> None:
    """The child's entry (`python -c`): the settings from the control pipe, then frames."""
    from multiprocessing.connection import Connection

    from rigd.child import detach, normal_scheduling
    if not detach(parent_pid):                    # SIGTERM when the thread that started us ends
        return
    data, ctrl = Connection(data_fd, readable=False), Connection(ctrl_fd, writable=False)
    try:
        spec, settings, image_period, jpeg_quality, nice, cv_threads = ctrl.recv()
    except (EOFError, OSError):                   # stopped before it began
        return
    normal_scheduling(nice)
    name = spec[1].get("name", "camera")
    try:
        reason = _capture(data, ctrl, spec, settings, image_period, jpeg_quality, cv_threads, name)
    except CameraError as exc:
        reason = str(exc)
    except Exception as exc:                      # a backend bug must not pass silently either
        reason = f"camera {name} stopped: {type(exc).__name__}: {exc}"
    try:
        data.send(("end", reason))
        data.close()
    except OSError:                               # rigd is gone
        pass


def _capture(data, ctrl, spec, settings, image_period, jpeg_quality, cv_threads, name) -> str | None:
    import cv2
    from rigd.camera.detect import detect
    if cv_threads is not None:
        cv2.setNumThreads(cv_threads)             # its workers busy-wait (rigd.camera.capture)
    source = _open_spec(spec)
    try:
        data.send(("started", os.getpid()))
        process_s, images, last_image = 0.0, 0, -math.inf
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
        while True:
            if ctrl.poll():                       # stop(), or rigd gone (EOF)
                return None
            frame = source.read()                 # CameraError: the caller says it
            if frame is None:
                return f"camera {name} ended (end of its source)"
            t = time.perf_counter()
            error = None
            try:
                det = detect(frame.image, settings)
                jpeg = None
                if frame.host_s - last_image >= image_period:
                    last_image = frame.host_s
                    ok, buf = cv2.imencode(".jpg", frame.image, params)
                    if ok:
                        jpeg = buf.tobytes()
                        images += 1
                result = (det, jpeg)
            except Exception as exc:              # one bad frame: counted, the camera goes on
                result, error = None, f"{type(exc).__name__}: {exc}"
            process_s += time.perf_counter() - t
            info = FrameInfo(frame.index, frame.host_s, tuple(frame.image.shape))
            data.send(("frame", info, result, process_s, images, error))
    finally:
        source.close()
