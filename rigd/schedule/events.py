"""How a run's recording marks its schedule's segments (a contract between the control loop,
the live curves and the pictures): "segment PATH (KIND)" as one starts and "segment PATH
done at SETPOINT rad/s" as it ends, both on /rig/events. A hold's settled part, for the
curves against speed, is its last SETTLED_FRACTION (the first half is left to the line)."""
from __future__ import annotations

import re

SEGMENT_START = re.compile(r"^segment (\S+) \((\w+)\)$")
SEGMENT_DONE = re.compile(r"^segment (\S+) done at ([-+0-9.eE]+) rad/s$")
SETTLED_FRACTION = 0.5


def done_text(path: str, setpoint_rad_s: float) -> str:
    return f"segment {path} done at {setpoint_rad_s:.6g} rad/s"
