"""Schedules the page sends to the daemon: the examples beside the package, or a TOML file
the person uploads, checked as `rigd run FILE --dry-run` checks a file (the same one-line
errors naming the file, the same plan: rigd.schedule.profile.dry_run) before the page offers
to start it, and asked where it would resume after a run of it that did not finish
(rigd.service.resume, as `rigd run FILE --resume RUN`). The texts checked are kept (a few,
by fingerprint) so a run in the history can be resumed with the very schedule that ran."""
from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from pathlib import Path

from rigd.config import ConfigError
from rigd.web.history import run_folder

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"   # a checkout's examples/
KEPT_TEXTS = 32
KEPT_BYTES = 16 * 1024 * 1024
KEPT_PLANS = 8                  # dry runs kept by the text's sha256 (a shape schedule's takes seconds)
KEPT_PLAN_SEGMENTS = 100_000    # and their segments together (a 100000-segment one holds ~140 MB): the newest kept
SHOWN_ROWS = 100                # a reply's plan: the first and last this many rows, and the count (100000
                                # segments were a 25.6 MB reply, the schedule echoed and every row)
FIELDS = ("example", "schedule", "name", "sha256", "run")


class Schedules:
    def __init__(self, prepare, runs_root: Path | None, examples: Path | None = EXAMPLES):
        # prepare(schedule, source): the daemon's own run checks (RigService.prepare_schedule):
        # a schedule the page calls valid is one the daemon runs
        self.prepare = prepare
        self.runs_root = runs_root
        self.examples_dir = examples if examples is not None and examples.is_dir() else None
        self._texts: OrderedDict[str, tuple[str, str]] = OrderedDict()   # sha256 -> (name, text)
        self._lock = threading.Lock()                # the page's requests come on threads of their own
        self._plans: OrderedDict[str, tuple] = OrderedDict()
        self._planning = threading.Lock()

    def examples(self) -> list[str]:
        return sorted(p.name for p in self.examples_dir.glob("*.toml")) if self.examples_dir else []

    def known(self, sha256: str) -> bool:
        with self._lock:
            return sha256 in self._texts

    def plan(self, body) -> dict:
        """The dry run of the schedule a request names ({"example": NAME} | {"schedule": TEXT,
        "name": FILE} | {"sha256": one checked before}; "run": the run folder to resume after,
        else the latest that ran it), or {"ok": false, "error": one line}."""
        try:
            name, text = self._source(body)
            return self._plan(name, text, body.get("run"))
        except ConfigError as exc:
            return {"ok": False, "error": str(exc)}

    def _source(self, body) -> tuple[str, str]:
        if not isinstance(body, dict):
            raise ConfigError("plan: a JSON object with \"example\", \"schedule\" or \"sha256\"")
        unknown = sorted(set(body) - set(FIELDS))
        if unknown:
            raise ConfigError(f"plan: {unknown[0]}: unknown field (" + ", ".join(FIELDS) + ")")
        given = [k for k in ("example", "schedule", "sha256") if body.get(k) is not None]
        if len(given) != 1:
            raise ConfigError("plan: give one of \"example\", \"schedule\" (with \"name\") or \"sha256\"")
        key, value = given[0], body[given[0]]
        if not isinstance(value, str) or not value:
            raise ConfigError(f"plan: {key}: a non-empty string")
        if key == "example":
            if value not in self.examples():
                raise ConfigError(f"plan: example {value!r}: no such example (" + ", ".join(self.examples()) + ")")
            from rigd.schedule.model import ScheduleError, read_schedule_text
            path = self.examples_dir / value
            try:
                return str(path), read_schedule_text(path)
            except ScheduleError as exc:
                raise ConfigError(str(exc)) from None
        if key == "sha256":
            with self._lock:
                kept = self._texts.get(value)
            if kept is None:
                raise ConfigError(f"plan: sha256 {value[:12]}...: not a schedule this page has checked "
                                  "since the daemon started; load its file again")
            return kept
        name = body.get("name") or "schedule"
        if not isinstance(name, str) or len(name) > 200 or "\n" in name:
            raise ConfigError("plan: name: the file's name, one line of at most 200 characters")
        return Path(name).name, value                 # as the CLI names a file given in its folder

    def _plan(self, name: str, text: str, run) -> dict:
        key = hashlib.sha256(f"{name}\0{text}".encode()).hexdigest()
        with self._planning:                        # one at a time (seconds of a core for shapes)
            done = self._plans.get(key)
            if done is None:
                done = self._plans[key] = self._planned(name, text)
                while len(self._plans) > KEPT_PLANS or (len(self._plans) > 1 and sum(
                        len(p["segments"]) for _, _, p in self._plans.values()) > KEPT_PLAN_SEGMENTS):
                    self._plans.popitem(last=False)
            self._plans.move_to_end(key)
        schedule, sha, plan = done
        self._keep(sha, name, text)
        resume, refused = self._resume(schedule, run)   # the runs change: asked each time
        # the text is not sent back: the page starts it by its sha256 (text())
        return {"ok": True, "name": name, "sha256": sha, "plan": _trimmed(plan),
                "resume": resume, "resume_refused": refused}

    def text(self, sha256: str) -> str | None:
        """The text of a schedule checked here (by its fingerprint), else None."""
        with self._lock:
            kept = self._texts.get(sha256)
        return kept[1] if kept else None

    def _planned(self, name: str, text: str) -> tuple:
        """(the schedule, its fingerprint, its dry run) as the daemon would run it, or ConfigError."""
        from rigd.schedule.model import ScheduleError, load_text
        from rigd.schedule.profile import dry_run
        from rigd.service.protocol import BadRequest
        try:
            schedule = load_text(text, name)
        except ScheduleError as exc:               # as the CLI prints it: a line per error, each naming the file
            raise ConfigError(str(exc)) from None
        try:
            self.prepare(schedule, name)            # shape segments resolved on the daemon's twin, in place
        except BadRequest as exc:
            raise ConfigError(str(exc)) from None
        plan = dry_run(schedule)
        if schedule.shapes():                       # as rigd run --dry-run --json gives them
            from rigd.schedule.shape import plan_rows
            plan["shapes"] = plan_rows(schedule)
        return schedule, schedule.fingerprint(), plan

    def _resume(self, schedule, run) -> tuple[dict | None, str | None]:
        """Where a run of this schedule would resume (ResumePoint's fields), or why not."""
        from rigd.service.resume import ResumeRefused, latest_of, resume_point
        root = self.runs_root
        if root is None:
            return None, "this daemon records no runs (--no-record): nothing to resume from"
        try:
            if run is None:
                run_dir = latest_of(root, schedule)
            else:
                folder = run_folder(root, run) if isinstance(run, str) else None
                if folder is None:
                    raise ConfigError(f"plan: run {run!r}: no run folder of that name under {root}")
                run_dir = str(folder)
            point = resume_point(run_dir, schedule)
        except ResumeRefused as exc:
            return None, exc.why                    # no --resume here: the reason alone
        except ConfigError as exc:
            return None, str(exc)
        return {"segment": point.segment, "index": point.index, "words": point.words,
                "run": Path(point.run_dir).name}, None

    def _keep(self, sha: str, name: str, text: str) -> None:
        with self._lock:
            self._texts[sha] = (name, text)
            self._texts.move_to_end(sha)
            while len(self._texts) > KEPT_TEXTS or (
                    len(self._texts) > 1 and sum(len(t) for _, t in self._texts.values()) > KEPT_BYTES):
                self._texts.popitem(last=False)


def _trimmed(plan: dict, shown: int = SHOWN_ROWS) -> dict:
    """The plan with its row lists cut to the first and last `shown` rows; `rows_left_out`
    says how many of each went (none: the plan as `rigd run --dry-run --json` prints it)."""
    out, left = dict(plan), {}
    for key in ("segments", "shapes"):
        rows = plan.get(key)
        if isinstance(rows, list) and len(rows) > 2 * shown:
            out[key] = rows[:shown] + rows[-shown:]
            left[key] = len(rows) - 2 * shown
    if left:
        out["rows_left_out"] = left
        out["segment_count"] = len(plan["segments"])
    return out
