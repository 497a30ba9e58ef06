"""One capture thread per camera: it reads frames (and runs detection on them) off the control
thread, into a small bounded queue.

A thread, not a process, by measurement (bench/bench_camera.py, on a shared 2-core machine):
two 640x480 streams at 30 fps with detection take ~0.55-0.6 cores either way, and the 10 ms
control loop's tick lateness grew alike with cameras in threads or in processes (median
unchanged, p99 up from ~2-4 ms to ~4-5 ms: CPU contention, not the GIL, since OpenCV releases
it in its decode and image calls), so the thread stays: no frame pickled across processes.
Two settings come with it, both measured there: the thread lowers its own priority (nice
+10, per thread on Linux: ticks over 1 ms late 122 in 1000 against 341 at nice 0); and OpenCV's own pool is
set to one thread (its workers busy-wait: with a thread per camera already, two cv2 threads
cost ~3x the CPU a frame, 33 ms against 10 ms).

That measurement predates the loop at SCHED_FIFO: there the shared GIL is what the loop waits
on (bench/bench_load.py --load 4: p99 tick lateness 10 ms with the camera's thread, 5.5 ms
without a camera), so a real-time run's cameras are captured in processes now
(rigd.camera.capture_process.CaptureProcess, with this class's interface); this thread stays
for sources no other process can open (a rendered camera, tests' fakes)."""
from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from typing import Callable

from rigd.camera.frames import CameraError, Frame

log = logging.getLogger("rigd.camera")


class CaptureThread:
    """Reads `source` in a daemon thread. `process(frame) -> result` (detection) runs there
    too; (frame, result) pairs go into a queue of `queue_size`: when it is full the oldest is
    dropped (`dropped`). Gaps in the source's frame index count as `skipped`. When the source
    ends (None) or fails (CameraError, or anything else) the thread ends, `error` says why and
    `on_stop(reason)` is called once (from the thread); `stop()` is not such an end."""

    def __init__(self, source, process: Callable[[Frame], object] | None = None, queue_size: int = 4,
                 on_stop: Callable[[str], None] | None = None, start: bool = True,
                 nice: int | None = 10, cv_threads: int | None = 1):
        if queue_size < 1:
            raise ValueError("queue_size must be >= 1")
        self.source = source
        self.name = getattr(source, "name", "camera")
        self.process = process
        self.on_stop = on_stop
        self.nice = nice
        self.cv_threads = cv_threads
        self.frames = 0
        self.dropped = 0
        self.skipped = 0
        self.process_errors = 0
        self.process_error: str | None = None     # the first, where detection raised
        self.error: str | None = None
        self.process_s = 0.0                      # time in process(), in total
        self._queue: deque = deque()
        self._size = queue_size
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._closed = False
        self._first_s: float | None = None
        self._last_s: float | None = None
        self._thread = threading.Thread(target=self._run, name=f"camera-{self.name}", daemon=True)
        if start:
            self.start()

    def start(self) -> "CaptureThread":
        if not self._thread.is_alive() and not self._stop.is_set():
            if self.cv_threads is not None:
                import cv2                        # process-wide: see the module's note
                cv2.setNumThreads(self.cv_threads)
            self._thread.start()
        return self

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        last_index = None
        reason = None
        if self.nice:
            try:                                  # this thread only (Linux: a tid is a process here)
                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), self.nice)
            except (OSError, AttributeError):
                pass
        try:
            while not self._stop.is_set():
                try:
                    frame = self.source.read()
                except CameraError as exc:
                    reason = str(exc)
                    break
                except Exception as exc:          # a backend bug must not pass silently either
                    reason = f"camera {self.name} stopped: {type(exc).__name__}: {exc}"
                    break
                if frame is None:
                    reason = f"camera {self.name} ended (end of its source)"
                    break
                if self._stop.is_set():
                    break
                if last_index is not None and frame.index > last_index + 1:
                    self.skipped += frame.index - last_index - 1
                last_index = frame.index
                result = None
                if self.process is not None:
                    t = time.perf_counter()
                    try:
                        result = self.process(frame)
                    except Exception as exc:      # one bad frame: counted, the camera goes on
                        self.process_errors += 1
                        if self.process_error is None:
                            self.process_error = f"{type(exc).__name__}: {exc}"
                            log.warning("camera %s: detection failed: %s", self.name, self.process_error)
                    self.process_s += time.perf_counter() - t
                with self._lock:
                    if len(self._queue) >= self._size:
                        self._queue.popleft()
                        self.dropped += 1
                    self._queue.append((frame, result))
                    self.frames += 1
                    self._last_s = frame.host_s
                    if self._first_s is None:
                        self._first_s = frame.host_s
        finally:
            self._close_source()
        if reason is not None and not self._stop.is_set():
            self.error = reason
            if self.on_stop is not None:
                try:
                    self.on_stop(reason)
                except Exception:
                    log.exception("camera %s: on_stop failed", self.name)

    def _close_source(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        try:
            self.source.close()
        except Exception as exc:
            log.warning("camera %s: close failed: %s", self.name, exc)

    def get_all(self) -> list[tuple[Frame, object]]:
        """Every (frame, result) queued since the last call, oldest first; never blocks."""
        with self._lock:
            items = list(self._queue)
            self._queue.clear()
        return items

    def stop(self, timeout: float = 2.0) -> None:
        """End the thread and release the source. A read blocked in the driver past `timeout`
        is left to end by itself: the thread releases the source then (releasing it under a
        read in progress could crash OpenCV)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        if not self._thread.is_alive():
            self._close_source()

    def stats(self) -> dict:
        with self._lock:
            span = (self._last_s - self._first_s) if self._first_s is not None else 0.0
            n, queued = self.frames, len(self._queue)
        return {"name": self.name, "frames": n, "dropped": self.dropped, "skipped": self.skipped,
                "queued": queued, "fps": round((n - 1) / span, 2) if n > 1 and span > 0 else None,
                "process_ms": round(1000 * self.process_s / n, 3) if n and self.process else None,
                "process_errors": self.process_errors, "process_error": self.process_error,
                "error": self.error, "alive": self._thread.is_alive()}
