"""How fast a simulated rig really ran against the `--speedup` asked for.

The speedup is applied in rigd.service.runner.SimSession.advance: it sleeps when the
device's clock runs ahead of N x the wall clock, and can do nothing when the CPU is behind
(the simulated device, the control loop, the recording and the lockstep twin share it).
`shortfall()` measures the achieved rate over the session's life and gives a one-line
warning when it is below 90 % of the asked rate."""
from __future__ import annotations

import time

THRESHOLD = 0.9


def achieved(session) -> tuple[float, float] | None:
    """(device seconds, wall seconds) since the SimSession started; None for a real rig."""
    device = getattr(session, "device", None)
    wall0, sim0 = getattr(session, "_wall0", None), getattr(session, "_sim0", None)
    if device is None or wall0 is None or sim0 is None:
        return None
    return device.time_s - sim0, time.monotonic() - wall0


def shortfall(session, asked: float | None, min_wall_s: float = 2.0) -> str | None:
    """The warning, or None when the asked speedup was reached (or none was asked). Runs of
    under `min_wall_s` are not judged: their start (arming, a fresh loop) has no time to be
    caught up, and the pace is anchored at the session's start."""
    if not asked:
        return None
    got = achieved(session)
    if got is None:
        return None
    sim_s, wall_s = got
    if wall_s < min_wall_s or sim_s <= 0:
        return None
    rate = sim_s / wall_s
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
