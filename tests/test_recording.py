"""Run folders: the Rerun recording of rig and twin, the tlog, run.json, and the CSV export."""
import csv
import json
import subprocess
import sys

import numpy as np
import pytest
from rerun.chunk import RrdReader

from rigd.record.run_folder import RunFolder
from rigd.twin.lockstep import LockstepTwin
from rigd.twin.presets import load_twin_config

SCHEDULE = """name = "short"
[[segment]]
kind = "ramp"
to_rad_s = 10
duration_s = 2
[[segment]]
kind = "hold"
speed_rad_s = 10
duration_s = 3
[[segment]]
kind = "mark"
text = "held"
"""


def run_cli(tmp_path, *extra):
    sched = tmp_path / "s.toml"
    sched.write_text(SCHEDULE)
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "run", str(sched), "--sim", "--runs-dir",
                        str(tmp_path / "runs"), "--json", *extra], capture_output=True, text=True, timeout=120)
    folders = sorted((tmp_path / "runs").glob("*")) if (tmp_path / "runs").exists() else []
    return r, folders


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rec")
    r, folders = run_cli(tmp)
    assert r.returncode == 0, r.stderr
    return folders[-1]


def _entities(rrd):
    seen = {}
    for chunk in RrdReader(str(rrd)).store().stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if "time" in batch.schema.names:
            t = batch.column("time").to_numpy().astype("timedelta64[ns]").astype(np.int64) / 1e9
            entry = seen.setdefault(chunk.entity_path, {"t": [], "timelines": set()})
            entry["t"] += t.tolist()
            entry["timelines"] |= set(chunk.timeline_names)
    return seen


def test_run_folder_has_recording_tlog_and_metadata(recorded):
    assert {p.name for p in recorded.iterdir()} >= {"run.rrd", "link.tlog", "run.json"}
    meta = json.loads((recorded / "run.json").read_text())
    assert meta["status"] == "completed" and meta["ended"] == "completed"
    assert meta["firmware_version"] == "0.1.0" and meta["software_version"]
    assert meta["schedule"]["name"] == "short" and meta["config"]["control"]["tick_s"] == 0.01
    assert meta["end_wall"] >= meta["start_wall"] and meta["twin_resets"] == 0


def test_recording_has_the_contract_entities_and_timelines(recorded):
    seen = _entities(recorded / "run.rrd")
    for e in ("/rig/speed_rad_s", "/rig/setpoint_rad_s", "/rig/duty", "/rig/arm_angle_rad", "/rig/events",
              "/rig/link/frames", "/twin/tether", "/twin/tip", "/twin/tip_radius_m", "/twin/verticality_m",
              "/twin/load_torque_Nm"):
        assert e in seen, e
        assert {"time", "wall"} <= seen[e]["timelines"], e
    t = seen["/rig/speed_rad_s"]["t"]
    assert min(t) == 0.0 and max(t) == pytest.approx(5.0, abs=0.05)       # ramp 2 s + hold 3 s
    assert len(seen["/twin/tip_radius_m"]["t"]) > 400                     # the twin kept step


def test_export_csv_on_a_common_time_base(recorded, tmp_path):
    out = tmp_path / "run.csv"
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "export", str(recorded), "--csv", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(out)))
    assert {"time_s", "rig.speed_rad_s", "rig.setpoint_rad_s", "rig.duty", "twin.tip_radius_m"} <= set(rows[0])
    last = rows[-1]
    assert float(last["rig.setpoint_rad_s"]) == 10.0
    assert float(last["rig.speed_rad_s"]) == pytest.approx(10.0, rel=0.01)
    # past the jump the benchmark tether whirls inside its tow radius (Table A.1: 3.68 in at 10.07)
    assert 0.02 < float(last["twin.tip_radius_m"]) < 0.2286


def test_aborted_run_says_why(tmp_path):
    r, folders = run_cli(tmp_path, "--fault", "tach-dropout=2.5:10")
    assert r.returncode == 3 and "tach lost" in r.stderr
    meta = json.loads((folders[-1] / "run.json").read_text())
    assert meta["status"] == "aborted" and "tach lost" in meta["ended"]


def test_an_unfinished_run_is_finalized_by_the_next(tmp_path):
    old = RunFolder(tmp_path, "killed", {})
    assert json.loads((old.path / "run.json").read_text())["status"] == "running"
    new = RunFolder(tmp_path, "next", {})
    assert new.recovered == [old.path]
    assert json.loads((old.path / "run.json").read_text())["status"] == "interrupted"


def test_a_diverging_twin_restarts_and_never_stops_the_rig():
    twin = LockstepTwin(load_twin_config("spiderwire-58in"), threaded=False)
    from sim.plant import MotorPlant
    plant = MotorPlant()
    for k in range(3000):                      # the motor's own 0.3 s spin-up, fed at 100 Hz
        for _ in range(10):
            plant.step(1e-3, 0.9)
        twin.post(plant.time_s, plant.angle_rad, plant.omega_rad_s)
    assert twin.resets >= 1 and "diverged" in twin.last_error
    assert twin.twin.time == pytest.approx(plant.time_s, abs=0.011)     # back in step after each reset
