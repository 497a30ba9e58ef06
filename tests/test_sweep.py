"""Parameter sweeps reproduce the thesis's studies (stated qualitatively there), locally and
on a Dask cluster."""
import csv
import json
import subprocess
import sys

import pytest
from PIL import Image

from rigd.twin.sweep import sweep

INCH = 0.0254


def jump_speed(result, tow_radius):
    """The highest speed at which the wide branch still reaches past the tow radius."""
    return max(p["omega_rad_s"] for p in result["points"] if p["tip_radius_m"] > tow_radius)


def test_raising_tow_radius_moves_the_jump_to_higher_speed(benchmark_cfg):
    radii = [7 * INCH, 9 * INCH, 11 * INCH]
    results = sweep(benchmark_cfg, "tow_radius", radii, 0.0, 12.0)
    speeds = [jump_speed(r, rt) for r, rt in zip(results, radii)]
    assert speeds[0] < speeds[1] < speeds[2]
    assert len(results[1]["folds"]) == 2                       # the benchmark's S-curve


def test_a_larger_mass_ratio_moves_the_jump_to_higher_speed(benchmark_cfg):
    tether_mass = benchmark_cfg.tether.linear_mass * benchmark_cfg.tether.length
    masses = [0.5 * tether_mass, 1.1 * tether_mass]            # the thesis's range of Mm
    results = sweep(benchmark_cfg, "drogue.mass", masses, 0.0, 12.0)
    assert jump_speed(results[0], 9 * INCH) < jump_speed(results[1], 9 * INCH)


def test_dask_local_cluster_gives_the_same_branches(benchmark_cfg):
    values = [0.8, 1.6]
    local = sweep(benchmark_cfg, "drag.cd", values, 0.0, 9.0, workers=2)
    dask = sweep(benchmark_cfg, "drag.cd", values, 0.0, 9.0, workers=2, dask="local")
    assert local == dask


def test_sweep_cli_writes_table_plot_and_recording(tmp_path):
    out_csv, png, rrd = tmp_path / "s.csv", tmp_path / "s.png", tmp_path / "s.rrd"
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "twin", "sweep", "--preset", "russell-anderson-1977",
                        "--param", "joint.stiffness=0,1e-5", "--omega", "0:10", "--csv", str(out_csv),
                        "--png", str(png), "--record", str(rrd), "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert [s["value"] for s in summary] == [0.0, 1e-5]
    rows = list(csv.DictReader(open(out_csv)))
    assert {row["joint.stiffness"] for row in rows} == {"0.0", "1e-05"}
    assert Image.open(png).size[0] > 800 and rrd.stat().st_size > 1000


def test_bad_sweep_values_are_refused_before_any_work(benchmark_cfg):
    from rigd.config import ConfigError
    with pytest.raises(ConfigError, match=r"--param drag.cd=-1.0: drag.cd"):
        sweep(benchmark_cfg, "drag.cd", [1.0, -1.0], 0.0, 5.0)
