"""Issue 24 item 2: the live setting unless told `--accurate` (`rigd twin ...`) or
`--twin-accurate` (`rigd run`, `rigd serve`): then the preset's [accurate] table, the fine
reference the live setting was judged against. A dataset's preset has none: a one-line
refusal. The run folder says which setting its twin ran, and a fit from it follows it."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from rigd.config import ConfigError
from rigd.twin.presets import load_twin_config

SCHEDULE = """name = "short"
[[segment]]
kind = "ramp"
to_rad_s = 12
duration_s = 0.5
[[segment]]
kind = "hold"
speed_rad_s = 12
duration_s = 0.5
"""


def rigd(*args, timeout=120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rigd.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def test_each_physical_preset_has_a_finer_accurate_setting():
    for name, links, step in (("spiderwire-58in", 116, 5e-4), ("russell-anderson-1977-physical", 40, 5e-4)):
        live, fine = load_twin_config(name), load_twin_config(name, accurate=True)
        assert (fine.tether.links, fine.physics.timestep) == (links, step)
        assert fine.tether.links > live.tether.links and fine.physics.timestep < live.physics.timestep
    # --set still has the last word
    assert load_twin_config("spiderwire-58in", overrides=["tether.links=58"], accurate=True).tether.links == 58


def test_a_datasets_preset_and_no_preset_are_refused_in_one_line():
    with pytest.raises(ConfigError, match="russell-anderson-1977 has no accurate setting"):
        load_twin_config("russell-anderson-1977", accurate=True)
    for args in (["--preset", "russell-anderson-1977"], []):
        p = rigd("twin", "config", *args, "--accurate")
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert "--accurate" in p.stderr and "Traceback" not in p.stderr


def test_twin_config_shows_the_accurate_setting():
    p = rigd("twin", "config", "--preset", "spiderwire-58in", "--accurate", "--json")
    assert p.returncode == 0, p.stderr
    cfg = json.loads(p.stdout)
    assert (cfg["tether"]["links"], cfg["physics"]["timestep"]) == (116, 5e-4)


def test_a_run_with_the_accurate_twin_says_so_and_a_fit_from_it_follows(tmp_path, monkeypatch):
    sched = tmp_path / "s.toml"
    sched.write_text(SCHEDULE)
    p = rigd("run", sched, "--sim", "--twin-accurate", "--runs-dir", tmp_path / "runs", "--json")
    assert p.returncode == 0, p.stderr
    (folder,) = (tmp_path / "runs").iterdir()
    meta = json.loads((folder / "run.json").read_text())
    assert meta["twin_accurate"] is True and meta["twin_preset"] == "spiderwire-58in"
    assert meta["twin"]["tether"]["links"] == 116 and meta["twin"]["physics"]["timestep"] == 5e-4
    # `rigd twin fit --data RUN` without --preset fits on the twin the run ran (the fit's own
    # work is tested elsewhere: here only the twin it is handed)
    from rigd.twin import cli
    handed = []
    monkeypatch.setattr("rigd.twin.fit.read_data", lambda path: None)
    monkeypatch.setattr("rigd.twin.fit.fit", lambda cfg, data, params: handed.append(cfg) or {})
    args = cli_args(cli, ["twin", "fit", "--data", str(folder), "--param", "drag.cd", "--json"])
    args.func(args)
    assert handed[0].tether.links == 116 and args.preset == "spiderwire-58in"


def cli_args(cli, argv):
    import argparse
    parser = argparse.ArgumentParser()
    cli.add_parser(parser.add_subparsers())
    return parser.parse_args(argv)


def test_the_accurate_twin_is_refused_where_it_cannot_apply(tmp_path):
    """In real time its process would be handed ever longer stretches to catch up until one
    took over its 2 s answer limit (a restart every few seconds); with no twin the flag would
    do nothing; a daemon runs its own twin. Each a one-line refusal naming the flag."""
    from rigd.control.model import MotorModel
    from sim.plant import MotorParams
    sched, model = tmp_path / "s.toml", tmp_path / "motor.toml"
    sched.write_text(SCHEDULE)
    model.write_text(MotorModel.from_plant_params(MotorParams()).to_toml())
    for extra, why in ((["--port", tmp_path / "no-rig", "--model", model], "cannot follow a rig in real time"),
                       (["--sim", "--twin-preset", "none"], "this run has no twin"),
                       (["--sim", "--no-record"], "this run has no twin"),
                       (["--sim", "--twin-preset", "russell-anderson-1977"], "has no accurate setting"),
                       ([], "the daemon runs with its own settings")):
        p = rigd("run", sched, *extra, "--twin-accurate", "--runs-dir", tmp_path / "runs",
                 "--socket", tmp_path / "none.sock")
        assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, (extra, p.stderr)
        assert "--twin-accurate" in p.stderr and why in p.stderr and "--set" not in p.stderr, (extra, p.stderr)
    assert not (tmp_path / "runs").exists()


def test_a_config_files_own_accurate_table_is_merged_when_asked(tmp_path):
    """A copied preset keeps its [accurate] table: as `--config` it is read (not refused as
    an unknown key), and `--accurate` merges the file's own table; a file without one
    takes its preset's, and the file's keys still lie over it."""
    from importlib import resources
    copy = tmp_path / "copy.toml"
    copy.write_text((resources.files("rigd.twin.presets") / "spiderwire-58in.toml").read_text())
    assert load_twin_config(config_file=copy).tether.links == 36
    fine = load_twin_config(config_file=copy, accurate=True)
    assert (fine.tether.links, fine.physics.timestep) == (116, 5e-4)
    own = tmp_path / "own.toml"
    own.write_text('preset = "russell-anderson-1977"\n[accurate]\ntether.links = 10\n')
    assert load_twin_config(config_file=own).tether.links == 5
    assert load_twin_config(config_file=own, accurate=True).tether.links == 10
    over = tmp_path / "over.toml"
    over.write_text('preset = "spiderwire-58in"\n[tether]\nlinks = 30\n')
    cfg = load_twin_config(config_file=over, accurate=True)
    assert (cfg.tether.links, cfg.physics.timestep) == (30, 5e-4)
    bad = tmp_path / "bad.toml"
    bad.write_text('preset = "spiderwire-58in"\naccurate = 3\n')
    with pytest.raises(ConfigError, match="bad.toml: accurate: must be a table"):
        load_twin_config(config_file=bad)


def test_converge_refuses_to_start_from_the_accurate_settings_links():
    """4N of 116 links is 464, above what a configuration allows and hours of work: refused
    in one line, naming --links."""
    p = rigd("twin", "converge", "--preset", "spiderwire-58in", "--accurate", "--omega", "10")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "--links" in p.stderr, p.stderr
