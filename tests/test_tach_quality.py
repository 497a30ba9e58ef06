"""Tach periods the estimator's outlier gate refused are counted per segment and for the run
(run.json, `rigd export --segments`, the report): a tach that misses one edge at a 12 rad/s
hold (one marker, 0.52 s a turn; 0.7 s without edges) gives one refused period and no trip."""
import csv
import json
import subprocess
import sys

SCHEDULE = 'name = "drop"\n[[segment]]\nkind = "ramp"\nto_rad_s = 12\nduration_s = 2\n' \
           '[[segment]]\nkind = "hold"\nspeed_rad_s = 12\nduration_s = 8\n'


def test_a_missed_tach_edge_is_one_rejected_period_in_run_json_and_the_segments_csv(tmp_path):
    (tmp_path / "s.toml").write_text(SCHEDULE)
    p = subprocess.run([sys.executable, "-m", "rigd.cli", "run", str(tmp_path / "s.toml"), "--sim", "--twin-preset",
                        "none", "--fault", "tach-dropout=6:0.7", "--runs-dir", str(tmp_path / "runs"), "--json"],
                       capture_output=True, text=True, timeout=120)
    out = json.loads(p.stdout)
    assert p.returncode == 0 and out["status"] == "completed", p.stderr
    assert [s["rejected_edges"] for s in out["segments"]] == [0, 1]
    meta = json.loads((next((tmp_path / "runs").iterdir()) / "run.json").read_text())
    assert meta["rejected_edges"] == 1
    text = subprocess.run([sys.executable, "-m", "rigd.cli", "export", out["run_folder"], "--segments", "-"],
                          capture_output=True, text=True, timeout=60, check=True).stdout
    assert [r["rejected_edges"] for r in csv.DictReader(text.splitlines())] == ["0", "1"]
