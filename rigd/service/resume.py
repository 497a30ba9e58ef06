"""Where a schedule resumes: `rigd run SCHEDULE --resume RUN` continues after the last segment
that run folder completed (a trip, a signal or a lost link cut the rest).

A standalone run's run.json keeps its schedule, its segments and the one a trip cut; a
daemon session's keeps each job (`jobs`) with its schedule's fingerprint, the index it
started at and the segment it cut. The schedule given must be the one that ran (its
fingerprint, rigd.schedule.model.schedule_fingerprint): an edited schedule is refused, and
`--from SEGMENT` starts any schedule part-way instead. Errors are one line (ConfigError)
naming the run folder and the reason; nothing moves before they are checked.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from rigd.config import ConfigError
from rigd.schedule.model import schedule_fingerprint


class ResumeRefused(ConfigError):
    """Why a run cannot be resumed, as `rigd run --resume WHERE` says it; `why` without that
    prefix (the web page asks with no --resume)."""

    def __init__(self, where, why: str):
        super().__init__(f"--resume {where}: {why}")
        self.why = why


@dataclass
class ResumePoint:
    segment: str                  # the path of the first segment to run, as the run printed it
    index: int
    run_dir: str
    words: str                    # "from segment 3 (hold), which it cut in 20261222-063427-three-holds"

    def fields(self) -> dict:
        """For the new run's run.json `resumed`, so a report can join the parts."""
        return {"from_run": self.run_dir, "from_segment": self.segment, "from_index": self.index}


def _read(run_dir: str) -> dict:
    path = Path(run_dir) / "run.json"
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise ResumeRefused(run_dir, "no run.json (is it a run folder?)") from None
    except (OSError, ValueError) as exc:
        raise ResumeRefused(run_dir, f"run.json cannot be read ({exc})") from None
    if not isinstance(meta, dict):
        raise ResumeRefused(run_dir, "run.json is not an object")
    return meta


def ran_this(meta: dict, fingerprint: str) -> bool:
    """Whether a run folder's run.json is of a run (or a daemon session) of that schedule."""
    if isinstance(meta.get("jobs"), list):
        return any(isinstance(j, dict) and isinstance(j.get("schedule"), dict)
                   and j["schedule"].get("sha256") == fingerprint for j in meta["jobs"])
    stored = meta.get("schedule")
    return isinstance(stored, dict) and schedule_fingerprint(stored) == fingerprint


def latest_of(root: Path, schedule) -> str:
    """`--resume latest`: the newest run folder under `root` that ran this schedule (a run,
    or a daemon session with a job of it), or one ConfigError line."""
    from rigd.record.run_names import read_runs
    if not root.is_dir():
        raise ResumeRefused("latest", f"{root}: no such folder (--runs-dir)")
    fingerprint = schedule.fingerprint()
    for folder, meta in reversed(read_runs(root)):
        if isinstance(meta, dict) and ran_this(meta, fingerprint):
            return str(folder)
    raise ResumeRefused("latest", f"no run of schedule {schedule.name!r} as it is now under {root} "
                      "(rigd runs lists them; --from SEGMENT starts it part-way)")


def resume_point(run_dir: str, schedule, planned: bool = True) -> ResumePoint:
    """The segment `schedule` resumes at after the run folder `run_dir`, or one ConfigError.
    `planned` False: its shape segments are not planned here (a daemon's job: the daemon plans
    them on its own twin), so the point is taken from the segment the run cut alone."""
    meta = _read(run_dir)
    fingerprint = schedule.fingerprint()
    from rigd.record.run_folder import is_live
    # a run still "running" with no process, or one a later start marked interrupted
    died = (meta.get("status") in (None, "running") and not is_live(Path(run_dir))) or "finalized_at" in meta
    if isinstance(meta.get("jobs"), list):                 # a daemon session: its jobs
        if died:                                           # its last job may be missing from jobs
            raise ResumeRefused(run_dir, f"the daemon ended without closing this session (killed?), "
                              "so its last job may be missing from its record; --from SEGMENT starts the "
                              "schedule part-way")
        runs = [j for j in meta["jobs"] if isinstance(j, dict) and isinstance(j.get("schedule"), dict)]
        mine = [j for j in runs if j["schedule"].get("sha256") == fingerprint]
        if not mine:
            ran = sorted({repr(j["schedule"].get("name")) for j in runs})
            same_name = repr(schedule.name) in ran
            raise ResumeRefused(run_dir, f"no job of schedule {schedule.name!r} as it is now in this daemon "
                              "session" + (" (one of that name ran: edited since?)" if same_name else
                                           f" (it ran {', '.join(ran)})" if ran else " (it ran no schedule)")
                              + "; --from SEGMENT starts it part-way")
        last = mine[-1]
        start, finished = last["schedule"].get("from_index") or 0, last.get("segments_finished") or 0
        status, cut = last.get("status"), last.get("cut_segment")
    else:                                                   # a standalone run
        if died:                                           # its figures are written as it closes
            raise ResumeRefused(run_dir, f"that run did not end (killed?), so its run.json lists no "
                              "finished segments; --from SEGMENT starts the schedule part-way (its progress "
                              "lines said where it was)")
        stored = meta.get("schedule")
        if not isinstance(stored, dict) or schedule_fingerprint(stored) != fingerprint:
            name = stored.get("name") if isinstance(stored, dict) else None
            raise ResumeRefused(run_dir, "it ran " + (f"schedule {name!r}" if name else "another schedule")
                              + f", not this {schedule.name!r} as it is now (edited since?); --from SEGMENT "
                              "starts this one part-way")
        segs = [s for s in meta.get("segments") or [] if isinstance(s, dict) and isinstance(s.get("index"), int)]
        start = (meta.get("resumed") or {}).get("from_index") or 0
        finished = (segs[-1]["index"] + 1 - start) if segs else 0
        status, cut = meta.get("status"), meta.get("cut_segment")
    if status == "completed":
        raise ResumeRefused(run_dir, f"that run of {schedule.name!r} completed: nothing to resume")
    if not planned:
        return _unplanned_point(run_dir, schedule, cut)
    primitives = schedule.primitives()
    paths = [p for p, _ in primitives]
    index = cut["index"] if isinstance(cut, dict) and isinstance(cut.get("index"), int) else start + finished
    if not 0 <= index < len(paths):
        raise ResumeRefused(run_dir, f"its last segment ({index} of {len(paths)}) is the schedule's "
                          "end: nothing to resume")
    from rigd.schedule.shape import shape_start
    where, where_kind = paths[index], primitives[index][1].kind
    why = "which it cut" if isinstance(cut, dict) else f"after the segments it finished ({status or 'no status'})"
    index = shape_start(primitives, index)          # a shape segment again from its path's start
    kind = primitives[index][1].kind
    if paths[index] == where:
        words = f"from segment {where} ({kind}), {why} in {Path(run_dir).name}"
    else:
        words = (f"from segment {paths[index]} ({kind}): shape segment {primitives[index][1].shape_tag['segment']} "
                 f"again from its start, its path landing the line on its branch (segment {where} ({where_kind}), "
                 f"{why} in {Path(run_dir).name}, is part of it)")
    return ResumePoint(paths[index], index, str(run_dir), words)


def _unplanned_point(run_dir: str, schedule, cut) -> ResumePoint:
    """Where a daemon's job with shape segments resumes, without this side's plan of them: the
    shape segment the run cut (its number: the daemon starts it again from its path's first
    part on its own plan), or the cut segment's own path where that is no part of a shape
    (those paths do not depend on any plan). A run that stopped between segments, with no cut,
    names its place by index in the daemon's plan only: refused, --from says where instead."""
    name = Path(run_dir).name
    shape = cut.get("shape") if isinstance(cut, dict) else None
    if isinstance(shape, dict) and isinstance(shape.get("segment"), str):
        return ResumePoint(shape["segment"], -1, str(run_dir),
                           f"from shape segment {shape['segment']} again from its start on the daemon's plan, its "
                           f"path landing the line on its branch (segment {cut.get('segment')} "
                           f"({cut.get('kind')}), which it cut in {name}, is part of it)")
    shapes = {n for n, _ in schedule.shapes()}
    seg = cut.get("segment") if isinstance(cut, dict) else None
    if isinstance(seg, str) and seg.split(".")[0] not in shapes:
        return ResumePoint(seg, -1, str(run_dir), f"from segment {seg} ({cut.get('kind')}), which it cut in {name}")
    raise ResumeRefused(run_dir, f"it cut no segment, and {schedule.name!r} has shape segments, whose parts the "
                        "daemon numbers on its own plan; --from SEGMENT (a shape segment by its number) starts it "
                        "part-way")
