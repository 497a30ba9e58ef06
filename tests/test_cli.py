"""The `rigd twin` command-line contract, run as a user would run it."""
import csv
import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest
from rerun.chunk import RrdReader

PRESET = ["--preset", "russell-anderson-1977"]


def rigd(*args, check=True):
    r = subprocess.run([sys.executable, "-m", "rigd.cli", *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise AssertionError(f"rigd {' '.join(args)} failed ({r.returncode}):\n{r.stderr}")
    return r


def test_export_writes_loadable_mjcf_with_drag_parameters(tmp_path):
    out = tmp_path / "tether.xml"
    rigd("twin", "export", *PRESET, "--set", "tether.links=7", "-o", str(out))
    m = mujoco.MjModel.from_xml_path(str(out))
    assert m.nbody == 1 + 1 + 7 + 1            # world, arm, links, drogue
    field = m.numeric("rigd_drag").data
    assert int(field[1]) == 7 + 1              # a drag record per link and the drogue


def test_steady_json_contract():
    r = rigd("twin", "steady", *PRESET, "--omega", "3.872,7.163", "--json")
    points = json.loads(r.stdout)
    assert [p["omega_rad_s"] for p in points] == [3.872, 7.163]
    for p in points:
        assert {"omega_rad_s", "tip_radius_m", "verticality_m", "settled", "sim_s"} <= set(p)
        assert p["settled"] is True and p["sim_s"] > 10
    assert points[0]["tip_radius_m"] == pytest.approx(19.46 * 0.0254, rel=0.01)


def test_steady_down_approach_lands_on_the_narrow_branch():
    """Inside the hysteresis band the approach decides the branch."""
    up = json.loads(rigd("twin", "steady", *PRESET, "--omega", "7.0", "--json").stdout)[0]
    down = json.loads(rigd("twin", "steady", *PRESET, "--omega", "7.0", "--approach", "down",
                           "--from-omega", "9", "--json").stdout)[0]
    assert up["settled"] and down["settled"]
    assert up["tip_radius_m"] > 0.4 and down["tip_radius_m"] < 0.25   # 0.446 m and 0.211 m


def test_run_json_csv_and_recording(tmp_path):
    csv_path, rrd_path = tmp_path / "run.csv", tmp_path / "run.rrd"
    r = rigd("twin", "run", *PRESET, "--omega", "4.0", "--duration", "6", "--csv", str(csv_path),
             "--record", str(rrd_path), "--json")
    out = json.loads(r.stdout)
    assert {"sim_s", "steps", "wall_s", "tip_radius_m", "verticality_m"} <= set(out)
    assert out["sim_s"] == pytest.approx(6.0) and out["steps"] == 6000
    rows = list(csv.DictReader(open(csv_path)))
    assert len(rows) == 600
    assert float(rows[-1]["tip_radius_m"]) == pytest.approx(out["tip_radius_m"], rel=1e-3)

    store = RrdReader(str(rrd_path)).store()
    times = {}
    for chunk in store.stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if "time" in batch.schema.names:
            t = batch.column("time").to_numpy().astype("timedelta64[ns]").astype(float) / 1e9
            times.setdefault(chunk.entity_path, []).extend(t.tolist())
    for entity in ("/twin/tether", "/twin/tip", "/twin/tip_radius_m", "/twin/verticality_m",
                   "/twin/load_torque_Nm"):
        assert entity in times, entity
    radius_t = np.asarray(times["/twin/tip_radius_m"])
    assert len(radius_t) == 600
    assert radius_t.min() == pytest.approx(0.01) and radius_t.max() == pytest.approx(6.0)
    assert len(times["/twin/tether"]) == pytest.approx(300, abs=2)   # shapes at 50 Hz


def test_run_adams_angle_profile():
    out = json.loads(rigd("twin", "run", *PRESET, "--profile", "adams-angle:0,0,20,15",
                          "--duration", "5", "--json").stdout)
    # theta = STEP(t,0,0,20,15) t  =>  omega(5) = STEP'(5) 5 + STEP(5)
    assert out["omega_rad_s"] == pytest.approx(15 * (0.0625 * 2.5 + 6 * 0.25 * 0.75 * 5 / 20), rel=1e-3)


@pytest.mark.parametrize("args,needle", [
    (["twin", "run", *PRESET, "--profile", "zigzag:3", "--duration", "1"], "unknown kind 'zigzag'"),
    (["twin", "run", *PRESET, "--omega", "3", "--duration", "-1"], "--duration -1.0: must be > 0"),
    (["twin", "steady", "--preset", "nope", "--omega", "3"], "unknown preset"),
    (["twin", "steady", *PRESET, "--omega", "3", "--set", "physics.timestep=0"], "physics.timestep"),
])
def test_bad_input_exits_nonzero_and_says_why(args, needle):
    r = rigd(*args, check=False)
    assert r.returncode != 0
    assert needle in r.stderr
