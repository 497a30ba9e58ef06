"""The tlog, from the outside: `rigd tlog` (dump, CSV, stats), pymavlink's mavlogdump through
`rigd-mavlogdump` as the README writes it, and a simulated run's tlog on its device time."""
import csv
import io
import json
import re
import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rigd.link.tlog import TlogWriter, simulated_clock

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SCHEDULE = """name = "tlog"
[[segment]]
kind = "ramp"
to_rad_s = 10
duration_s = 2
[[segment]]
kind = "hold"
speed_rad_s = 10
duration_s = 18
"""


def rigd(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "rigd.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A simulated run of 20 s (no twin: the tlog is what is tested), in virtual time."""
    tmp = tmp_path_factory.mktemp("tlog")
    (tmp / "s.toml").write_text(SCHEDULE)
    r = rigd("run", tmp / "s.toml", "--sim", "--twin-preset", "none", "--runs-dir", tmp / "runs", timeout=120)
    assert r.returncode == 0, r.stderr
    (folder,) = (tmp / "runs").iterdir()
    return folder


def test_a_simulated_runs_tlog_spans_its_device_time(run_dir):
    r = rigd("tlog", run_dir, "stats", "--json")
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout)
    device = st["telemetry"]["device_span_s"]
    assert device == pytest.approx(20.0, abs=0.2)                   # ramp 2 s + hold 18 s, plus arm/stop
    assert st["span_s"] == pytest.approx(device, abs=0.03)           # the tlog's own clock is the device's
    meta = json.loads((run_dir / "run.json").read_text())
    wall = meta["end_wall"] - meta["start_wall"]
    print(f"tlog span {st['span_s']:.3f} s, device {device:.3f} s, wall {wall:.2f} s")
    assert wall < 0.75 * st["span_s"], "the run took as long as its tlog: this test proves nothing here"
    # and the dates are the run's: anchored at its start on the wall clock
    assert abs(st["start"] - meta["start_wall"]) < 5
    assert st["types"]["RIG_TELEMETRY"]["rate_hz"] == pytest.approx(100, rel=0.01)   # 100 Hz of device time


def test_stats_counts_rates_gaps_and_bad_frames(run_dir, tmp_path):
    st = json.loads(rigd("tlog", run_dir, "stats", "--json").stdout)
    assert set(st["types"]) >= {"HEARTBEAT", "RIG_TELEMETRY", "RIG_COMMAND", "RIG_ACK"}
    assert st["messages"] == sum(v["count"] for v in st["types"].values())
    assert st["bad_frames_in_file"] == 0 and st["bad_frames_mcu"] == 0 and st["mcu_resets"] == 0
    assert st["telemetry"]["gaps"] == 0 and set(st["seq_gaps"].values()) == {0}
    # a damaged copy: two frames spoilt in the middle, garbage at the end; counted, never fatal
    data = bytearray((run_dir / "link.tlog").read_bytes())
    starts, pos = [], 0                      # each record: 8-byte stamp, then a MAVLink 2 frame
    while pos < len(data):
        starts.append(pos + 8)
        pos += 8 + 12 + data[pos + 9]
    for k in (len(starts) // 3, len(starts) // 2):
        data[starts[k] + 10] ^= 0x55         # a payload byte: the frame's CRC no longer matches
    bad = tmp_path / "bad.tlog"
    bad.write_bytes(bytes(data) + struct.pack(">Q", 0) + b"\xfd\x10garbage")
    r = rigd("tlog", bad, "stats", "--json")
    assert r.returncode == 0, r.stderr
    damaged = json.loads(r.stdout)
    assert damaged["bad_frames_in_file"] >= 2
    assert damaged["messages"] < st["messages"] and sum(damaged["seq_gaps"].values()) >= 1
    human = rigd("tlog", bad, "stats")
    assert human.returncode == 0 and "RIG_TELEMETRY" in human.stdout and "bad frames:" in human.stdout
    assert re.search(r"RIG_TELEMETRY\s+\d+\s+100\.\d+ Hz", human.stdout), human.stdout


def test_dump_one_type_as_text_and_json(run_dir):
    r = rigd("tlog", run_dir, "dump", "--type", "RIG_ACK")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines and all(" RIG_ACK " in line for line in lines) and "result=0" in lines[0]
    r = rigd("tlog", run_dir, "dump", "--json", "--type", "rig_telemetry,HEARTBEAT")
    recs = [json.loads(line) for line in r.stdout.splitlines()]
    assert {x["type"] for x in recs} == {"RIG_TELEMETRY", "HEARTBEAT"}
    tel = [x for x in recs if x["type"] == "RIG_TELEMETRY"]
    assert all(x["device_time_s"] == pytest.approx(x["fields"]["time_us"] / 1e6) for x in tel)
    assert {x["fields"]["type"] for x in recs if x["type"] == "HEARTBEAT"} == {0}   # MAV_TYPE, not the header
    assert tel[-1]["time_s"] == pytest.approx(tel[-1]["device_time_s"] - tel[0]["device_time_s"], abs=0.011)  # a tick
    r = rigd("tlog", run_dir, "dump", "--type", "RIG_TELEM")
    assert r.returncode == 2 and "did you mean RIG_TELEMETRY" in r.stderr and "Traceback" not in r.stderr


def test_csv_one_row_per_message_a_column_per_field(run_dir, tmp_path):
    out = tmp_path / "t.csv"
    r = rigd("tlog", run_dir, "csv", "--type", "RIG_TELEMETRY", "-o", out)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(out)))
    from rigd.link import rigd_mavlink as mav
    assert list(rows[0])[:7] == ["time_s", "device_time_s", "timestamp", "type", "src_system", "src_component", "seq"]
    assert list(rows[0])[7:] == mav.MAVLink_rig_telemetry_message.fieldnames
    assert float(rows[-1]["device_time_s"]) == pytest.approx(int(rows[-1]["time_us"]) / 1e6)
    st = json.loads(rigd("tlog", run_dir, "stats", "--json").stdout)
    assert len(rows) == st["types"]["RIG_TELEMETRY"]["count"]
    # all types to stdout (`-`): TYPE.field columns, a device time for every row after the first telemetry
    r = rigd("tlog", run_dir, "csv", "-o", "-")
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    assert len(rows) == st["messages"] and not (Path.cwd() / "-").exists()
    acks = [x for x in rows if x["type"] == "RIG_ACK"]
    assert acks[0]["RIG_ACK.result"] == "0" and acks[0]["RIG_TELEMETRY.time_us"] == ""
    assert all(x["device_time_s"] for x in rows[1:])


def test_a_run_folder_without_a_tlog_is_one_line(tmp_path):
    r = rigd("tlog", tmp_path, "stats")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no link.tlog" in r.stderr


def _readme_recipe() -> str:
    """The one mavlogdump command the README gives (a `rigd-mavlogdump ...` line)."""
    found = re.findall(r"^(?:\$ )?(rigd-mavlogdump [^\n`]*)$", (ROOT / "README.md").read_text(), re.M)
    assert found, "README: no `rigd-mavlogdump RUN_DIR/link.tlog` line (see /tmp/readme_tlog_recording.md)"
    return found[0].strip()


def test_the_readme_mavlogdump_recipe_runs_as_written(run_dir):
    """pymavlink's own mavlogdump.py reads the tlog with nothing but what rigd installs."""
    recipe = _readme_recipe()
    exe = BIN / "rigd-mavlogdump"
    assert exe.exists(), "rigd-mavlogdump is not installed: pip install -e . (pyproject [project.scripts])"
    args = recipe.replace("RUN_DIR", str(run_dir)).split()
    r = subprocess.run([str(exe), *args[1:]], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    st = json.loads(rigd("tlog", run_dir, "stats", "--json").stdout)
    assert sum(": RIG_TELEMETRY {" in line for line in lines) == st["types"]["RIG_TELEMETRY"]["count"]
    assert any(": RIG_ACK {seq : 1, command : 2, result : 0}" in line for line in lines)   # the ARM's ack
    # mavlogdump's own options pass through, e.g. its CSV of one type
    r = subprocess.run([str(exe), "--types", "RIG_ACK", "--format", "csv", str(run_dir / "link.tlog")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.splitlines()[0] == "timestamp,RIG_ACK.seq,RIG_ACK.command,RIG_ACK.result"


def test_the_writer_stamps_frames_with_its_clock(tmp_path):
    now = [100.0]
    w = TlogWriter(tmp_path / "a.tlog", clock=lambda: now[0])
    w.write(b"\xfd")
    now[0] = 100.25
    w.write(b"\xfd")
    w.close()
    data = (tmp_path / "a.tlog").read_bytes()
    assert struct.unpack(">Q", data[:8])[0] == 100_000_000 and struct.unpack(">Q", data[9:17])[0] == 100_250_000
    sim = [5.0]
    clock = simulated_clock(lambda: sim[0])
    t0 = clock()
    assert abs(t0 - time.time()) < 1                       # anchored to the wall clock at the start
    sim[0] = 405.0                                          # 400 s of simulated time, at once
    assert clock() - t0 == pytest.approx(400.0)
    w = TlogWriter(tmp_path / "b.tlog")                     # a real rig: the wall clock
    w.write(b"\xfd")
    w.close()
    assert abs(struct.unpack(">Q", (tmp_path / "b.tlog").read_bytes()[:8])[0] / 1e6 - time.time()) < 5


def test_mavlogdump_script_is_declared():
    import tomllib
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["rigd-mavlogdump"] == "rigd.link.tlog_cli:mavlogdump_main"
    assert shutil.which("rigd-mavlogdump", path=str(BIN))
