"""Runs by name (issue 23, item 5), from the outside: every command that takes a run folder
also takes its name as `rigd runs` prints it, a unique prefix, or `latest`, under --runs-dir
(default: where runs are recorded); `rigd runs` filters by name and target and shows the
experiment's time beside the wall time. Through rigd.cli.main (in this process; a subprocess
where the environment matters), on real run folders from `rigd run --sim --speedup max`."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HOLD = 'name = "{name}"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 6\nduration_s = {d}\n'


def rigd(*args, timeout=120, env=None, check=None, cwd=None):
    r = subprocess.run([sys.executable, "-m", "rigd.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, env=env, cwd=cwd)
    if check is not None:
        assert r.returncode == check, (r.returncode, r.stdout, r.stderr)
    return r


def one_line_error(r, needle: str, code: int = 2) -> str:
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr      # one line, never a traceback
    assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two run folders under one root: alpha (2 s hold, no twin), then beta (3 s hold, the
    default twin, for the tip-path picture). Returns (root, alpha's folder, beta's folder)."""
    d = tmp_path_factory.mktemp("named")
    root = d / "runs"
    for name, secs, twin in (("alpha", 2, ["--twin-preset", "none"]), ("beta", 3, [])):
        sched = d / f"{name}.toml"
        sched.write_text(HOLD.format(name=name, d=secs))
        rigd("run", sched, "--sim", "--speedup", "max", "--runs-dir", root, *twin, check=0)
    alpha, beta = sorted(root.iterdir())
    assert alpha.name.endswith("-alpha") and beta.name.endswith("-beta")
    return root, alpha, beta


def cli(capsys, *args) -> tuple[int, str, str]:
    """rigd.cli.main in this process (what the console script runs): code, stdout, stderr."""
    from rigd.cli import main
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def cli_ok(capsys, *args) -> str:
    code, out, err = cli(capsys, *args)
    assert code == 0, (code, out, err)
    return out


def cli_error(capsys, needle: str, *args) -> str:
    code, out, err = cli(capsys, *args)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, (code, out, err)  # one line
    assert needle in lines[0], lines[0]
    return lines[0]


def _first_row(segments_csv: str) -> str:
    """The first data row of `export --segments -`."""
    return segments_csv.strip().splitlines()[1]


def test_export_takes_a_folder_name_a_unique_prefix_or_latest(runs, capsys, monkeypatch, tmp_path):
    root, alpha, beta = runs
    monkeypatch.chdir(tmp_path)                                 # no folder of those names here
    by_path = cli_ok(capsys, "export", alpha, "--segments", "-")                 # a path: as before
    by_name = cli_ok(capsys, "export", alpha.name, "--runs-dir", root, "--segments", "-")
    assert by_name == by_path and ",2," in _first_row(by_name)                   # alpha's 2 s hold
    prefix = alpha.name[:-len("pha")]                                            # ...-al: only alpha's
    assert cli_ok(capsys, "export", prefix, "--runs-dir", root, "--segments", "-") == by_path
    latest = cli_ok(capsys, "export", "latest", "--runs-dir", root, "--segments", "-")
    assert latest == cli_ok(capsys, "export", beta, "--segments", "-") and ",3," in _first_row(latest)


def test_plot_and_report_take_names_too(runs, capsys, monkeypatch, tmp_path):
    root, alpha, beta = runs
    monkeypatch.chdir(tmp_path)
    png = tmp_path / "tip.png"
    out = cli_ok(capsys, "plot", "tip-path", "latest", "--runs-dir", root, "-o", png)
    assert png.stat().st_size > 1000 and "shapes" in out                         # beta has the twin
    page = tmp_path / "both.html"
    out = cli_ok(capsys, "report", alpha.name[:-3], "latest", "--runs-dir", root, "-o", page, "--no-branch")
    assert "report of 2 runs" in out
    text = page.read_text()
    assert "alpha" in text and "beta" in text


def test_unknown_and_ambiguous_names_are_one_line(runs, capsys, monkeypatch, tmp_path):
    root, alpha, beta = runs
    monkeypatch.chdir(tmp_path)
    both = alpha.name[:2]                                                        # "20": every folder
    line = cli_error(capsys, f"run {both}: 2 run folders match", "export", both, "--runs-dir", root, "--csv", "-")
    assert alpha.name in line and beta.name in line and line.endswith("name one")
    for cmd in (["view"], ["export"], ["plot", "curves"], ["plot", "tip-path"], ["report"]):
        line = cli_error(capsys, f"run nosuchrun: no run folder of that name under {root}",
                         *cmd, "nosuchrun", "--runs-dir", root)
        assert "rigd runs lists them" in line
    cli_error(capsys, "run nosuch: no run folder", "report", "latest", "nosuch", "--runs-dir", root)
    cli_error(capsys, "runs/nosuch: no run.rrd", "view", "runs/nosuch", "--runs-dir", root)  # a path: as before
    empty = tmp_path / "empty"
    cli_error(capsys, f"--runs-dir {empty}: no such directory", "view", "latest", "--runs-dir", empty)
    empty.mkdir()
    cli_error(capsys, f"run latest: no run folders under {empty}", "view", "latest", "--runs-dir", empty)


def test_names_default_to_where_runs_are_recorded(runs, tmp_path):
    """No --runs-dir: the root `rigd run` records into and `rigd runs` lists ($XDG_DATA_HOME)."""
    root, alpha, beta = runs
    shutil.copytree(root, tmp_path / "data" / "rigd" / "runs")
    env = {**os.environ, "XDG_DATA_HOME": str(tmp_path / "data")}
    listed = json.loads(rigd("runs", "--json", env=env, check=0).stdout)
    assert [r["folder"] for r in listed["runs"]] == [alpha.name, beta.name]
    r = rigd("export", "latest", "--segments", "-", env=env, cwd=tmp_path, check=0)
    assert ",3," in _first_row(r.stdout)
    one_line_error(rigd("export", "zzz", "--csv", "-", env=env, cwd=tmp_path),
                   f"no run folder of that name under {tmp_path / 'data' / 'rigd' / 'runs'}")


def test_runs_shows_experiment_time_beside_wall_time(runs, capsys):
    root, alpha, beta = runs
    head, *rows = cli_ok(capsys, "runs", "--runs-dir", root).splitlines()
    assert head.split()[-2:] == ["DURATION", "EXPERIMENT"]
    assert rows[0].split()[-1] == "2s" and rows[1].split()[-1] == "3s"          # the holds' device time
    got = json.loads(cli_ok(capsys, "runs", "--runs-dir", root, "--json"))["runs"]
    assert [(x["folder"], x["experiment_s"]) for x in got] == [(alpha.name, 2.0), (beta.name, 3.0)]
    assert all(isinstance(x["duration_s"], float) for x in got)                 # the wall time, still


def test_runs_filters_by_name_and_target(runs, capsys):
    root, alpha, beta = runs

    def folders(*args):
        return [x["folder"] for x in json.loads(cli_ok(capsys, "runs", "--runs-dir", root, "--json", *args))["runs"]]
    assert folders("ALPHA") == [alpha.name]                       # the run's name, any case
    assert folders(beta.name[:-5]) == [beta.name]                 # a part of the folder's name
    assert folders("--target", "sim") == [alpha.name, beta.name]  # run.json: "sim (virtual rig)"
    assert folders("--target", "port") == [] and folders("beta", "--target", "virtual") == [beta.name]
    out = cli_ok(capsys, "runs", "alpha", "--runs-dir", root)
    assert alpha.name in out and beta.name not in out
    assert out.splitlines()[-1] == f"1 run matching 'alpha' in {root} (of 2)"
    out = cli_ok(capsys, "runs", "--target", "port", "--runs-dir", root)
    assert out.strip() == f"no runs with target 'port' in {root} (2 runs there in all)"
