"""`rigd report RUN_DIR [RUN_DIR ...]` (issue 15, item 4): one self-contained HTML page that
tells someone who was not there what ran, how it ended and how well it held its speeds. The
page is read back as a user's browser would: its tables against run.json, its pictures
decoded, and (where Debian's Chromium and playwright-core are installed) opened offline in
a real browser. Two runs of the 5-link benchmark twin (fast) are made once, in parallel,
with the reports of them."""
import json
import os
import shutil
import subprocess
import sys
from base64 import b64decode
from html.parser import HTMLParser
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
PW = Path(os.environ.get("PLAYWRIGHT_CORE_DIR", ROOT / ".ci" / "node" / "node_modules" / "playwright-core"))
HAVE_BROWSER = shutil.which("node") and Path("/usr/bin/chromium").exists() and PW.exists()
SCHEDULE = ('name = "report"\n'
            '[[segment]]\nkind = "ramp"\nto_rad_s = 5.0\nduration_s = 3\n'
            '[[segment]]\nkind = "hold"\nspeed_rad_s = 5.0\nduration_s = 8\n'
            '[[segment]]\nkind = "ramp"\nto_rad_s = 8.7\nduration_s = 3\n'
            '[[segment]]\nkind = "hold"\nspeed_rad_s = 8.7\nduration_s = 8\n')


def rigd(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rigd.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "RIGD_PROGRESS": "1"})


def finish(*procs, timeout=300) -> list[tuple[int, str, str]]:
    outs = [p.communicate(timeout=timeout) for p in procs]
    return [(p.returncode, *o) for p, o in zip(procs, outs)]


class Page(HTMLParser):
    """What a test reads of the page: tables by id (rows with their class, cells with class,
    data-value and text), the facts tables' name -> value, images, and the text."""

    def __init__(self, text: str):
        super().__init__()
        self.tables, self.facts, self.images, self.words = {}, {}, [], []
        self._table = self._row = self._cell = None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self._table = {"class": a.get("class", ""), "rows": [], "colgroups": [], "head": []}
            self.tables[a.get("id") or f"#{len(self.tables)}"] = self._table
        elif tag == "colgroup" and self._table is not None:
            self._table["colgroups"].append(a.get("class"))
        elif tag == "tr" and self._table is not None:
            self._row = {"class": a.get("class", ""), "cells": []}
            self._table["rows"].append(self._row)
        elif tag in ("td", "th") and self._row is not None:
            self._cell = {"tag": tag, "class": a.get("class", ""), "value": a.get("data-value"), "text": "",
                          "colspan": a.get("colspan")}
            self._row["cells"].append(self._cell)
        elif tag == "img":
            self.images.append(a)

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self._cell = None
        elif tag == "tr":
            r, self._row = self._row, None
            if r and self._table and "facts" in self._table["class"] and len(r["cells"]) == 2:
                self.facts.setdefault(r["cells"][0]["text"], r["cells"][1]["text"])
        elif tag == "table":
            self._table = None

    def handle_data(self, data):
        self.words.append(data)
        if self._cell is not None:
            self._cell["text"] += data

    @property
    def text(self) -> str:
        return " ".join(self.words)

    def segment_rows(self, table_id: str) -> list[dict]:
        return [r for r in self.tables[table_id]["rows"] if "segment" in r["class"].split()]


def cell(row: dict, key: str) -> dict:
    return next(c for c in row["cells"] if key in c["class"].split())


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Two runs of one schedule (the second with another kp), and reports: of the first, of
    both (no branch), and of a copy of the first that was killed in mid-write."""
    d = tmp_path_factory.mktemp("report")
    (d / "s.toml").write_text(SCHEDULE)
    base = ("run", d / "s.toml", "--sim", "--twin-preset", "russell-anderson-1977", "--runs-dir")
    for rc, out, err in finish(rigd(*base, d / "a"), rigd(*base, d / "b", "--set", "control.kp=0.02")):
        assert rc == 0, err
    run_a, run_b = next((d / "a").iterdir()), next((d / "b").iterdir())
    killed = d / "killed"                    # its process died: run.json never rewritten, .rrd cut short
    killed.mkdir()
    meta = json.loads((run_a / "run.json").read_text())
    dead = {k: v for k, v in meta.items()
            if k not in ("segments", "ended", "end_wall", "exit_code") and not k.startswith("twin_")}
    dead.update(status="interrupted", ended="the process stopped without closing the run (killed?)")
    (killed / "run.json").write_text(json.dumps(dead))
    (killed / "run.rrd").write_bytes((run_a / "run.rrd").read_bytes()[:300_000])
    one, two, cut = d / "one.html", d / "two.html", d / "killed.html"
    results = finish(rigd("report", run_a, "-o", one), rigd("report", run_a, run_b, "-o", two, "--no-branch"),
                     rigd("report", killed, "-o", cut, "--no-branch"))
    for rc, out, err in results:
        assert rc == 0, err
    return {"dir": d, "a": run_a, "b": run_b, "meta": meta, "meta_b": json.loads((run_b / "run.json").read_text()),
            "one": one, "two": two, "killed": cut, "stderr": [r[2] for r in results]}


def test_the_report_says_what_ran_and_how_it_ended(made):
    meta, page = made["meta"], Page(made["one"].read_text())
    assert page.facts["target"] == meta["target"] == "sim (virtual rig)"
    assert page.facts["software version"] == meta["software_version"]
    assert page.facts["firmware version"] == meta["firmware_version"]
    assert page.facts["status"] == "completed" and page.facts["exit code"] == "0"
    assert "The run completed its schedule." in page.text
    # the schedule as a table of its segments; the settings there to unfold
    assert [r["cells"][1]["text"] for r in page.tables["schedule-1"]["rows"][1:]] == ["ramp", "hold", "ramp", "hold"]
    assert page.facts["control.kp"] == "0.04" and page.facts["tether.links"] == "5"
    # the twin's health, and the link's last statistics
    assert page.facts["twin restarts (after a failure)"] == str(meta["twin_resets"])
    link = {r["cells"][0]["text"]: r["cells"][2]["text"] for r in page.tables["link-1"]["rows"][1:]}
    assert float(link["frames"].split()[0]) > 2000 and link["seq_gaps"].startswith("0 ")
    tach = {r["cells"][0]["text"]: r["cells"][1]["text"] for r in page.tables["tach-1"]["rows"][1:]}
    assert tach["tach edges used, all segments"] == str(sum(s["edges"] for s in meta["segments"]))
    rejected = next(v for k, v in tach.items() if k.startswith("periods rejected by the estimator"))
    assert rejected == str(meta["rejected_edges"])


def test_one_segment_row_per_segment_with_run_json_figures(made):
    segs = [s for s in made["meta"]["segments"] if "kind" in s]
    rows = Page(made["one"].read_text()).segment_rows("segments")
    assert len(rows) == len(segs) == 4
    for row, seg in zip(rows, segs):
        assert cell(row, "kind")["text"] == seg["kind"]
        for key, shown in (("mean_rad_s", "{:.4f}"), ("rms_error_rad_s", "{:.3g}")):
            c = cell(row, key)
            assert json.loads(c["value"]) == seg[key]                   # exactly run.json's
            assert c["text"] == ("–" if seg[key] is None else shown.format(seg[key]))
        assert json.loads(cell(row, "true_mean_rad_s")["value"]) == seg["true_mean_rad_s"]
        assert cell(row, "edges")["text"] == str(seg["edges"])


def _decoded(src: str) -> np.ndarray:
    prefix = "data:image/png;base64,"
    assert src.startswith(prefix), src[:40]                            # embedded: no file, no network
    im = Image.open(BytesIO(b64decode(src[len(prefix):])))
    assert im.format == "PNG"
    return np.asarray(im.convert("RGB"))


@pytest.mark.parametrize("which, count", [("one", 5), ("two", 11)])
def test_every_picture_is_an_embedded_png_with_something_drawn(made, which, count):
    page = Page(made[which].read_text())
    assert len(page.images) == count           # speed, gallery, superposition, tip path, curves per run (+ overlay)
    for img in page.images:
        px = _decoded(img["src"])
        assert (px != px[0, 0]).any() and (px < 200).any(), img["alt"]     # not one flat colour
    # the long work showed its progress, one step a picture
    assert f"{count}/{count}" in made["stderr"][0 if which == "one" else 1]


def test_two_runs_are_compared_segment_by_segment(made):
    page = Page(made["two"].read_text())
    assert "speed, error and duty of the runs, overlaid" in [i["alt"] for i in page.images]
    cmp = page.tables["comparison"]
    assert cmp["colgroups"].count("run") == 2                           # a column group per run
    groups = [c["text"] for c in cmp["rows"][0]["cells"] if c["colspan"]]
    assert groups == [f"run 1: {made['a'].name}", f"run 2: {made['b'].name}"]
    rows = page.segment_rows("comparison")
    assert len(rows) == 4 and not any("mismatch" in r["class"] for r in rows)
    for row, sa, sb in zip(rows, made["meta"]["segments"], made["meta_b"]["segments"]):
        means = [json.loads(c["value"]) for c in row["cells"] if "mean_rad_s" in c["class"].split()]
        assert means == [sa["mean_rad_s"], sb["mean_rad_s"]]
    assert "The runs ran the same 4 segments" in page.text
    # what differed between them is named
    diffs = [r["cells"] for t in page.tables.values() if t["class"] == "differences" for r in t["rows"][1:]]
    assert [[c["text"] for c in r] for r in diffs] == [["config.control.kp", "0.04", "0.02"]]
    # and each run still has its own full section
    assert len(page.segment_rows("segments-1")) == len(page.segment_rows("segments-2")) == 4


def test_runs_with_different_schedules_are_compared_by_index_and_say_so():
    from rigd.report.facts import comparison
    hold = {"kind": "hold", "setpoint_rad_s": 5.0, "mean_rad_s": 5.0}
    a = [{"kind": "ramp", "setpoint_rad_s": 5.0}, hold, {"kind": "hold", "setpoint_rad_s": 8.7}]
    b = [{"kind": "ramp", "setpoint_rad_s": 5.0}, dict(hold, mean_rad_s=4.9)]
    cmp = comparison([a, b])
    assert [ok for _, _, ok in cmp["rows"]] == [True, True, False]      # row 3: only the first run has one
    assert cmp["rows"][2][1][1] is None and not cmp["same_schedule"]
    assert "differ (3, 2 segments; rows 3" in cmp["note"] and "by index" in cmp["note"]


def test_a_killed_run_still_gets_a_report_saying_so(made):
    page = Page(made["killed"].read_text())
    assert page.facts["status"] == "interrupted"
    # its .rrd was cut mid-chunk: read up to its last complete chunk (issue 21), and shown
    assert "The run did not finish" in page.text and "what the recording holds up to then is shown" in page.text
    assert page.facts["recording"].endswith("s of data"), page.facts["recording"]
    assert page.segment_rows("segments") == []
    assert [i["alt"] for i in page.images] == ["speed against setpoint, and duty"]   # what it holds
    assert "not drawn" in page.text                      # no hold finished: no tip path, no curves


def test_bad_input_is_one_line_naming_the_path(made, tmp_path, capsys):
    """Exit 2 and one line naming the path and why, before any work; no page is left behind.
    One case as the user's process (a real stderr), the rest in this one (fast: no imports)."""
    from rigd.cli import main
    out = tmp_path / "r.html"
    (rc, _, err), = finish(rigd("report", tmp_path / "nope", "-o", out), timeout=120)
    assert rc == 2 and err.strip().splitlines() == [f"rigd: error: {tmp_path / 'nope'}: no such run folder"], err
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [((empty, "-o", out), empty, "not a run folder (needs run.json and run.rrd)"),
             ((made["a"], "-o", tmp_path / "no-dir" / "r.html"), tmp_path / "no-dir", "does not exist"),
             ((made["a"], "-o", tmp_path), tmp_path, "is a folder")]
    for args, path, why in cases:
        assert main(["report", *map(str, args)]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0] and why in lines[0], lines
    assert not out.exists()


@pytest.mark.skipif(not HAVE_BROWSER and not os.environ.get("CI"),
                    reason="needs Debian's chromium and playwright-core (see .ci/run)")
def test_the_page_opens_offline_in_a_browser(made):
    """Chromium loads the page from file:, fetches nothing else, decodes every picture; the
    full-page screenshot is kept as a CI artifact."""
    shots = Path(os.environ.get("RIGD_ARTIFACTS") or ROOT / ".ci" / "artifacts")
    shots.mkdir(parents=True, exist_ok=True)
    shot = shots / "report.png"
    r = subprocess.run(["node", str(ROOT / "tests" / "browser" / "report_check.mjs"), made["one"].as_uri(), str(shot)],
                       capture_output=True, text=True, timeout=180, env={**os.environ, "PLAYWRIGHT_CORE_DIR": str(PW)})
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["failed"] == [] and got["network"] == [] and got["errors"] == [], got
    assert len(got["images"]) == 5 and all(i["complete"] and i["naturalWidth"] > 0 for i in got["images"]), got
    assert got["rows"] == 4
    assert Image.open(shot).size[1] > 2000                               # the whole page, not one screen
