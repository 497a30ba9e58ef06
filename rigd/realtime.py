"""Scheduling priority for the threads that must never be late: the control loop, the link's
reader, and (in sim/) the simulated rig's clock.

On a lab PC that also runs a browser, a notebook and a camera tool, a thread at normal
priority can wait tens to hundreds of milliseconds for a core; the rig's command watchdog
stops the motor at 250 ms. Linux's real-time class (SCHED_FIFO) puts such a thread ahead of
every normal one as soon as it wakes. It needs permission: root, CAP_SYS_NICE, or an
RLIMIT_RTPRIO of at least the priority asked for (the systemd unit `rigd install service`
writes sets LimitRTPRIO). Without it, a lower nice value is tried (RLIMIT_NICE), then
nothing: the thread runs as before and `describe()` says so (`rigd doctor` checks it).

The rest of the process (twin, recorder, cameras) goes to nice NICE (`nice_process`): they
hold the interpreter lock the loop needs, and must not wait behind other programs with it.
Only real-time sessions ask for any of it: a virtual-time loop runs flat out and would hold a core.
Python threads share one interpreter lock; `elevate` also shortens the interval after which
a thread holding it must hand it over to one that asks (5 ms by default), so a woken loop
waits at most about a millisecond for it.

The cyclic garbage collector holds that lock too while it runs, and a full collection walks
every object the process has: rigd's imports alone (numpy, MuJoCo, rerun, OpenCV, matplotlib)
make about 95 000, and a full collection in a real-time `rigd run` took 76-117 ms here (the
loop's tick as late). `freeze_heap`, before the link's reader starts and again as the loop
starts, moves what exists then out of the collector's reach (the modules, the twin, the
recording's setup) until the session closes, so full collections walk only what the run
made since.
"""
from __future__ import annotations

import gc
import os
import resource
import sys
import threading

__all__ = ["elevate", "nice_process", "restore", "permitted", "describe", "freeze_heap", "unfreeze_heap", "LOOP", "READER", "DEVICE"]

# SCHED_FIFO priorities (1..99): the simulated rig (standing in for hardware with its own
# clock) above the host's reader, the reader above the loop (the loop waits for what it reads)
LOOP, READER, DEVICE = 20, 21, 22
NICE = -10                       # the fallback: a nice value below every normal process
SWITCH_INTERVAL_S = 0.001        # the interpreter lock's hand-over interval once elevated


def permitted(priority: int = DEVICE) -> bool:
    """Whether this process may put a thread in SCHED_FIFO at `priority`."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    if os.geteuid() == 0:
        return True
    soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return soft == resource.RLIM_INFINITY or soft >= priority


def elevate(priority: int, enabled: bool = True) -> str:
    """Raise the calling thread (only it: Linux schedules threads one by one) to SCHED_FIFO at
    `priority`, else to nice NICE, else leave it; returns what it got, in words."""
    if not enabled:
        return "normal (real-time priority off)"
    try:
        # reset on fork: a thread the loop starts (a camera's fit, a worker) must not inherit
        # SCHED_FIFO and run scipy at real-time priority
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except (AttributeError, OSError):
        pass
    else:
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
        return f"SCHED_FIFO {priority}"
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), NICE)
    except (AttributeError, OSError):
        return "normal (no permission for real-time priority: see rigd doctor)"
    sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
    return f"nice {NICE}"


def nice_process(enabled: bool = True) -> str:
    """Every thread of this process (and those they start later: a thread inherits its
    creator's nice value) to nice NICE: the twin, the recorder and the cameras hold the
    interpreter lock the loop waits for, so they must not queue behind other programs for
    a core either (a lock holder pushed aside by a busy loop kept the loop 250 ms late)."""
    if not enabled:
        return "normal"
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [threading.get_native_id()]
    got = 0
    for tid in tids:
        try:
            if os.getpriority(os.PRIO_PROCESS, tid) > NICE:
                os.setpriority(os.PRIO_PROCESS, tid, NICE)
            got += 1
        except OSError:
            pass
    return f"nice {NICE}" if got else "normal (no permission to lower the nice value)"


def freeze_heap(full: bool = False) -> int:
    """Every object alive now out of the cyclic collector's later passes (gc.freeze); the
    number frozen in all. A collection first, so that what is garbage already is freed, not
    kept for good: `full` (a pause of tens of ms: before anything waits on the process) or
    of the young generations only (about a millisecond: as the loop starts)."""
    if full:
        gc.collect()
    else:
        gc.collect(1)
    gc.freeze()
    return gc.get_freeze_count()


def unfreeze_heap() -> None:
    """The frozen objects back in the collector's reach (a real-time session's end: what the
    process does next is not urgent, and may run many sessions)."""
    gc.unfreeze()


def restore() -> None:
    """The calling thread back to normal scheduling (its real-time work is done)."""
    try:                        # keeping reset-on-fork: clearing it needs CAP_SYS_NICE
        os.sched_setscheduler(0, os.SCHED_OTHER | os.SCHED_RESET_ON_FORK, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 0)
    except (AttributeError, OSError):
        pass


def describe() -> str:
    """What a rigd started here would get, for `rigd doctor`."""
    if permitted():
        return f"real-time priority permitted (SCHED_FIFO {LOOP}-{DEVICE} for the loop and the link reader)"
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return (f"no real-time priority (RLIMIT_RTPRIO {soft}, not root): the control loop competes with every "
            f"other program for the CPU; run rigd as the service `rigd install service` writes "
            f"(LimitRTPRIO={DEVICE}) or grant CAP_SYS_NICE")
