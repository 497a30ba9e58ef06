"""Issue 23 item 7: answers in words. `twin branch` prints a table with its folds and
stability, ends at the speed asked (or says why not) and draws `--png`; `twin sweep` prints
words unless `--json`; `rigd view` without a display is one line pointing at `--web`; the
native viewer it starts listens on loopback only (checked on a real socket).

The twin's cases are the 5-link benchmark to 9 rad/s: both folds of its S-curve (7.13 and
6.82 rad/s) with the unstable middle between them, in about a second."""
import json
import os
import socket
import subprocess
import sys
import time

import psutil
import pytest

from rigd.cli import main

BRANCH = ["twin", "branch", "--preset", "russell-anderson-1977", "--omega", "0:9"]


def rigd(*argv, env=None, timeout=120):
    return subprocess.run([sys.executable, "-m", "rigd.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_branch_prints_a_table_with_its_folds_and_stability():
    r = rigd(*BRANCH)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.split()[:3] == ["omega", "rad/s", "tip"])
    rows = []
    for ln in lines[head + 1:]:
        words = ln.split()
        try:
            rows.append((float(words[0]), float(words[1]), float(words[2]), words[3], " ".join(words[4:])))
        except (ValueError, IndexError):
            break
    assert len(rows) >= 10 and rows[0][0] == 0.0 and rows[-1][0] == 9.0
    assert {row[3] for row in rows} == {"yes", "NO"}
    unstable = [row[0] for row in rows if row[3] == "NO"]
    assert all(6.81 < w < 7.14 for w in unstable)               # only the middle of the S
    assert [row[0] for row in rows if "upper fold" in row[4]] == [7.131]
    assert [row[0] for row in rows if "lower fold" in row[4]] == [6.820]
    text = r.stdout
    assert "upper fold (turning point) at 7.1307 rad/s, tip radius 0.4175 m: sweeping up past it the whirl " \
           "jumps to tip radius 0.19" in text
    assert "lower fold (turning point) at 6.8196 rad/s" in text and "sweeping down past it" in text
    assert "UNSTABLE 7.131 -> 6.8" in text


def test_branch_ends_at_the_speed_asked():
    """It stopped at the last point below the end (24.926 of 25 asked on the rig's line):
    the step that passed the end was cut off instead of landing on it."""
    r = rigd(*BRANCH, "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["points"][-1]["omega_rad_s"] == pytest.approx(9.0, abs=1e-9)
    assert r.stderr == ""
    words = rigd(*BRANCH)
    assert words.stdout.splitlines()[-1] == "traced to 9.000 rad/s, as asked"


def test_branch_says_why_it_stopped_short(monkeypatch, capsys):
    import rigd.twin.branch as branch
    monkeypatch.setattr(branch, "MAX_POINTS", 20)
    assert main(BRANCH) == 0
    last = capsys.readouterr().out.splitlines()[-1]
    assert last.startswith("the trace stopped at ") and \
        last.endswith("short of 9: 20 points is its limit (a larger --ds goes further)")


def test_branch_png_draws_tip_radius_unstable_dashed_and_folds_marked(tmp_path, monkeypatch, capsys):
    import rigd.plots.style as style
    figures = []
    real_save = style.save

    def keep(fig, path):
        figures.append([(ln.get_linestyle(), ln.get_marker(), list(ln.get_xdata()), list(ln.get_ydata()))
                        for ln in fig.axes[0].get_lines()])
        return real_save(fig, path)
    monkeypatch.setattr(style, "save", keep)
    png = tmp_path / "branch.png"
    assert main(BRANCH + ["--png", str(png), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (lines,) = figures
    solid = [ln for ln in lines if ln[0] == "-"]
    dashed = [ln for ln in lines if ln[0] == "--"]
    marks = [ln for ln in lines if ln[1] == "o"]
    # every point of the branch drawn (tip radius against speed), the unstable ones dashed
    drawn = {(x, y) for ln in solid + dashed for x, y in zip(ln[2], ln[3])}
    assert {(p["omega_rad_s"], p["tip_radius_m"]) for p in out["points"]} == drawn
    unstable = {(p["omega_rad_s"], p["tip_radius_m"]) for p in out["points"] if not p["stable"]}
    assert unstable and unstable <= {(x, y) for ln in dashed for x, y in zip(ln[2], ln[3])}
    assert all(all(6.81 < x < 7.14 for x in ln[2]) for ln in dashed)
    (mark,) = marks
    assert list(zip(mark[2], mark[3])) == [(f["omega_rad_s"], f["tip_radius_m"]) for f in out["folds"]]


def test_branch_png_to_a_bad_path_is_one_line_before_any_work(tmp_path):
    r = rigd(*BRANCH, "--png", str(tmp_path / "no" / "b.png"))
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [f"rigd: error: --png {tmp_path / 'no' / 'b.png'}: cannot write there: "
                                             f"{tmp_path / 'no'} does not exist"]


def test_sweep_prints_words_unless_json(capsys):
    argv = ["twin", "sweep", "--preset", "russell-anderson-1977", "--param", "joint.stiffness=0", "--omega", "0:8",
            "--workers", "1"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    with pytest.raises(ValueError):
        json.loads(text)
    lines = text.splitlines()
    assert lines[0] == "steady branch for each joint.stiffness, 0 to 8 rad/s (--json: every point)"
    assert lines[1].split() == ["joint.stiffness", "points", "to", "rad/s", "upper", "fold", "lower", "fold",
                                "unstable"]
    row = lines[3].split()
    assert row[0] == "0" and row[2:7] == ["8.000", "7.131", "0.4175", "6.820", "0.2752"]
    assert row[-1] == "rad/s" and row[-2].startswith("6.8") and row[-2].endswith("-7.131")
    assert main(argv + ["--json"]) == 0
    (result,) = json.loads(capsys.readouterr().out)
    assert result["value"] == 0.0 and result["points"][-1]["omega_rad_s"] == pytest.approx(8.0, abs=1e-9)


@pytest.fixture
def run_dir(tmp_path):
    import rerun as rr
    d = tmp_path / "run"
    d.mkdir()
    rec = rr.RecordingStream("rigd-test")
    rec.save(str(d / "run.rrd"))
    rec.log("/rig/speed_rad_s", rr.Scalars(1.0))
    rec.flush()
    rec.disconnect()
    return d


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(extra)
    return env


def test_view_without_a_display_is_one_line_pointing_at_web(run_dir):
    r = rigd("view", str(run_dir), env=_env(), timeout=60)
    assert r.returncode == 2 and r.stdout == ""
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("rigd: error: no display") and f"`rigd view {run_dir} --web`" in line


def test_native_viewer_listens_on_loopback_only(run_dir):
    """A display that accepts the viewer's connection and never answers keeps the viewer
    waiting, with the gRPC server it starts first (for SDKs to log into) bound: before, on
    0.0.0.0:9876."""
    xserver = socket.create_server(("127.0.0.1", 0))
    display = xserver.getsockname()[1] - 6000             # X over TCP: port 6000 + display
    assert display > 0
    proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "view", str(run_dir)],
                            env=_env(DISPLAY=f"127.0.0.1:{display}"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        xserver.settimeout(60)
        # rigd has become the viewer, server up; the connection kept open (dropped, the viewer
        # saw its display close and exited, sometimes before its server listened)
        xconn, _ = xserver.accept()
        viewer = psutil.Process(proc.pid)
        deadline = time.monotonic() + 30
        while not (listening := [c.laddr for c in viewer.net_connections("tcp") if c.status == psutil.CONN_LISTEN]):
            assert proc.poll() is None and time.monotonic() < deadline, "the viewer never listened"
            time.sleep(0.05)
        assert viewer.name() == "rerun"
        assert {a.ip for a in listening} == {"127.0.0.1"}, listening
        port = listening[0].port
        wide = [a.address for addrs in psutil.net_if_addrs().values() for a in addrs
                if a.family == socket.AF_INET and not a.address.startswith("127.")]
        for ip in wide:                                    # from this host's other addresses: refused
            with pytest.raises(ConnectionRefusedError):
                socket.create_connection((ip, port), timeout=5).close()
    finally:
        proc.kill()
        proc.communicate(timeout=30)
        if "xconn" in locals():
            xconn.close()
        xserver.close()
