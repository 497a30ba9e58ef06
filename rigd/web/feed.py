"""Live status for the page: one thread takes the daemon's status RATE_HZ times a second while
any page listens (the same reply as the socket's `status`, answered on the caller's thread, so
the control loop does no work for it) and hands each listener the snapshot, serialized once,
in a small queue of its own. A listener that does not keep up (a slow or stalled browser)
loses its oldest snapshots: nothing here ever waits on a listener."""
from __future__ import annotations

import json
import threading
import time
from collections import deque
from typing import Callable

RATE_HZ = 20.0          # the page asks for at least 10 updates a second
KEPT = 8                # snapshots a listener may fall behind before the oldest go


class Listener:
    def __init__(self, kept: int):
        self._queue: deque[str] = deque(maxlen=kept)
        self._ready = threading.Condition()
        self.dropped = 0                # snapshots it lost by falling behind
        self.closed = False

    def put(self, event: str) -> None:
        with self._ready:
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1
            self._queue.append(event)
            self._ready.notify()

    def take(self, timeout_s: float) -> list[str]:
        """The snapshots queued (oldest first), waiting up to `timeout_s` for one; [] if none."""
        with self._ready:
            if not self._queue and not self.closed:
                self._ready.wait(timeout_s)
            out = list(self._queue)
            self._queue.clear()
            return out

    def close(self) -> None:
        with self._ready:
            self.closed = True
            self._ready.notify()


class Feed:
    def __init__(self, status: Callable[[], dict], rate_hz: float = RATE_HZ, kept: int = KEPT):
        self._status, self._period, self._kept = status, 1.0 / rate_hz, kept
        self._listeners: list[Listener] = []
        self._lock = threading.Condition()
        self._closed = False
        self._seq = 0
        self._thread = threading.Thread(target=self._run, name="rigd-web-feed", daemon=True)
        self._thread.start()

    def listen(self) -> Listener:
        listener = Listener(self._kept)
        with self._lock:
            self._listeners.append(listener)
            self._lock.notify()
        return listener

    def leave(self, listener: Listener) -> None:
        listener.close()
        with self._lock:
            if listener in self._listeners:
                self._listeners.remove(listener)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            listeners, self._listeners = self._listeners, []
            self._lock.notify()
        if threading.current_thread() is not self._thread:
            self._thread.join()             # no snapshot is put after close (it sleeps at most a period)
        for listener in listeners:
            listener.close()

    def snapshot(self) -> str:
        self._seq += 1
        return json.dumps({"seq": self._seq, "wall_s": time.time(), "status": self._status()})

    def _run(self) -> None:
        next_at = time.monotonic()
        while True:
            with self._lock:
                while not self._listeners and not self._closed:
                    self._lock.wait()               # nobody listens: no status taken
                    next_at = time.monotonic()
                if self._closed:
                    return
                listeners = list(self._listeners)
            event = self.snapshot()
            for listener in listeners:
                listener.put(event)
            # on a fixed grid; a late wake-up (a loaded machine) skips ahead rather than bursts
            next_at += self._period
            now = time.monotonic()
            if next_at <= now:
                next_at = now + self._period
            time.sleep(next_at - now)
