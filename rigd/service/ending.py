"""How a job ended, in the one form every path reports: `rigd run` (its exit code, stdout,
run.json), the daemon's reply and its run.json.

The motor's words come from the rig's confirmation of the final stop (ControlLoop.finish),
never from the path that ended the job: "motor stopped" only after the rig's own telemetry
or ack confirmed it; otherwise the stop is NOT confirmed, the person is told to cut power,
and the exit code says so above every other outcome.

  status       cause (examples)                    stop confirmed   exit code
  completed    completed                            yes              0
  aborted      a trip, an abort condition, storage  yes              3
  interrupted  SIGINT / SIGTERM / SIGHUP            yes              130 / 143 / 129
  any          any                                  NO               4 (cut power)
"""
from __future__ import annotations

import signal
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:                         # the loop's Confirmation: typing only, a light import
    from rigd.control.loop import Confirmation

EXIT_COMPLETED, EXIT_ABORTED, EXIT_STOP_UNCONFIRMED = 0, 3, 4
EXIT_SIGNAL = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}
NOT_ARMED = "the motor was not driven by this job"


@dataclass
class Ending:
    status: str                        # completed | aborted | interrupted
    cause: str                         # what ended it, in words (nothing about the motor)
    stop: Confirmation | None          # the rig's word on the final stop; None: never driven
    segments: list = field(default_factory=list)
    held: str | None = None            # end = "hold": how long it held and what ended it
    signum: int | None = None          # the signal that interrupted it
    cut: dict | None = None            # the segment it ended in, unfinished (index, segment, kind)
    tick_lateness: dict | None = None  # the host's tick lateness over the job (real time)
    holding_rad_s: float | None = None # end = "hold" handed over: the motor turns at this setpoint
    error: BaseException | None = field(default=None, repr=False)   # the bug that ended it
    lead_in: dict | None = None        # a resumed job's settle to its first segment's setpoint

    @property
    def stop_confirmed(self) -> bool | None:
        return None if self.stop is None else self.stop.confirmed

    @property
    def motor(self) -> str:
        """The motor's part of the story, from the rig's confirmation."""
        if self.stop is None:
            if self.holding_rad_s is not None:
                return f"motor holding {self.holding_rad_s:g} rad/s (end = hold)"
            return NOT_ARMED
        if self.stop.confirmed:
            return f"motor stopped ({self.stop.text})"
        return self.stop.text           # "... NOT confirmed: the rig does not answer; cut power"

    @property
    def ended(self) -> str:
        return f"{self.cause}; {self.motor}"

    @property
    def line(self) -> str:
        """The run's last line: "completed; motor stopped (...)", "aborted: ...; ..."."""
        line = self.ended if self.cause == self.status else f"{self.status}: {self.ended}"
        return line + (f"; {self.cut_text}" if self.cut else "")

    @property
    def cut_text(self) -> str:
        c = self.cut
        return (f"it cut segment {c['segment']} ({c['kind']}, index {c['index']}); "
                f"{c['index']} of {c['of']} finished before it")

    @property
    def exit_code(self) -> int:
        if self.stop is not None and not self.stop.confirmed:
            return EXIT_STOP_UNCONFIRMED
        if self.status == "completed":
            return EXIT_COMPLETED
        if self.status == "interrupted":
            return EXIT_SIGNAL.get(self.signum, 130)
        return EXIT_ABORTED

    def fields(self) -> dict:
        """What run.json and a reply carry of it, beside `ended`."""
        out = {"status": self.status, "stop_confirmed": self.stop_confirmed,
               "stop": self.stop.text if self.stop is not None else NOT_ARMED, "exit_code": self.exit_code}
        if self.holding_rad_s is not None:
            out["stop"] = self.motor
        if self.cut:
            out["cut_segment"] = dict(self.cut)
        if self.tick_lateness:
            out["tick_lateness"] = dict(self.tick_lateness)
        if self.lead_in:
            out["lead_in"] = dict(self.lead_in)
        return out


def conclude(loop, status: str, cause: str, **extra) -> Ending:
    """End a job: the final stop (confirmed by the rig, see ControlLoop.finish), then its
    Ending. Safe to call on any path, however the job ended."""
    stop = loop.finish(cause)
    lateness = None
    if loop.session.realtime:             # with the scheduling that the loop and reader got
        lateness = {**loop.lateness.summary(), "loop_thread": loop.session.priority,
                    "reader_thread": loop.link.reader_priority}
    return Ending(status, cause, stop, tick_lateness=lateness, **extra)
