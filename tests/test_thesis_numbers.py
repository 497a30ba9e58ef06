"""The thesis's numbers everywhere (issue 23, item 4): every hold in run.json carries the
twin's tip radius and verticality (as `export --segments` names them, worked out once, so
the two agree), the final table and the report's segment table show them in --units (cm by
default), the report and `rigd plot gallery` draw the twin's shape at each hold, and the tip
path is drawn as the tip moves (samples as dots on the fitted orbit, with the samples' real
radial spread). On a short run of `rigd run --sim --speedup max` (two 3 s holds, the default
twin); pictures are checked from their artists' data."""
import csv
import json
import os
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

SCHEDULE = """name = "thesis-short"
[[segment]]
kind = "hold"
speed_rad_s = 12
duration_s = 3
[[segment]]
kind = "hold"
speed_rad_s = 18
duration_s = 3
"""
FIGURES = ("twin_tip_radius_m", "twin_verticality_m")


def rigd(*args, env=None, timeout=180):
    return subprocess.run([sys.executable, "-m", "rigd.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "RIGD_PROGRESS": "0", **(env or {})})


def ok(r):
    assert r.returncode == 0, (r.returncode, r.stdout, r.stderr)
    return r


def one_line_error(r, needle: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(run folder, runs root, the run's stdout: the final table)."""
    d = tmp_path_factory.mktemp("thesis")
    (d / "s.toml").write_text(SCHEDULE)
    r = ok(rigd("run", d / "s.toml", "--sim", "--speedup", "max", "--runs-dir", d / "runs"))
    (folder,) = (d / "runs").iterdir()
    return folder, d / "runs", r.stdout


def holds(folder: Path) -> list[dict]:
    return [s for s in json.loads((folder / "run.json").read_text())["segments"] if s["kind"] == "hold"]


class Drawn:
    """What rigd.plots.style.save was handed: each axes' lines (gid, x, y, linestyle, marker),
    filled polygons (gid, vertices), texts and title, read from the artists before saving."""

    def __init__(self, monkeypatch):
        import rigd.plots.figures as figures
        import rigd.plots.style as style
        self.figs = []
        real = style.save

        def save(fig, path):
            axes = []
            for ax in fig.axes:
                if not ax.get_visible():
                    continue
                axes.append({"title": ax.get_title(),
                             "lines": [{"gid": ln.get_gid(), "x": np.asarray(ln.get_xdata(), float),
                                        "y": np.asarray(ln.get_ydata(), float), "ls": ln.get_linestyle(),
                                        "marker": ln.get_marker(), "label": ln.get_label()} for ln in ax.lines],
                             "fills": [{"gid": p.get_gid(), "xy": np.asarray(p.get_xy(), float),
                                        "label": p.get_label()} for p in ax.patches],
                             "texts": [t.get_text() for t in ax.texts],
                             "legend": [t.get_text() for t in (ax.get_legend().get_texts() if ax.get_legend() else [])],
                             "xlabel": ax.get_xlabel()})
            self.figs.append(axes)
            return real(fig, path)
        monkeypatch.setattr(style, "save", save)
        monkeypatch.setattr(figures, "save", save)


def cli(capsys, *args):
    from rigd.cli import main
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    assert code == 0, (code, out, err)
    return out


# ------------------------------------------------------------------ run.json, export
def test_every_hold_in_run_json_carries_the_twins_figures_as_export_segments_has_them(run):
    folder, _, _ = run
    from rigd.plots.curves import recorded_mean, settled
    from rigd.plots.run_data import RunData
    hs = holds(folder)
    assert len(hs) == 2
    for h in hs:
        assert all(isinstance(h[k], float) for k in FIGURES), h
        assert 0.2 < h["twin_tip_radius_m"] < 0.7 and 0.1 < h["twin_verticality_m"] < 1.5, h
        assert "measured_tip_radius_m" not in h          # no cameras: nothing measured
    rows = list(csv.DictReader(ok(rigd("export", folder, "--segments", "-")).stdout.splitlines()))
    for r, h in zip(rows, hs):
        for k in FIGURES:
            assert float(r[k]) == pytest.approx(h[k], rel=1e-8)        # the CSV's 9 digits, SI
    # the same definition as from the recording (the settled half's mean of /twin/*): one
    # computation, so the figure worked out as the hold ended is the one read back (1e-16 here)
    data = RunData.load(folder)
    for w, h in zip(data.holds(), hs):
        a, b = settled(w)
        for k in FIGURES:
            assert recorded_mean(data, "/twin/" + k[len("twin_"):], a, b) == pytest.approx(h[k], abs=1e-9)


def test_camera_hold_gives_a_hold_the_twins_figures_of_the_hold_that_just_ended():
    """What a daemon job's segment stats get (RecordedRun.camera_hold, called as each of its
    segments ends): the HoldCurves point of that hold, and nothing of an earlier one."""
    from rigd.record.hold_curves import HoldCurves
    from rigd.service.recorded import RecordedRun
    rec = RecordedRun.__new__(RecordedRun)          # no run folder needed for this part
    rec.curves, rec.cameras, rec.rotating = HoldCurves(), None, False
    rec.curves.on_event(0.0, "segment 1 (hold)")
    for k in range(101):
        rec.curves.add(k * 0.04, 12.0, 0.30 + 0.001 * k, 0.50)
    rec.curves.on_event(4.0, "segment 1 done at 12 rad/s")
    stats = {"kind": "hold", "segment": "1", "duration_s": 4.0}
    rec.camera_hold(stats, 4.0)
    assert stats["twin_tip_radius_m"] == pytest.approx(0.30 + 0.001 * 75)      # samples 50..100
    assert stats["twin_verticality_m"] == pytest.approx(0.50)
    again = {"kind": "hold", "segment": "1", "duration_s": 4.0}     # a later hold with no twin samples
    rec.camera_hold(again, 8.0)
    assert again["twin_tip_radius_m"] is None and again["twin_verticality_m"] is None


def test_a_hold_the_cameras_measured_carries_the_measured_figures_from_their_fit():
    from rigd.record.hold_curves import HoldCurves
    from rigd.service.recorded import RecordedRun, _measured_figures

    class Cameras:                      # what CameraRun.hold_result gives: a fit, or one still running
        def __init__(self, result):
            self.result = result

        def hold_result(self, t0, t1):
            return self.result
    rec = RecordedRun.__new__(RecordedRun)
    rec.curves, rec.rotating, rec._pending_holds = HoldCurves(), False, []
    rec.cameras = Cameras({"measured": True, "tip_radius_m": 0.41, "verticality_m": 0.52})
    stats = {"kind": "hold", "segment": "1", "duration_s": 4.0}
    rec.camera_hold(stats, 4.0)
    assert (stats["measured_tip_radius_m"], stats["measured_verticality_m"]) == (0.41, 0.52)
    rec.cameras = Cameras({"pending": True})        # real time: the fit lands later
    late = {"kind": "hold", "segment": "2", "duration_s": 4.0}
    rec.camera_hold(late, 8.0)
    assert "measured_tip_radius_m" not in late and rec._pending_holds == [late]
    late["camera"].update(measured=False, tip_radius_m=0.3, verticality_m=0.2)
    del late["camera"]["pending"]
    assert _measured_figures(late) and late["measured_tip_radius_m"] is None     # a fit it refused


# ------------------------------------------------------------------ tables
def table_rows(text: str) -> tuple[str, list[list[str]]]:
    lines = [ln for ln in text.splitlines() if ln.strip()]
    return lines[0], [ln.split() for ln in lines[1:] if re.match(r"^\s+\d+ ", ln)]


def test_the_final_table_shows_tip_radius_and_verticality_in_cm_and_in_units_asked(run, tmp_path):
    folder, _, out = run
    head, rows = table_rows(out)
    assert "tip radius cm" in head and "verticality cm" in head, head
    for r, h in zip(rows, holds(folder)):
        assert r[-2:] == [f"{h['twin_tip_radius_m'] * 100:.2f}", f"{h['twin_verticality_m'] * 100:.2f}"], (r, h)
    # RIGD_UNITS sets the table's units (rigd run has no --units of its own)
    (tmp_path / "s.toml").write_text(SCHEDULE.replace("duration_s = 3", "duration_s = 1"))
    r = ok(rigd("run", tmp_path / "s.toml", "--sim", "--speedup", "max", "--runs-dir", tmp_path / "runs",
                env={"RIGD_UNITS": "in,rpm"}))
    head, rows = table_rows(r.stdout)
    assert "setpoint rpm" in head and "tip radius in" in head and "verticality in" in head, head
    assert rows[0][3] == f"{12 * 60 / (2 * np.pi):.2f}" and rows[1][3] == f"{18 * 60 / (2 * np.pi):.2f}"
    assert all(0.2 / 0.0254 < float(row[-2]) < 0.7 / 0.0254 for row in rows), rows


class Cells(HTMLParser):
    """The report's segment table: each row's cells as (class, text, data-value)."""

    def __init__(self, table_id):
        super().__init__()
        self.id, self.inside, self.rows, self.cell, self.imgs = table_id, False, [], None, []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.get("alt"))
        if tag == "table" and a.get("id") == self.id:
            self.inside = True
        elif self.inside and tag == "tr" and "segment" in (a.get("class") or "").split():
            self.rows.append({})
        elif self.inside and tag == "td" and self.rows:
            self.cell = [(a.get("class") or "").split()[0], "", a.get("data-value")]

    def handle_data(self, data):
        if self.cell is not None:
            self.cell[1] += data

    def handle_endtag(self, tag):
        if tag == "td" and self.cell is not None:
            self.rows[-1][self.cell[0]] = (self.cell[1], self.cell[2])
            self.cell = None
        elif tag == "table":
            self.inside = False


def report_table(folder, tmp_path, *extra):
    out = tmp_path / "r.html"
    ok(rigd("report", folder, "-o", out, "--no-branch", *extra))
    p = Cells("segments")
    p.feed(out.read_text())
    return p


def test_the_reports_segment_table_shows_them_and_the_report_has_the_gallery(run, tmp_path):
    folder, _, _ = run
    p = report_table(folder, tmp_path)
    assert len(p.rows) == 2
    for row, h in zip(p.rows, holds(folder)):
        for k in FIGURES:
            text, value = row[k]
            assert json.loads(value) == h[k]                       # run.json's own figure
            assert text == f"{h[k] * 100:.2f}"                     # shown in cm
    assert "the twin's shape at each hold" in p.imgs               # the gallery, drawn
    p = report_table(folder, tmp_path, "--units", "in,rpm")
    h = holds(folder)[1]
    assert p.rows[1]["twin_tip_radius_m"][0] == f"{h['twin_tip_radius_m'] / 0.0254:.2f}"
    assert p.rows[1]["setpoint_rad_s"][0] == f"{18 * 60 / (2 * np.pi):.2f}"


# ------------------------------------------------------------------ gallery
def test_plot_gallery_draws_each_holds_shape_with_its_speed_and_figures(run, tmp_path, capsys, monkeypatch):
    folder, root, _ = run
    from rigd.plots.curves import settled
    from rigd.plots.run_data import TWIN_SHAPE, RunData
    from rigd.plots.shapes import in_window
    drawn = Drawn(monkeypatch)
    out = tmp_path / "g.png"
    data = json.loads(cli(capsys, "plot", "gallery", folder.name, "--runs-dir", root, "-o", out, "--json"))
    assert out.stat().st_size > 10_000 and len(data["holds"]) == 2
    (axes,) = drawn.figs
    assert len(axes) == 2                                          # one panel per hold
    run_data = RunData.load(folder)
    for ax, w, h in zip(axes, run_data.holds(), holds(folder)):
        a, b = settled(w)
        last = in_window(*run_data.shapes(TWIN_SHAPE), a, b)[1][-1]        # the hold's last shape
        shape = next(ln for ln in ax["lines"] if ln["gid"] == "shape")
        assert shape["x"] == pytest.approx(100 * np.hypot(last[1:, 0], last[1:, 1]), abs=1e-9)
        assert shape["y"] == pytest.approx(100 * last[1:, 2], abs=1e-9)
        assert f"{h['setpoint_rad_s']:.2f} rad/s" in ax["title"]
        (text,) = ax["texts"]
        assert f"tip radius {h['twin_tip_radius_m'] * 100:.2f} cm" in text
        assert f"verticality {h['twin_verticality_m'] * 100:.2f} cm" in text
        assert ax["xlabel"] == "from the axis (cm)"


# ------------------------------------------------------------------ tip path
def test_the_tip_path_is_dots_on_the_fitted_orbit_with_the_samples_real_spread(run, tmp_path, capsys, monkeypatch):
    folder, _, _ = run
    drawn = Drawn(monkeypatch)
    out = cli(capsys, "plot", "tip-path", folder, "--speed", "18", "-o", tmp_path / "t.png")
    (axes,) = drawn.figs
    top = axes[0]
    samples = next(ln for ln in top["lines"] if ln["gid"] == "samples")
    assert samples["ls"] == "None" and samples["marker"] == "."           # dots, no chords
    xy = np.column_stack([samples["x"], samples["y"]])                     # cm
    assert len(xy) >= 30                                                   # 1.5 s at 25 Hz
    # no line through the samples: nothing drawn with a line style passes through them
    for ln in top["lines"]:
        if ln["ls"] not in ("None", " ", "") and len(ln["x"]) == len(xy):
            assert not np.allclose(np.column_stack([ln["x"], ln["y"]]), xy)
    # the orbit is a circle: the fit's, checked against the samples (least squares: no better
    # centre nearby)
    orbit = next(ln for ln in top["lines"] if ln["gid"] == "orbit")
    oxy = np.column_stack([orbit["x"], orbit["y"]])
    centre = oxy[:-1].mean(axis=0)                     # a closed circle: its last point is its first
    radius = np.hypot(*(oxy - centre).T)
    assert radius.std() < 1e-9 * radius.mean()

    def cost(c):
        d = np.hypot(*(xy - c).T)
        return np.sum((d ** 2 - (d ** 2).mean()) ** 2)
    for dc in ((0.05, 0), (-0.05, 0), (0, 0.05), (0, -0.05)):
        assert cost(centre) <= cost(centre + np.array(dc))
    # the spread printed and shaded is the samples' real radial scatter about the orbit
    d = np.hypot(*(xy - centre).T)
    spread = d.max() - d.min()
    m = re.search(r"orbit radius ([\d.]+) cm about \(([-\d.]+), ([-\d.]+)\) cm, spread ([\d.]+) cm", out)
    assert m, out
    assert float(m.group(4)) == pytest.approx(spread, abs=0.006)                     # printed to 0.01 cm
    assert float(m.group(1)) == pytest.approx(radius.mean(), abs=0.006)
    band = next(f for f in top["fills"] if f["gid"] == "spread")
    rb = np.hypot(*(band["xy"] - centre).T)
    assert rb.max() - rb.min() == pytest.approx(spread, abs=1e-6)
    assert any(f"spread {spread:.2f} cm" in t for t in top["legend"])


# ------------------------------------------------------------------ units
def test_units_bad_input_is_one_line_naming_the_option(run):
    folder, _, _ = run
    one_line_error(rigd("plot", "curves", folder, "--units", "furlong", "--no-branch"), "--units furlong")
    one_line_error(rigd("report", folder, "--units", "cm,m"), "--units cm,m: two lengths")
    one_line_error(rigd("plot", "gallery", folder, "--units", "rpm,rad/s"), "two speeds")
