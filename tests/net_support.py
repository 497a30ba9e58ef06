"""What the tests that open ports and wait on daemons share."""
from __future__ import annotations

import socket
import time


def free_port() -> int:
    """A TCP port on 127.0.0.1 nobody holds now (a fixed one may be another process's)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(cond, timeout_s: float, what: str, ignore: tuple[type[BaseException], ...] = (),
             every_s: float = 0.05):
    """Poll cond() until it gives something true, and return that; an exception of a type in
    `ignore` counts as not yet. After timeout_s (wall time: the event, not the speed, is the
    test) an AssertionError naming `what`."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            got = cond()
        except ignore:
            got = None
        if got:
            return got
        time.sleep(every_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
