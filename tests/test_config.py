"""Configuration: presets in thesis units become the right SI numbers; bad input is named."""
import json
import math
import subprocess
import sys

import pytest

from rigd.config import ConfigError, apply_override
from rigd.twin.presets import load_twin_config, preset_names

LBM, INCH = 0.45359237, 0.0254


def test_presets_are_listed():
    assert {"russell-anderson-1977", "spiderwire-58in"} <= set(preset_names())


def test_benchmark_preset_converts_thesis_units_once(benchmark_cfg):
    c = benchmark_cfg
    assert c.tow_radius == pytest.approx(9 * INCH)
    assert c.tether.length == pytest.approx(25.75 * INCH)
    assert c.tether.links == 5
    # each link weighs 1.939404167e-5 lbm in the dataset
    assert c.link_mass == pytest.approx(1.939404167e-5 * LBM, rel=1e-8)
    assert c.tether.inertia.transverse == pytest.approx(8.623104905e-4 * LBM * INCH ** 2)
    assert c.drogue.mass == pytest.approx(9.921004634e-5 * LBM)
    assert c.environment.air_density == pytest.approx(1.2014, rel=1e-4)
    assert c.environment.gravity == pytest.approx(9.80665, rel=1e-9)
    assert c.drag.model == "adams" and c.drag.cd == 1.2 and c.drag.fade_in == 1.0


def test_spiderwire_preset():
    c = load_twin_config("spiderwire-58in")
    assert c.tether.links == 36 and c.physics.timestep == 1e-3 and c.drogue is None and c.drag.cd == 0.25
    assert c.tether.length == pytest.approx(58 * INCH)
    # 3 yd weigh 0.1341 g
    assert c.tether.linear_mass == pytest.approx(0.1341e-3 / (3 * 0.9144), rel=2e-3)


def test_unknown_override_key_is_named():
    with pytest.raises(ConfigError, match=r"drag\.cdx.*unknown key"):
        load_twin_config("russell-anderson-1977", overrides=["drag.cdx=0.3"])


def test_bad_override_value_names_key_and_reason():
    with pytest.raises(ConfigError, match=r"--set drag\.cd=-1: drag\.cd: .*greater than or equal to 0"):
        load_twin_config("russell-anderson-1977", overrides=["drag.cd=-1"])
    with pytest.raises(ConfigError, match=r"joint\.stiffness has 2 values but there are 5 joints"):
        load_twin_config("russell-anderson-1977", overrides=["joint.stiffness=[1e-6, 1e-6]"])


def test_override_changes_only_its_key(benchmark_cfg):
    c = load_twin_config("russell-anderson-1977", overrides=["drag.cd=0.3", "drag.model=crossflow"])
    assert c.drag.cd == 0.3 and c.drag.model == "crossflow"
    assert c.model_dump()["tether"] == benchmark_cfg.model_dump()["tether"]


def test_config_file_over_preset_with_units(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('preset = "russell-anderson-1977"\nunits = { length = "in" }\ntow_radius = 11\n'
                 '[drogue]\nmass = 1e-5\ndiameter = 0.2\n')
    c = load_twin_config(config_file=f)
    assert c.tow_radius == pytest.approx(11 * INCH)
    assert c.drogue.diameter == pytest.approx(0.2 * INCH)
    assert c.drogue.mass == pytest.approx(1e-5)  # mass unit not declared: SI


def test_config_file_unknown_key_names_file_and_key(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('preset = "russell-anderson-1977"\n[tether]\nlenght = 1.0\n')
    with pytest.raises(ConfigError, match=r"bad\.toml: tether\.lenght: unknown key"):
        load_twin_config(config_file=f)


def test_config_file_bad_unit(tmp_path):
    f = tmp_path / "u.toml"
    f.write_text('preset = "russell-anderson-1977"\nunits = { length = "furlong" }\n')
    with pytest.raises(ConfigError, match=r"u\.toml: units: unknown length unit 'furlong'"):
        load_twin_config(config_file=f)


def test_every_printed_key_is_accepted_by_set(benchmark_cfg):
    """`rigd twin config --json` shows every key that --set accepts: round-trip each one."""
    from rigd.twin.cli import _dotted
    data = benchmark_cfg.model_dump()
    keys = list(_dotted(data))
    assert len(keys) >= 25
    for key, value in keys:
        apply_override(data, f"{key}={json.dumps(value) if not isinstance(value, str) else value}")


def test_cli_rejects_bad_key_with_nonzero_exit():
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "twin", "config", "--preset",
                        "russell-anderson-1977", "--set", "tether.colour=red", "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "tether.colour" in r.stderr and "unknown key" in r.stderr
    assert r.stdout == ""


def test_cli_config_json_is_si():
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "twin", "config", "--preset",
                        "spiderwire-58in", "--json"], capture_output=True, text=True, check=True)
    data = json.loads(r.stdout)
    assert math.isclose(data["tether"]["length"], 58 * INCH)
    assert data["physics"]["timestep"] == 1e-3
