"""How fast a simulated rig really ran against the `--speedup` asked for.

The speedup is applied in rigd.service.runner.SimSession.advance: it sleeps when the
device's clock runs ahead of N x the wall clock, and can do nothing when the CPU is behind
(the simulated device, the control loop, the recording and the lockstep twin share it).

Not judged after a fixed share of wall time (a fast machine runs a whole schedule in the
second a slow one spends starting up): a session that was never ahead of the asked pace
did not reach it, whatever its length; one that caught up with its start-up backlog is
judged by its rate from then on (the pace is anchored, so a late wake-up does not add up),
once it has run MIN_DEVICE_S of its own clock since. `shortfall()` gives the one-line
warning."""
from __future__ import annotations

import time

from rigd.service.runner import SimSession

THRESHOLD = 0.9            # of the asked rate
MIN_DEVICE_S = 1.0         # device seconds; shorter is not judged


def shortfall(session, asked: float | None) -> str | None:
    """The warning, or None when the asked speedup was reached (or none was asked, or the
    session is not a simulated one)."""
    if not asked or not isinstance(session, SimSession):
        return None
    now = time.monotonic()
    sim_s = session.device.time_s - session._sim0
    if sim_s < MIN_DEVICE_S:
        return None
    if session.caught_up is None:
        rate = sim_s / max(now - session._wall0, 1e-9)
    else:
        since = session.device.time_s - session.caught_up[0]
        if since < MIN_DEVICE_S:
            return None
        rate = since / max(now - session.caught_up[1], 1e-9)
    if rate >= THRESHOLD * asked:
        return None
    return (f"warning: --speedup {asked:g} asked, {rate:.1f}x reached ({100 * rate / asked:.0f} %): this "
            f"CPU cannot keep up (the simulated rig, the control loop and any recording and twin share it; "
            f"--no-record or --twin-preset none lighten it); ask for less to keep a steady pace")


def report(session, speedup_text: str | None, prefix: str = "rigd") -> str | None:
    """Print the warning to stderr (if any) and return it."""
    import sys

    if speedup_text in (None, "max"):
        return None
    try:
        asked = float(speedup_text)
    except ValueError:
        return None
    line = shortfall(session, asked)
    if line:
        print(f"{prefix}: {line}", file=sys.stderr, flush=True)
    return line
