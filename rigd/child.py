"""Work in a child process of its own, beside a real-time control loop: a fresh interpreter
(`python -c`, fork+exec: never a bare fork of a process with threads and MuJoCo state, and
not multiprocessing's "spawn", which runs the parent's main script again), one duplex
multiprocessing Connection over a socketpair, normal scheduling (a real-time creator's
class is not the child's), and no orphans (PR_SET_PDEATHSIG: the child gets SIGTERM when
the thread that started it ends; EOF on its connection ends it too).

    conn, proc = start("rigd.twin.twin_process", "_serve", nice=0)      # parent
    def _serve(conn): ...                                                # child, in that module
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from pathlib import Path

PR_SET_PDEATHSIG = 1


def start(module: str, function: str, nice: int | None = 0) -> tuple[Connection, subprocess.Popen]:
    """The child running `module.function(conn)`, and our end of its connection."""
    ours, theirs = socket.socketpair()
    root = str(Path(__file__).resolve().parents[1])          # the rigd this one is
    fd = theirs.fileno()
    boot = (f"import sys; sys.path.insert(0, {root!r}); from rigd.child import _main; "
            f"_main({fd}, {os.getpid()}, {nice!r}, {module!r}, {function!r})")
    try:
        # a session of its own: a signal to rigd's process group (a closed terminal's SIGHUP,
        # a Ctrl-C) is rigd's to handle while it ends its job; rigd's end (EOF, PDEATHSIG) ends it
        proc = subprocess.Popen([sys.executable, "-c", boot], pass_fds=(fd,), stdin=subprocess.DEVNULL,
                                start_new_session=True)
    finally:
        theirs.close()                                       # the child's end: its exit is EOF here
    return Connection(ours.detach()), proc


def stop(proc: subprocess.Popen, timeout_s: float = 5.0) -> int | None:
    """Wait for the child (it ends on EOF), terminate it past `timeout_s`, kill it past 1 s more."""
    for end in (None, proc.terminate, proc.kill):
        if end is not None:
            end()
        try:
            return proc.wait(timeout_s if end is None else 1.0)
        except subprocess.TimeoutExpired:
            continue
    return None


def detach(parent_pid: int) -> bool:
    """In a child: SIGTERM when the thread that started it ends (PR_SET_PDEATHSIG), Ctrl-C
    left to rigd. False when the parent ended before that took (the child should return)."""
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except Exception:
        pass
    if os.getppid() != parent_pid:                # it ended before prctl took
        return False
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is rigd's to handle; it stops us
    return True


def normal_scheduling(nice: int | None) -> None:
    """In a child: SCHED_OTHER (a real-time creator's class is not ours), and `nice`."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    if nice is not None:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except OSError:
            pass


def _main(fd: int, parent_pid: int, nice: int | None, module: str, function: str) -> None:
    if not detach(parent_pid):
        return
    normal_scheduling(nice)
    import importlib
    conn = Connection(fd)
    try:
        getattr(importlib.import_module(module), function)(conn)
    except (EOFError, OSError, KeyboardInterrupt):  # rigd went away
        pass
