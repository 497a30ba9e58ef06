"""Rerun's web viewer on the daemon's live stream (`--serve-port`): the `rerun` binary hosting
its viewer on loopback (`--serve-web --bind 127.0.0.1`), started the first time the page asks
for it (its wasm is ~40 MB of memory and a core's worth of start-up: not for every daemon)
and stopped with the web server. Without a recording there is no stream to view."""
from __future__ import annotations

import socket
import subprocess
import threading
import time
from urllib.parse import quote


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveViewer:
    STARTING = "the Rerun web viewer is starting"

    def __init__(self, stream_url: str | None):
        self.stream_url = stream_url            # rerun+http://127.0.0.1:PORT/proxy
        self._proc: subprocess.Popen | None = None
        self._port: int | None = None
        self._lock = threading.Lock()

    def url(self, wait_s: float) -> tuple[str | None, str | None]:
        """(the viewer's URL, None) with the viewer started and listening, or (None, why not):
        STARTING when it has not listened within `wait_s` (ask again)."""
        if self.stream_url is None:
            return None, "this daemon records nothing (--no-record): no live stream to view"
        from rigd.record.rerun_viewer import viewer_binary
        with self._lock:
            if self._proc is None or self._proc.poll() is not None:
                binary = viewer_binary()
                if binary is None:
                    return None, "no Rerun viewer (`rerun`) on PATH: pip install rerun-sdk"
                self._port = _free_port()
                # loopback: rerun binds every interface unless told
                self._proc = subprocess.Popen([binary, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
                                               str(self._port), self.stream_url], stdin=subprocess.DEVNULL,
                                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            port, proc = self._port, self._proc
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                    return (f"http://127.0.0.1:{port}/?url={quote(self.stream_url, safe='')}&renderer=webgl"), None
            except OSError:
                time.sleep(0.1)
        return None, "the Rerun web viewer did not start" if proc.poll() is not None else self.STARTING

    def close(self) -> None:
        with self._lock:
            proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
