"""The report's page: for each run what ran, how it ended, its segments, speed, tach, link,
twin and tether pictures; with several runs first a comparison of them.

Ids a reader (or a test) can find: one run's segments table is id="segments" (with several
runs id="segments-K", K = 1, 2, ... in the order given), each segment row class="segment",
each figure cell class=<run.json field> with data-value=<run.json's value, as JSON>; the
comparison table is id="comparison", one <colgroup class="run"> per run."""
from __future__ import annotations

import json
from rigd.report import facts
from rigd.report.html import cell, details, esc, facts_table, image, page, para, row, table
from rigd.report.pictures import Picture

RUN_TITLES = {"speed": "Speed and duty", "superposition": "Superposition", "tip-path": "Tip path",
              "curves": "Curves against speed", "gallery": "The tether's shape at each hold"}


def _num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def figure_block(pic: Picture, heading: str) -> str:
    if pic.png is None:
        return f"<h3>{esc(heading)}</h3>" + para(pic.caption, "missing")
    return f"<h3>{esc(heading)}</h3>" + image(pic.png, pic.title) + para(pic.caption, "caption")


def segments_table(segs: list[dict], table_id: str, units=None) -> str:
    cols = facts.segment_columns(segs, units)        # units: rigd.display_units.Units (default cm,rad/s)
    if any("job" in s for s in segs):       # a daemon's session: one table, each row's job first
        cols = [facts.JOB_COLUMN] + cols
    if any("run" in s for s in segs):       # a resumed experiment: the run folder of each row
        cols = [facts.RUN_COLUMN] + cols
    head = [row([cell(c.header, "th", scope="col") for c in cols])]
    body = []
    for s in segs:
        cells = []
        for c in cols:
            v = s.get(c.key)
            text = c.show(v)
            if c.key == "kind" and v == "mark":
                text = f"mark: {s.get('text', '')}"
            elif c.key == "kind" and s.get("cut"):
                text = f"{text}, cut short: {s['cut']}"
            elif c.key == "settle_s" and s.get("settled") is False:
                text = "not settled" if v is None else f"{text} (not settled)"
            cells.append(cell(text, class_=f"{c.key} num" if _num(v) else c.key, data_value=json.dumps(v)))
        body.append(row(cells, class_="segment"))
    return table(head, body, id=table_id, class_="segments")


def _what_ran(run: facts.Run, k: int) -> str:
    m = run.data.meta
    top, cols, rows = facts.schedule(m)
    out = ["<h3>What ran</h3>", facts_table(facts.what_ran(run))]
    if top or rows:
        out.append("<h4>Schedule</h4>" + facts_table(top))
        head = [row([cell("#", "th", scope="col")] + [cell(c, "th", scope="col") for c in cols])]
        body = [row([cell(str(i + 1), class_="num")] + [cell(v) for v in r]) for i, r in enumerate(rows)]
        out.append(table(head, body, id=f"schedule-{k}", class_="schedule"))
    else:
        out.append(para("schedule: " + facts.NOT_RECORDED, "missing"))
    for key, what in (("config", "rigd settings (config: link, control)"), ("motor_model", "motor model"),
                      ("twin", "twin configuration")):
        value = m.get(key)
        body = facts_table([(k2, facts.plain(v)) for k2, v in facts.flatten(value).items()]) if value \
            else para(facts.NOT_RECORDED if key not in m else "none", "missing")
        out.append(details(what, body))
    return "".join(out)


def _ending(run: facts.Run) -> str:
    e = facts.ending(run)
    return ("<h3>How it ended</h3>" + f'<div class="banner{" alarm" if e["alarm"] else ""}">{esc(e["sentence"])}</div>'
            + facts_table(e["rows"]))


def _jobs(run: facts.Run, table_id: str) -> str:
    """A daemon session's jobs: what each was, how it ended, its segments, trips, twin lag."""
    jobs = facts.job_rows(run.data.meta)
    if not jobs:
        return ""
    head = [row([cell(h, "th", scope="col") for h in ("job", "status", "segments", "cut in", "trips",
                                                       "twin lag, largest (s)", "recording (s)", "ended")])]
    body = []
    for j in jobs:
        cut = j["cut"]
        cut_text = (f"{cut.get('segment')} ({cut.get('kind')} {facts.fmt(cut.get('setpoint_rad_s'), 'g')} rad/s)"
                    if isinstance(cut, dict) else "–")
        span = (f"{facts.fmt(j['from_s'], '.2f')} to {facts.fmt(j['to_s'], '.2f')}" if j["from_s"] is not None
                else "–")
        body.append(row([cell(j["what"]), cell(facts.plain(j["status"])), cell(facts.plain(j["segments"]), class_="num"),
                         cell(cut_text), cell("; ".join(j["trips"]) or "none"),
                         cell(facts.fmt(j["twin_lag_max_s"], ".3g"), class_="num"), cell(span),
                         cell(facts.plain(j["ended"]))], class_="job", data_job=facts.plain(j["job_no"])))
    return "<h3>Jobs</h3>" + table(head, body, id=table_id.replace("segments", "jobs"), class_="jobs")


def _segments(run: facts.Run, table_id: str) -> str:
    segs = facts.segments(run.data.meta)
    out = ["<h3>Segments</h3>"]
    if not segs and facts.is_session(run.data.meta):   # a daemon's: each job's, named JOB/PATH
        segs = facts.job_segments(run.data.meta)
        out.insert(0, _jobs(run, table_id))
    earlier, joined = facts.resumed_parts(run.data.meta)   # a resumed experiment: its parts joined
    if earlier or joined:
        segs = earlier + [dict(s, run="this run") for s in segs]
        out += [para(line, "note") for line in joined]
    if segs:
        out.append(segments_table(segs, table_id, run.units))
        out.append(para("From the tach (the speed at each edge): settle time is from the segment's start until "
                        "the speed stays within the settle band; mean and RMS error are over the part after "
                        "that (all of it when it never settles); overshoot is the peak past the setpoint, as a "
                        "fraction of it. True columns: the same of the simulated plant's own speed (--sim "
                        "only). Edges: tach edges in the segment.", "caption"))
        out.append(_shapes(segs))
    else:
        out.append(segments_table([], table_id))
        begun = run.data.windows
        daemon = facts.is_session(run.data.meta)
        why = "a daemon's session whose jobs kept no figures (an older rigd, or no job ended)" if daemon \
            else "the run did not finish"
        out.append(para(f"No segment statistics in run.json ({why})" + (
            "; the recording shows these segments: "
            + "; ".join(f"{w.label} at {w.t0:.2f} s" for w in begun) if begun else ""), "missing"))
    return "".join(out)


def _shapes(segs: list[dict]) -> str:
    """The shape segments' results (rigd.record.shape_results): asked against the twin and the
    cameras, the branch it ended on, the speed and the time to reach; nothing without one."""
    from rigd.record.shape_results import result_rows
    rows = result_rows(segs)
    if not rows:
        return ""
    head = [row([cell(h, "th", scope="col") for h in (
        "shape segment", "asked", "branch asked", "planned branch", "speed rad/s", "twin m", "twin error",
        "measured m", "measured error", "ended on", "reached after s", "control")])]
    body = []
    for r in rows:
        key = "verticality_m" if r["track_quantity"] == "verticality" else "tip_radius_m"
        values = [(r["segment"], "segment"), (r["asked"], "asked"), (r["branch_asked"], "branch_asked"),
                  (r["planned_branch"], "planned_branch"), (r["speed_rad_s"], "speed_rad_s"),
                  (r[f"twin_{key}"], f"twin_{key}"), (r["twin_error_frac"], "twin_error_frac"),
                  (r[f"measured_{key}"], f"measured_{key}"), (r["measured_error_frac"], "measured_error_frac"),
                  (r["ended_on_branch"], "ended_on_branch"), (r["reached_s"], "reached_s"), (r["control"], "control")]
        cells = []
        for v, k in values:
            spec = "+.2%" if k.endswith("_frac") else ".1f" if k == "reached_s" else ".4f"
            text = facts.fmt(v, spec) if _num(v) else \
                facts.plain(v if v is not None else "–")
            cells.append(cell(text, class_=f"{k} num" if _num(v) else k, data_value=json.dumps(v)))
        body.append(row(cells, class_="shape"))
    return ("<h4>Shape segments</h4>" + table(head, body, class_="shapes")
            + para("Asked against achieved: the twin's shape is its mean over the hold's settled part; the "
                   "measured one the cameras' fit of the same hold; the branch ended on is the steady whirl at "
                   "that speed whose tip radius is nearest the twin's; reached: when the twin last came within "
                   "the tolerance and stayed, from the shape segment's start.", "caption"))


def run_section(run: facts.Run, k: int, table_id: str, pictures: dict[str, Picture],
                telemetry: dict | None) -> str:
    d = run.data
    out = [f'<section class="run" id="run-{k}"><h2>Run {k}: {esc(d.name)}</h2>',
           para(f"{d.path} — {d.target}", "note"), _what_ran(run, k), _ending(run), _segments(run, table_id),
           figure_block(pictures["speed"], RUN_TITLES["speed"])]
    out.append("<h3>Tach quality</h3>")
    out.append(table([row([cell(h, "th", scope="col") for h in ("what", "value", "from")])],
                     [row([cell(a), cell(b), cell(c)]) for a, b, c in facts.tach_quality(run, telemetry)],
                     id=f"tach-{k}", class_="tach"))
    out.append("<h3>Link</h3>")
    link = facts.link_stats(run)
    if telemetry:
        link.append(("bad_frames (MCU)", "frames the rig refused, its count since its last boot (link.tlog)",
                     str(telemetry["bad_frames"])))
    if link:
        out.append(table([row([cell(h, "th", scope="col") for h in ("statistic", "what", "last value")])],
                         [row([cell(a), cell(b), cell(c)]) for a, b, c in link], id=f"link-{k}", class_="link"))
    else:
        out.append(para("link statistics: " + facts.NOT_RECORDED, "missing"))
    out.append("<h3>Twin: lag and restarts</h3>")
    note, twin_rows = facts.twin_health(d.meta)
    out.append(para(note, "missing") if note else facts_table(twin_rows, id=f"twin-{k}"))
    out.append(figure_block(pictures["gallery"], RUN_TITLES["gallery"]))
    out.append("<h3>The tether: the last hold segment's settled half</h3>")
    for name in ("superposition", "tip-path", "curves"):
        out.append(figure_block(pictures[name], RUN_TITLES[name]))
    out.append("</section>")
    return "".join(out)


def _label(k: int, run: facts.Run) -> str:
    return f"run {k}: {run.data.path.name}"


def comparison_section(runs: list[facts.Run], overlay: Picture) -> str:
    cmp = facts.comparison([facts.segments(r.data.meta) for r in runs])
    out = ['<section id="compare"><h2>Comparison</h2>',
           table([row([cell(h, "th", scope="col") for h in ("run", "name", "target", "status", "folder")])],
                 [row([cell(k), cell(r.data.name), cell(r.data.target), cell(facts.shown_status(r)),
                       cell(str(r.data.path))]) for k, r in enumerate(runs, 1)], class_="runs"),
           figure_block(overlay, "Speed, error and duty, overlaid"), "<h3>Segments side by side</h3>",
           para(cmp["note"], "note" if cmp["same_schedule"] else "missing")]
    by_key = {c.key: c for c in facts.SEGMENT_COLUMNS}
    headers = [by_key[key] for key in facts.COMPARED]
    groups = '<colgroup><col></colgroup>' + "".join(
        f'<colgroup span="{len(headers)}" class="run" id="compare-run-{k}">'
        + '<col class="run">' + "<col>" * (len(headers) - 1) + "</colgroup>" for k in range(1, len(runs) + 1))
    head = [row([cell("#", "th", scope="col", rowspan=2)] +
                [cell(_label(k, r), "th", scope="colgroup", colspan=len(headers)) for k, r in enumerate(runs, 1)]),
            row([cell(c.header, "th", scope="col") for _ in runs for c in headers])]
    body = []
    for i, segs, ok in cmp["rows"]:
        cells = [cell(str(i + 1), class_="num")]
        for k, s in enumerate(segs, 1):
            for key in facts.COMPARED:
                v = None if s is None else s.get(key)
                text = "—" if s is None else by_key[key].show(v)
                cells.append(cell(text, class_=f"{key} num" if _num(v) else key, data_value=json.dumps(v),
                                  data_run=k))
        body.append(row(cells, class_="segment" if ok else "segment mismatch"))
    out.append(table(head, body, groups, id="comparison"))
    diffs = facts.differences([r.data.meta for r in runs])
    out.append("<h3>What differs between the runs</h3>")
    if diffs:
        out.append(table([row([cell("setting", "th", scope="col")] +
                              [cell(_label(k, r), "th", scope="col") for k, r in enumerate(runs, 1)])],
                         [row([cell(key)] + [cell(v) for v in vals]) for key, vals in diffs], class_="differences"))
    else:
        out.append(para("Nothing in target, versions, settings, motor model or twin: the runs were set up alike.",
                        "note"))
    out.append("</section>")
    return "".join(out)


def report(runs: list[facts.Run], pictures: list[dict[str, Picture]], telemetry: list[dict | None],
           overlay: Picture | None, made: str) -> str:
    several = len(runs) > 1
    title = f"rigd report: {len(runs)} runs compared" if several else f"rigd report: {runs[0].data.name}"
    body = [f"<h1>{esc(title)}</h1>", para(made, "made")]
    if several:
        body.append(comparison_section(runs, overlay))
    for k, (run, pics, tel) in enumerate(zip(runs, pictures, telemetry), 1):
        body.append(run_section(run, k, f"segments-{k}" if several else "segments", pics, tel))
    return page(title, "\n".join(body))
