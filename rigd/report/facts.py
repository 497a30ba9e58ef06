"""The numbers of a report, from a run folder (rigd.plots.run_data.RunData): plain values,
no HTML. Speeds rad/s, times s, fractions as fractions (the page shows percent)."""
from __future__ import annotations

import json
import math
import re
import warnings
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, Callable

from rigd.config import ConfigError

NOT_RECORDED = "not recorded"
UNFINISHED = ("running", "interrupted")


# ------------------------------------------------------------------ loading
@dataclass
class Run:
    data: Any                      # RunData
    recording_error: str | None    # why run.rrd could not be read (the run.json facts still are)
    live: bool                     # a process still holds the run's lock: it is running now
    units: Any = None              # rigd.display_units.Units the tables show (None: cm,rad/s)


def load(run_dir: str) -> Run:
    """A run folder, or ConfigError naming it and why not. A recording that cannot be read
    (a killed run's last batch cut short) is not an error: the report says so and goes on
    with run.json alone."""
    from rigd.plots.run_data import RunData, RunDataError
    from rigd.record.run_folder import is_live
    path = Path(run_dir)
    if not path.exists():
        raise ConfigError(f"{path}: no such run folder")
    if not path.is_dir():
        raise ConfigError(f"{path}: not a folder (give a run folder: `rigd runs` lists them)")
    try:
        run = RunData.load(path)
    except RunDataError as exc:
        raise ConfigError(str(exc)) from None
    error = None
    try:
        with warnings.catch_warnings():
            # a killed run's .rrd has no footer; rerun warns, the report says it instead
            warnings.filterwarnings("ignore", message=".*has no footer.*")
            _ = (run.scalars, run.events)        # read now, so a bad file is seen here
    except (RuntimeError, OSError, ValueError) as exc:
        error = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        run = RunData(run.path, run.meta, [])       # no recording: empty channels, same run.json
    return Run(run, error, is_live(path))


# ------------------------------------------------------------------ formatting
def fmt(value, spec: str = "g", scale: float = 1.0, suffix: str = "") -> str:
    """A number as the page shows it; None (and NaN) as an en dash."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value)
    return f"{value * scale if scale != 1.0 else value:{spec}}{suffix}"


def plain(value) -> str:
    """Any run.json value as one short line of text."""
    if value is None:
        return "–"
    if isinstance(value, (dict, list)):
        return json.dumps(value, separators=(", ", ": "))
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def flatten(tree, prefix: str = "") -> dict[str, Any]:
    """{"control": {"kp": 0.04}} -> {"control.kp": 0.04}; lists stay values."""
    if not isinstance(tree, dict):
        return {prefix: tree} if prefix else {}
    out = {}
    for k, v in tree.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        out.update(flatten(v, key) if isinstance(v, dict) else {key: v})
    return out


def local_time(epoch_s) -> str | None:
    if not isinstance(epoch_s, (int, float)):
        return None
    return datetime.fromtimestamp(epoch_s).astimezone().isoformat(sep=" ", timespec="seconds")


# ------------------------------------------------------------------ what ran, how it ended
def what_ran(run: Run) -> list[tuple[str, str]]:
    m, d = run.data.meta, run.data
    start, end = m.get("start_wall"), m.get("end_wall")
    wall = end - start if isinstance(start, (int, float)) and isinstance(end, (int, float)) else None
    rows = [("run", d.name), ("folder", str(d.path)), ("target", d.target),
            ("software version", plain(m.get("software_version", NOT_RECORDED))),
            ("firmware version", plain(m.get("firmware_version", NOT_RECORDED))),
            ("started", local_time(start) or NOT_RECORDED),
            ("finished", local_time(end) or "–"),
            ("wall time", fmt(wall, ".1f", suffix=" s")),
            ("recording", f"{d.end_s:.2f} s of data" if not run.recording_error
             else f"could not be read: {run.recording_error}")]
    return rows


def shown_status(run: Run) -> str:
    """run.json's status as a reader should take it: a "running" run whose process is gone
    was killed."""
    status = str(run.data.meta.get("status") or "unknown")
    if status == "running" and not run.live:
        return "running in run.json, but its process is gone (killed)"
    return session_status(run.data.meta) if is_session(run.data.meta) else status


# ------------------------------------------------------------------ a daemon's session
def is_session(meta: dict) -> bool:
    """A daemon's session (rigd serve): its recording in segments, or its jobs numbered."""
    return (any(isinstance(x, dict) and "rrd" in x for x in meta.get("segments") or [])
            or any(isinstance(j, dict) and "job_no" in j for j in meta.get("jobs") or []))


def session_jobs(meta: dict) -> list[dict]:
    return [j for j in meta.get("jobs") or [] if isinstance(j, dict)]


def session_trips(meta: dict) -> list[dict]:
    """Every trip of the session (run.json `trips`: at_s, cause, job), in order."""
    return [t for t in meta.get("trips") or [] if isinstance(t, dict) and t.get("cause")]


def _count(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


def session_status(meta: dict) -> str:
    """The session's status in words: how the daemon ended, and what tripped on the way
    ("completed, 1 job tripped"): a session with a trip did not just complete."""
    status = str(meta.get("status") or "unknown")
    jobs, trips = session_jobs(meta), session_trips(meta)
    tripped = sum(1 for j in jobs if j.get("trips"))
    # cut by an abort condition (a refused job cut nothing)
    aborted = sum(1 for j in jobs if j.get("status") == "aborted" and not j.get("trips") and j.get("cut_segment"))
    between = sum(1 for t in trips if t.get("job") is None)
    parts = [status]
    if tripped:
        parts.append(_count(tripped, "job") + " tripped")
    if aborted:
        parts.append(_count(aborted, "job") + " aborted")
    if between:
        parts.append(_count(between, "trip") + " between jobs")
    return ", ".join(parts)


def job_what(job: dict) -> str:
    """A job in words: its number and command, a run's schedule by name."""
    sched = job.get("schedule") if isinstance(job.get("schedule"), dict) else {}
    what = f"run {sched['name']!r}" if job.get("job") == "run" and sched.get("name") else str(job.get("job"))
    return f"job {job['job_no']}: {what}" if _is_int(job.get("job_no")) else what


def job_rows(meta: dict) -> list[dict]:
    """One row per job of the session: its number, what it was, how it ended, its segments,
    trips and the twin's largest lag over it."""
    out = []
    for j in session_jobs(meta):
        segs = j.get("segments")
        out.append({"job_no": j.get("job_no"), "what": job_what(j), "status": j.get("status"),
                    "segments": (len(segs) if isinstance(segs, list) and not j.get("segments_dropped")
                                 else j.get("segments_finished")),
                    "cut": j.get("cut_segment"), "trips": j.get("trips") or [],
                    "twin_lag_max_s": j.get("twin_lag_max_s"), "from_s": j.get("from_s"), "to_s": j.get("to_s"),
                    "ended": j.get("ended")})
    return out


def job_segments(meta: dict) -> list[dict]:
    """The session's segment table: each job's segments (run.json `jobs[].segments`) named
    JOB/PATH, with a `job` field, and the segment a job was cut in (`cut`: why), with the
    setpoint it held."""
    from rigd.schedule.events import segment_name
    rows = []
    for j in session_jobs(meta):
        n = j.get("job_no") if _is_int(j.get("job_no")) else None
        for s in j.get("segments") or []:
            if isinstance(s, dict) and "kind" in s:
                rows.append({**s, "segment": segment_name(n, str(s.get("segment"))), "job": n})
        c = j.get("cut_segment")
        if isinstance(c, dict):
            why = "; ".join(j.get("trips") or []) or str(j.get("ended") or j.get("status"))
            rows.append({"index": c.get("index"), "segment": segment_name(n, str(c.get("segment"))), "job": n,
                         "kind": c.get("kind"), "setpoint_rad_s": c.get("setpoint_rad_s"), "cut": why})
    return rows


def ending(run: Run) -> dict:
    """status, cause, exit code and a sentence for the reader; `alarm` when it did not
    complete."""
    m = run.data.meta
    status = str(m.get("status") or "unknown")
    ended = m.get("ended")
    daemon = is_session(m)
    trips = session_trips(m) if daemon else []
    if daemon:
        jobs = session_jobs(m)
        status = session_status(m)
        sentence = (f"A daemon's session ({status}): it ran {_count(len(jobs), 'job')} for its clients"
                    + (f"; {_count(len(trips), 'trip')}, each listed below" if trips else "; nothing tripped")
                    + (". Each job's segments are in the table below." if any("job_no" in j for j in jobs) else
                       "; the segments below are read from the recording (this rigd kept no job's figures)."))
    elif status == "completed":
        sentence = "The run completed its schedule."
    elif status == "interrupted" and "exit_code" in m:
        # closed by rigd itself after a signal: its segments up to then are in run.json
        sentence = f"The run was interrupted: {ended or 'cause not recorded'}; the segments up to then are below."
    elif status in UNFINISHED and run.live:
        sentence = "The run is still going on (its process holds the run's lock): this is a report of it so far."
    elif status in UNFINISHED:
        sentence = ("The run did not finish: its process stopped without closing the run (killed, or the "
                    "machine went down), so there are no segment statistics; "
                    + ("its recording could not be read either (see What ran)." if run.recording_error
                       else "what the recording holds up to then is shown."))
    elif status == "aborted":
        sentence = f"The run was aborted: {ended or 'cause not recorded'}."
    else:
        sentence = f"The run ended: {ended or status}."
    rows = [("status", status), ("ended", plain(ended) if ended is not None else NOT_RECORDED),
            ("exit code", plain(m.get("exit_code")) if "exit_code" in m else NOT_RECORDED)]
    for key, what in (("held", "held after the schedule"), ("finalized_at", "marked interrupted at"),
                      ("recording_dropped", "recording samples dropped")):
        if key in m and m[key] is not None:
            rows.append((what, local_time(m[key]) if key == "finalized_at" else plain(m[key])))
    jobs = {j.get("job_no"): j for j in session_jobs(m)}
    for t in trips:                     # every trip of the session, with the job it cut
        job = jobs.get(t.get("job"))
        where = (job_what(job) if job is not None else f"job {t['job']}") if t.get("job") is not None \
            else "between jobs"
        rows.append((f"trip at {fmt(t.get('at_s'), '.2f')} s ({where})", plain(t["cause"])))
    return {"status": status, "sentence": sentence, "alarm": status != "completed" or bool(trips), "rows": rows}


def schedule(meta: dict) -> tuple[list[tuple[str, str]], list[str], list[list[str]]]:
    """(top-level fields, segment columns, segment rows) of run.json's schedule; columns
    that are empty in every segment are left out."""
    sched = meta.get("schedule") if isinstance(meta.get("schedule"), dict) else {}
    top = [(k, abort_words(v) if k == "abort" and isinstance(v, dict) else plain(v))
           for k, v in sched.items() if k != "segment"]
    segs = [s for s in sched.get("segment") or [] if isinstance(s, dict)]
    cols: list[str] = []
    for s in segs:          # a container's body ("segment") is told in words, not as its JSON
        cols += [k for k in s if k not in cols and k != "segment"]
    cols = [c for c in cols if any(s.get(c) is not None for s in segs)]

    def shown(s, c):
        v = s.get(c)
        if c == "abort" and isinstance(v, dict):
            return abort_words(v)
        if isinstance(v, list) and all(_number(x) for x in v):
            return ", ".join(f"{x:.6g}" for x in v)
        return plain(v)
    return top, cols + ["in words"], [[shown(s, c) for c in cols] + [segment_words(s)] for s in segs]


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _rad_s(v, stair: str = "the stair's speed") -> str:
    """A speed of run.json's schedule in words: None in a staircase's body is its stair's."""
    if v is None:
        return stair
    return f"{v:.6g} rad/s" if _number(v) else plain(v)


def _s(v) -> str:
    return f"{v:g} s" if _number(v) else plain(v)


def abort_words(a: dict) -> str:
    """A segment's or the schedule's abort conditions in words."""
    parts = []
    if a.get("speed_error_rad_s") is not None:
        parts.append(f"|speed - setpoint| > {plain(a['speed_error_rad_s'])} rad/s")
    if a.get("speed_error_frac") is not None:
        parts.append(f"|speed - setpoint| > {fmt(a['speed_error_frac'], 'g', 100, ' %')} of the setpoint")
    for key, what in (("tip_radius_m", "tip radius"), ("verticality_m", "verticality")):
        r = a.get(key)
        if isinstance(r, list) and len(r) == 2:
            parts.append(f"{what} outside {plain(r[0])}..{plain(r[1])} m")
    cond = " or ".join(parts) + (f" for {_s(a['for_s'])}" if parts and _number(a.get("for_s")) else "")
    if a.get("max_time_s") is not None:
        cond += (" or " if cond else "") + f"the run's elapsed time past {_s(a['max_time_s'])}"
    return f"abort if {cond or plain({k: v for k, v in a.items() if v is not None})}"


def segment_words(s: dict) -> str:
    """One segment of run.json's schedule (a validated schedule's model_dump: SI fields,
    None where not given) in words; a repeat's or staircase's body too, its steps numbered."""
    if not isinstance(s, dict):
        return plain(s)
    kind = s.get("kind")
    if kind == "hold":
        text = f"hold {_rad_s(s.get('speed_rad_s'))} for {_s(s.get('duration_s'))}"
    elif kind == "ramp":
        how = f"at {plain(s.get('rate_rad_s2'))} rad/s^2" if s.get("duration_s") is None else \
            f"over {_s(s.get('duration_s'))}"
        text = f"ramp to {_rad_s(s.get('to_rad_s'))} {how}"
    elif kind == "step":
        text = f"step to {_rad_s(s.get('to_rad_s'))}, then {_s(s.get('duration_s'))}"
    elif kind == "settle":
        text = (f"settle at {_rad_s(s.get('speed_rad_s'))} within {fmt(s.get('tolerance_frac'), 'g', 100, ' %')} "
                f"for {_s(s.get('min_s'))} (at most {_s(s.get('timeout_s'))})")
    elif kind == "adams-step":
        text = (f"adams-step from {_rad_s(s.get('h0'))} at {_s(s.get('x0'))} to {_rad_s(s.get('h1'))} "
                f"at {_s(s.get('x1'))}")
    elif kind == "mark":
        text = f"mark {plain(s.get('text'))!r}" if isinstance(s.get("text"), str) else "mark"
    elif kind == "pause":
        text = "pause for the operator" + (f" ({s['text']!r})" if isinstance(s.get("text"), str) else "") + \
            ("; the motor stopped meanwhile" if s.get("stop") else "")
    elif kind == "shape":
        asked = next(((w, s[f]) for w, f in (("verticality", "verticality_m"), ("tip radius", "tip_radius_m"))
                      if _number(s.get(f))), None)
        what = f"{asked[0]} {asked[1]:.4g} m" if asked else f"speed {_rad_s(s.get('speed_rad_s'))}"
        text = (f"hold the shape {what} on the {plain(s.get('branch') or 'auto')} branch for "
                f"{_s(s.get('duration_s'))} (its speed from the twin's steady branch)")
    elif kind in ("repeat", "staircase"):
        body = [b for b in s.get("segment") or [] if isinstance(b, dict)] if isinstance(s.get("segment"), list) else []
        steps = "; ".join(f"{i}. {segment_words(b)}" for i, b in enumerate(body, 1)) or "nothing"
        if kind == "repeat":
            text = f"repeat {plain(s.get('count'))} times: {steps}"
        else:
            if isinstance(s.get("speeds_rad_s"), list):
                speeds = s["speeds_rad_s"]
                stairs = (f"at {len(speeds)} speeds: " + ", ".join(f"{v:.6g}" if _number(v) else plain(v)
                                                                    for v in speeds) + " rad/s")
            else:
                stairs = (f"from {_rad_s(s.get('from_rad_s'))} to {_rad_s(s.get('to_rad_s'))} in steps of "
                          f"{_rad_s(s.get('step_rad_s'))}")
            text = f"staircase {stairs}; at each stair: {steps}"
    else:
        return plain({k: v for k, v in s.items() if v is not None})
    if isinstance(s.get("abort"), dict):
        text += f" ({abort_words(s['abort'])})"
    if isinstance(s.get("note"), str):
        text += f" (note: {s['note']})"
    return text


# ------------------------------------------------------------------ segments
@dataclass(frozen=True)
class Column:
    key: str                           # run.json's field
    header: str
    show: Callable[[Any], str]


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _speed(v):
    return fmt(v, ".4f")


SEGMENT_COLUMNS = [
    Column("index", "#", lambda v: str(v + 1) if _is_int(v) else plain(v)),      # counted from 1
    Column("segment", "segment", plain),
    Column("kind", "kind", plain),
    Column("setpoint_rad_s", "setpoint (rad/s)", _speed),
    Column("duration_s", "duration (s)", lambda v: fmt(v, ".2f")),
    Column("mean_rad_s", "mean (rad/s)", _speed),
    Column("rms_error_rad_s", "RMS error (rad/s)", lambda v: fmt(v, ".3g")),
    Column("settle_s", "settle time (s)", lambda v: fmt(v, ".2f")),
    Column("overshoot_frac", "overshoot", lambda v: fmt(v, ".2f", 100, " %")),
]
TRUE_COLUMNS = [       # the plant's own speed: the simulated rig only
    Column("true_mean_rad_s", "true mean (rad/s)", _speed),
    Column("true_rms_error_rad_s", "true RMS error (rad/s)", lambda v: fmt(v, ".3g")),
    Column("true_settle_s", "true settle time (s)", lambda v: fmt(v, ".2f")),
    Column("true_overshoot_frac", "true overshoot", lambda v: fmt(v, ".2f", 100, " %")),
]
EDGES = Column("edges", "edges", plain)
JOB_COLUMN = Column("job", "job", plain)      # a daemon's session: the job a segment ran in


def segments(meta: dict) -> list[dict]:
    """run.json's per-segment figures: the entries with a kind (one per segment run)."""
    return [s for s in meta.get("segments") or [] if isinstance(s, dict) and "kind" in s]


RUN_COLUMN = Column("run", "run", plain)      # a resumed experiment: the run folder a segment ran in


def resumed_parts(meta: dict, depth: int = 0) -> tuple[list[dict], list[str]]:
    """A resumed run's earlier parts (`rigd run --resume`): the segments the runs it resumed
    finished before the segment it resumed at, oldest first, each marked with its run folder
    (`run`), and a line per part saying so. Nothing for a run that resumed nothing."""
    import json
    from pathlib import Path
    r = meta.get("resumed")
    if not isinstance(r, dict) or not r.get("from_run") or depth > 50:
        return [], []
    path, at = Path(str(r["from_run"])), r.get("from_index")
    words = f"This run resumed {path.name} at segment {r.get('from_segment')}, after a lead-in to the " \
            "setpoint that segment starts from"
    try:
        prev = json.loads((path / "run.json").read_text())
    except (OSError, ValueError) as exc:
        return [], [f"{words}; its run.json cannot be read ({type(exc).__name__}), so its segments are not shown."]
    if not isinstance(prev, dict) or not isinstance(at, int):
        return [], [f"{words}; its run.json says nothing of its segments."]
    before, lines = resumed_parts(prev, depth + 1)
    mine = [dict(s, run=path.name) for s in segments(prev) if isinstance(s.get("index"), int) and s["index"] < at]
    if depth:                                    # a part further back: named, not "this run"
        words = words.replace("This run", "The run it resumed" if depth == 1 else "An earlier part", 1)
    return before + mine, lines + [f"{words}: the {len(mine)} rows marked {path.name} ran there."]


SPEED_KEYS = ("setpoint_rad_s", "mean_rad_s", "rms_error_rad_s", "true_mean_rad_s", "true_rms_error_rad_s")
SHAPE_COLUMNS = (("twin_tip_radius_m", "twin tip radius"), ("twin_verticality_m", "twin verticality"),
                 ("measured_tip_radius_m", "measured tip radius"), ("measured_verticality_m", "measured verticality"))


def _in_units(c: Column, units) -> Column:
    """A speed column shown in `units` (rad/s columns as they are)."""
    from rigd.display_units import DIGITS, SPEEDS
    if c.key not in SPEED_KEYS or units.speed == "rad/s":
        return c
    spec = ".3g" if "rms" in c.key else f".{DIGITS[units.speed]}f"
    return Column(c.key, c.header.replace("rad/s", units.speed),
                  lambda v, k=SPEEDS[units.speed]: fmt(v, spec, k))


def shape_columns(segs: list[dict], units) -> list[Column]:
    """Each hold's tip radius and verticality (run.json's, as the hold ended): the twin's
    where any segment has them, the cameras' where they measured any; in `units`."""
    from rigd.display_units import DIGITS, LENGTHS
    spec, k = f".{DIGITS[units.length]}f", LENGTHS[units.length]
    return [Column(key, f"{name} ({units.length})", lambda v: fmt(v, spec, k)) for key, name in SHAPE_COLUMNS
            if any(s.get(key) is not None for s in segs)]


def segment_columns(segs: list[dict], units=None) -> list[Column]:
    """The segment table's columns: lengths and speeds in `units` (default cm,rad/s)."""
    from rigd.display_units import Units
    u = units or Units()
    true = any(s.get(c.key) is not None for s in segs for c in TRUE_COLUMNS)
    return ([_in_units(c, u) for c in SEGMENT_COLUMNS + (TRUE_COLUMNS if true else [])]
            + shape_columns(segs, u) + [EDGES])




# ------------------------------------------------------------------ tach and link
LINK_NAMES = {   # /rig/link/<name>: what it counts (the link's summary, logged once a second)
    "frames": "MAVLink frames received from the rig",
    "seq_gaps": "frames missing, by sequence number (gaps)",
    "bad_crc": "frames refused for a bad checksum",
    "reconnects": "times the link reconnected",
    "reader_errors": "serial read errors",
    "edges": "tach edges the firmware counted",
    "telemetry_hz": "telemetry rate (Hz)",
    "latency_ms_mean": "mean command round trip (ms)",
}


def link_stats(run: Run) -> list[tuple[str, str, str]]:
    """(name, what, last value and when) of every /rig/link/* scalar, known ones first."""
    prefix = "/rig/link/"
    have = {k[len(prefix):]: v for k, v in run.data.scalars.items() if k.startswith(prefix) and len(v[0])}
    order = [n for n in LINK_NAMES if n in have] + sorted(n for n in have if n not in LINK_NAMES)
    rows = []
    for n in order:
        t, v = have[n]
        rows.append((n, LINK_NAMES.get(n, ""), f"{fmt(float(v[-1]), 'g')} (at {t[-1]:.1f} s)"))
    return rows


def last_telemetry(run_dir: Path) -> dict | None:
    """The rig's last RIG_TELEMETRY in the live link.tlog (its counters since the MCU's last
    boot), from the file's tail only: parsing a whole tlog takes about 1 ms a frame."""
    path = Path(run_dir) / "link.tlog"
    try:
        with open(path, "rb") as fh:
            fh.seek(0, 2)
            fh.seek(max(0, fh.tell() - 4096))
            buf = bytearray(fh.read())
    except OSError:
        return None
    from rigd.link import rigd_mavlink as mav
    from rigd.link.framing import DIALECT_MAX_PAYLOAD, split_frames
    parser, last = mav.MAVLink(None), None
    for frame in split_frames(buf, DIALECT_MAX_PAYLOAD):   # the tlog's timestamps are skipped as noise
        try:
            msg = parser.decode(bytearray(frame))
        except Exception:                                  # a false frame start: its CRC fails
            continue
        if msg.get_type() == "RIG_TELEMETRY":
            last = msg
    if last is None:
        return None
    return {"rejected_edges": last.rejected_edges, "edge_count": last.edge_count,
            "bad_frames": last.bad_frames, "time_s": last.time_us / 1e6}


_TACH_EVENT = re.compile(r"tach|edge|outlier", re.I)


def tach_quality(run: Run, telemetry: dict | None) -> list[tuple[str, str, str]]:
    """(what, value, where it comes from) for what rigd records of the tach's quality."""
    m = run.data.meta
    ctl = (m.get("config") or {}).get("control") or {}
    segs = segments(m)
    edges = run.data.series("/rig/link/edges")
    rows = [("tach edges counted by the firmware",
             fmt(float(edges[1][-1]), "g") if edges is not None and len(edges[0]) else NOT_RECORDED,
             "recording: /rig/link/edges (last value)")]
    seg_edges = [s["edges"] for s in segs if isinstance(s.get("edges"), int)]
    rows.append(("tach edges used, all segments", str(sum(seg_edges)) if seg_edges else NOT_RECORDED,
                 "run.json: segments[].edges (per segment in the table above)"))
    rows.append(("edges refused by the firmware's glitch filter (too close together)",
                 str(telemetry["rejected_edges"]) if telemetry else NOT_RECORDED,
                 "link.tlog: the last RIG_TELEMETRY.rejected_edges (since the MCU's last boot)"))
    gate = f"outlier gate: a period over {fmt(ctl.get('outlier_frac'), 'g', 100, ' %')} from the model's prediction"
    if "rejected_edges" in m:
        rows.append((f"periods rejected by the estimator ({gate})", plain(m["rejected_edges"]),
                     "run.json: rejected_edges (the segments' sum; each segment's in segments[].rejected_edges)"))
    else:
        rows.append((f"periods rejected by the estimator ({gate})", NOT_RECORDED,
                     "the estimator counts them during the run, but rigd writes no count to run.json or "
                     f"the recording; {plain(ctl.get('max_rejected_edges'))} in a row trip the run "
                     "(control.max_rejected_edges)"))
    events = [(t, text) for t, text in run.data.events if _TACH_EVENT.search(text)]
    rows.append(("tach events (trips, tach loss)",
                 "unknown: the recording could not be read" if run.recording_error else
                 "; ".join(f"{t:.2f} s: {text}" for t, text in events) if events else "none",
                 "recording: /rig/events"))
    return rows


# ------------------------------------------------------------------ twin
TWIN_FIELDS = [("twin_resets", "twin restarts (after a failure)"),
               ("twin_last_error", "the twin's last error"),
               ("twin_skipped_posts", "rig samples the twin skipped (it was busy)"),
               ("twin_lag_events", "times the twin fell behind its lag limit"),
               ("twin_busy_s", "time the twin spent stepping (s)")]
LAG_FIELDS = [("max_s", "lag, largest (s)"), ("p99_s", "lag, 99th percentile (s)"), ("limit_s", "lag limit (s)"),
              ("over_count", "episodes over the limit"), ("over_s", "time over the limit (s)"),
              ("samples", "lag samples")]


def twin_health(meta: dict) -> tuple[str | None, list[tuple[str, str]]]:
    """(a note when there is no twin, rows) of the twin's lag and restarts."""
    if not meta.get("twin") and not any(k in meta for k, _ in TWIN_FIELDS):
        return "no twin in this run (--twin-preset none)", []
    lag = meta.get("twin_lag") if isinstance(meta.get("twin_lag"), dict) else None
    rows = [(what, plain(lag.get(k)) if lag is not None and k in lag else NOT_RECORDED) for k, what in LAG_FIELDS]
    rows += [(what, plain(meta[k]) if k in meta else NOT_RECORDED) for k, what in TWIN_FIELDS]
    return None, rows


# ------------------------------------------------------------------ several runs
COMPARED = ["kind", "setpoint_rad_s", "mean_rad_s", "rms_error_rad_s", "settle_s"]


def _same_segment(a: dict | None, b: dict | None) -> bool:
    if a is None or b is None or a.get("kind") != b.get("kind"):
        return False
    sa, sb = a.get("setpoint_rad_s"), b.get("setpoint_rad_s")
    if sa is None or sb is None:
        return sa is sb
    return math.isclose(sa, sb, rel_tol=1e-6, abs_tol=1e-9)


def comparison(per_run: list[list[dict]]) -> dict:
    """Segments side by side by index: rows [(index, [segment or None per run], matches)],
    whether the schedules match, and a sentence saying how they were compared."""
    n = max((len(s) for s in per_run), default=0)
    rows = []
    for i in range(n):
        cells = [s[i] if i < len(s) else None for s in per_run]
        rows.append((i, cells, all(_same_segment(cells[0], c) for c in cells[1:])))
    same = all(ok for _, _, ok in rows) and len({len(s) for s in per_run}) == 1
    if same:
        note = f"The runs ran the same {n} segments: each row compares one segment across the runs."
    elif any(not s for s in per_run):
        empty = ", ".join(f"run {k + 1}" for k, s in enumerate(per_run) if not s)
        note = (f"{empty} has no segment figures in run.json (it did not finish): rows compare segments by "
                "index where there are any.")
    else:
        counts = ", ".join(str(len(s)) for s in per_run)
        off = [str(i + 1) for i, _, ok in rows if not ok]
        note = (f"The runs' schedules differ ({counts} segments; rows {', '.join(off)} do not match in kind or "
                "setpoint): rows compare segments by index, the ones that do not match are marked.")
    return {"rows": rows, "same_schedule": same, "note": note}


def differences(metas: list[dict]) -> list[tuple[str, list[str]]]:
    """The settings that differ between runs: (dotted key, value per run)."""
    keys = ("target", "software_version", "firmware_version", "config", "motor_model", "twin")
    flat = [flatten({k: m.get(k) for k in keys}) for m in metas]
    names = []
    for f in flat:
        names += [k for k in f if k not in names]
    return [(k, [plain(f.get(k)) for f in flat]) for k in names if len({plain(f.get(k)) for f in flat}) > 1]
