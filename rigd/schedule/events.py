"""How a run's recording marks its schedule's segments (a contract between the control loop,
the live curves and the pictures): "segment PATH (KIND)" as one starts and "segment PATH
done at SETPOINT rad/s" as it ends, both on /rig/events. A hold's settled part, for the
curves against speed, is its last SETTLED_FRACTION (the first half is left to the line)."""
from __future__ import annotations

import re

SEGMENT_START = re.compile(r"^segment (\S+) \((\w+)\)$")
SEGMENT_DONE = re.compile(r"^segment (\S+) done at ([-+0-9.eE]+) rad/s$")
SETTLED_FRACTION = 0.5
# a daemon session: "job N (CMD)" as its Nth job starts (rigd.service.recorded), so a segment
# is named by its job ("N/PATH": two runs of one schedule in one folder are told apart), and
# "trip: CAUSE" where the daemon tripped
JOB_START = re.compile(r"^job (\d+) \((\w+)\)$")
TRIP = re.compile(r"^trip: (.+)$")


def job_text(number: int, cmd: str) -> str:
    return f"job {number} ({cmd})"


def segment_name(job: int | None, path: str) -> str:
    """A segment's name: its path, and in a daemon session its job's number before it."""
    return path if job is None else f"{job}/{path}"


def done_text(path: str, setpoint_rad_s: float) -> str:
    return f"segment {path} done at {setpoint_rad_s:.6g} rad/s"
