"""The control protocol: one request schema, shared by the daemon's sockets and the client's
in-process backend (rigd.client), so both accept exactly the same commands and refuse the
same bad values with the same one-line errors.

Wire form: JSON lines. A request is a JSON object {"cmd": NAME, ...fields}; a reply is
{"ok": true, ...} or {"ok": false, "error": "one line naming the field"}. A line may be at
most MAX_LINE bytes. Anything else (an array, a number, a string, bad JSON, an unknown
command, a wrong type) gets an error reply; the connection stays open (except after an
over-long line, which cannot be resynchronized).

Commands (fields; defaults):
  status                               the loop, the rig's state and the link, by name
  arm                                  explicit re-arm after a trip (e-stop: clear_estop first)
  clear_estop                          clear a latched e-stop (then arm)
  stop                                 preempts a running job; confirmed by the rig
  resume                               resume a schedule waiting at a `pause` segment (ok: false
                                       "resume: nothing is paused" when none is)
  estop                                preempts; latches; confirmed by the rig
  set_speed  rad_s                     hold this speed between jobs
  ramp       to_rad_s, duration_s, end="hold"
  settle     speed_rad_s, tolerance_frac=0.01, min_s=5, timeout_s=60, end="hold"
  hold       speed_rad_s, duration_s, end="hold"
                                       a segment job's `end`: "hold" keeps the motor at its
                                       speed until the next job or stop (scripts chain them),
                                       "stop" stops it (confirmed) when the job ends
  mark       text                      an event in the recording
  run        schedule, progress=false, from_segment=null
                                       a schedule's TOML text (rigd.schedule.model); ends as its
                                       `end` says: "stop" (default) or "hold". With progress,
                                       lines {"progress": {"event": "start" | "segment" | "pause",
                                       ...}} come as each segment starts and ends (and a pause
                                       waits), then the reply. from_segment: resume at that
                                       segment (a path as the run printed it), after a lead-in
                                       settle to the setpoint it starts from
  telemetry  count                     `count` lines, one per control tick, then requests again
"""
from __future__ import annotations

import json
import math
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from rigd.schedule.model import MAX_TEXT_BYTES

# bytes per request line: a `run` carries the schedule's whole TOML, JSON-escaped (each
# newline and quote two bytes), so the limit follows the schedule's own; the client refuses a
# schedule over MAX_TEXT_BYTES in one line before it sends anything
MAX_LINE = 2 * MAX_TEXT_BYTES + 64 * 1024
MAX_DURATION_S = 24 * 3600.0    # one scripted segment; longer runs are schedules of holds
MAX_TELEMETRY = 360_000         # lines per telemetry request (an hour at 100 Hz)
URGENT_WAIT_S = 20.0            # a client's wait for stop/estop (rigd stop, the web page's STOP):
                                # the daemon answers within its own 10 s, so none by then is a frozen one

# strict: `true` is not a speed (it was 1 rad/s); ints are numbers still
Speed = Annotated[float, Field(ge=0, allow_inf_nan=False, strict=True)]
Duration = Annotated[float, Field(gt=0, le=MAX_DURATION_S, allow_inf_nan=False, strict=True)]


class _Req(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=False)


class Status(_Req):
    cmd: Literal["status"]


class Arm(_Req):
    cmd: Literal["arm"]


class ClearEstop(_Req):
    cmd: Literal["clear_estop"]


class Stop(_Req):
    cmd: Literal["stop"]


class Estop(_Req):
    cmd: Literal["estop"]


class Resume(_Req):
    cmd: Literal["resume"]


class SetSpeed(_Req):
    cmd: Literal["set_speed"]
    rad_s: Speed


End = Literal["hold", "stop"]


class RampReq(_Req):
    cmd: Literal["ramp"]
    to_rad_s: Speed
    duration_s: Duration
    end: End = "hold"


class SettleReq(_Req):
    cmd: Literal["settle"]
    speed_rad_s: Annotated[float, Field(gt=0, allow_inf_nan=False, strict=True)]
    tolerance_frac: Annotated[float, Field(gt=0, le=0.5, allow_inf_nan=False, strict=True)] = 0.01
    min_s: Duration = 5.0
    timeout_s: Duration = 60.0
    end: End = "hold"


class HoldReq(_Req):
    cmd: Literal["hold"]
    speed_rad_s: Speed
    duration_s: Duration
    end: End = "hold"


class MarkReq(_Req):
    cmd: Literal["mark"]
    text: Annotated[str, Field(min_length=1, max_length=1000)]


class RunReq(_Req):
    cmd: Literal["run"]
    schedule: Annotated[str, Field(strict=True, min_length=1)]     # TOML text, not a number
    progress: Annotated[bool, Field(strict=True)] = False          # progress lines before the reply
    from_segment: Annotated[str, Field(strict=True, min_length=1, max_length=200)] | None = None   # resume there


class Telemetry(_Req):
    cmd: Literal["telemetry"]
    count: Annotated[int, Field(ge=1, le=MAX_TELEMETRY, strict=True)]


Request = Annotated[Union[Status, Arm, ClearEstop, Stop, Estop, Resume, SetSpeed, RampReq, SettleReq, HoldReq,
                          MarkReq, RunReq, Telemetry], Field(discriminator="cmd")]
_REQUEST = TypeAdapter(Request)

COMMANDS = ("status", "arm", "clear_estop", "stop", "estop", "resume", "set_speed", "ramp", "settle", "hold",
            "mark", "run", "telemetry")
IMMEDIATE = ("status", "resume")                    # answered on the caller's thread at once
URGENT = ("stop", "estop", "arm", "clear_estop")   # served between ticks, before queued jobs
PREEMPTING = ("stop", "estop")                      # also end a running job at its next tick
JOBS = ("set_speed", "ramp", "settle", "hold", "mark", "run")   # one at a time, in order


class BadRequest(ValueError):
    """A request refused before anything moved; str() is the one-line reply."""


def error(message: str, **extra) -> dict:
    return {"ok": False, "error": message, **extra}


def parse_line(line: bytes | str):
    """A request line -> the validated request (raises BadRequest)."""
    try:
        obj = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):   # RecursionError: nested thousands deep
        raise BadRequest("not JSON") from None
    return parse(obj)


def parse(obj):
    """A decoded request (a dict) -> the validated request (raises BadRequest)."""
    if not isinstance(obj, dict):
        raise BadRequest(f"a request is a JSON object with a \"cmd\", not a JSON {_json_type(obj)}")
    cmd = obj.get("cmd")
    if not isinstance(cmd, str):
        raise BadRequest("a request needs \"cmd\": one of " + ", ".join(COMMANDS))
    if cmd not in COMMANDS:
        raise BadRequest(f"unknown command {cmd!r} (" + ", ".join(COMMANDS) + ")")
    try:
        return _REQUEST.validate_python(obj)
    except ValidationError as exc:
        raise BadRequest(describe(cmd, exc)) from None


def describe(cmd: str, exc: ValidationError) -> str:
    """pydantic's errors as one line naming each field."""
    parts = []
    for e in exc.errors():
        loc = [str(p) for p in e["loc"] if p != cmd]
        field = ".".join(loc) or "(request)"
        msg = "unknown field" if e["type"] == "extra_forbidden" else e["msg"]
        if e["type"] == "finite_number":
            msg = f"must be a finite number (got {e.get('input')!r})"
        parts.append(f"{field}: {msg}")
    return f"{cmd}: " + "; ".join(parts)


def check_speed(cmd: str, field: str, value: float, limit: float) -> None:
    """A speed above the loop's limit (control.max_speed_rad_s) is refused, naming the field."""
    if not math.isfinite(value) or value < 0 or value > limit:
        raise BadRequest(f"{cmd}: {field}: {value} rad/s is outside 0..{limit} "
                         "(control.max_speed_rad_s)")


def _json_type(obj) -> str:
    if isinstance(obj, list):
        return "array"
    if isinstance(obj, str):
        return "string"
    if isinstance(obj, bool):
        return "boolean"
    if isinstance(obj, (int, float)):
        return "number"
    if obj is None:
        return "null"
    return type(obj).__name__
