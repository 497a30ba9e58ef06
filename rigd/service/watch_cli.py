"""`rigd status --watch`: the daemon's status as a live terminal view, redrawn every
--interval seconds: the status lines (rigd.service.status_text) and a short trace of speed
and setpoint, stale values marked as stale. A daemon that stops answering is said so, with
how long ago it last answered; the view goes on trying. Ctrl-C ends it (exit 0)."""
from __future__ import annotations

import sys
import time
from collections import deque

from rigd.service.status_text import status_lines

BARS = " ▁▂▃▄▅▆▇█"
TRACE_POINTS = 60                  # the trace's width: the last minute at the default interval


def trace(values, top: float) -> str:
    """A sparkline of `values` (None: no answer, drawn as '?') on 0..top."""
    out = []
    for v in values:
        if v is None:
            out.append("?")
        else:
            k = 0 if top <= 0 else round(min(max(v / top, 0.0), 1.0) * (len(BARS) - 1))
            out.append(BARS[k])
    return "".join(out)


def frame(st: dict | None, speeds, setpoints, last_ok: float | None, now: float) -> list[str]:
    """One screen of the view: `st` the latest reply (None: no answer this time)."""
    if st is None or not st.get("ok"):
        why = (st or {}).get("error") or "no answer"
        ago = f"{now - last_ok:.1f} s ago" if last_ok is not None else "never"
        lines = [f"daemon:    NOT answering ({why}); last answered {ago}; still trying"]
    else:
        lines = status_lines(st)
    known = [v for v in list(speeds) + list(setpoints) if v is not None]
    top = max(known, default=0.0)
    stale = " (STALE: disarmed, the last estimate)" if st and st.get("speed_is_stale") else ""
    lines.append(f"trace:     speed    |{trace(speeds, top)}|{stale}")
    lines.append(f"           setpoint |{trace(setpoints, top)}| 0..{top:.2f} rad/s, every point one refresh")
    return lines


def watch(call, interval_s: float, count: int | None, out=None) -> int:
    """Redraw until Ctrl-C (or `count` frames, for scripts and tests). `call()`: one status
    reply (a reply that says the daemon does not answer, never a raise)."""
    out = out or sys.stdout
    tty = out.isatty()
    speeds, setpoints = deque(maxlen=TRACE_POINTS), deque(maxlen=TRACE_POINTS)
    last_ok, shown = None, 0
    try:
        while count is None or shown < count:
            t0 = time.monotonic()
            st = call()
            if st.get("ok"):
                last_ok = t0
                speeds.append(None if st.get("speed_is_stale") else st.get("speed_rad_s"))
                setpoints.append(st.get("setpoint_rad_s"))
            else:
                speeds.append(None)
                setpoints.append(None)
            lines = frame(st, speeds, setpoints, last_ok, t0)
            if tty:                                   # redraw in place: home, clear below
                out.write("\x1b[H\x1b[J" + "\n".join(lines) + "\n")
            else:                                     # a pipe or a log: frames one after another
                out.write(time.strftime("-- %H:%M:%S --\n") + "\n".join(lines) + "\n")
            out.flush()
            shown += 1
            if count is not None and shown >= count:
                break
            time.sleep(max(interval_s - (time.monotonic() - t0), 0.0))
    except KeyboardInterrupt:
        pass
    return 0
