"""Issue 23 item 3: per-job results in a daemon session. Each job's run.json record keeps its
segment table, its end, its trips and the setpoint a tripped hold held; the session records
the firmware version and the twin's lag as it goes; `rigd report` shows each job, every trip
in "How it ended" and the session's true status; the speed curves break across the idle
time between jobs; segments are named JOB/PATH, so `--segment` tells two runs of one
schedule apart. In process: a daemon (threaded, recording) on the virtual rig at 20x, with a
tach dropout and a link loss tripping two jobs."""
from __future__ import annotations

import csv
import io
import json
import re
import subprocess
import sys
import time

import numpy as np
import pytest
from daemon_support import serving

from rigd.client import Rig, RigError
from rigd.control.loop import LoopSettings
from rigd.control.model import MotorModel
from rigd.record.run_folder import RunFolder
from rigd.service.recorded import RecordedRun
from rigd.service.runner import SimSession
from rigd.service.scheduler import RigService
from rigd.sim_command import make_device
from rigd.twin.engine import Observation
from rigd.twin.lockstep import LockstepTwin
from sim.faults import Window
from sim.plant import MotorParams

SCHEDULE = """name = "twice"
[[segment]]
kind = "ramp"
to_rad_s = 6
duration_s = 0.5
[[segment]]
kind = "hold"
speed_rad_s = 6
duration_s = 1.0
"""
LINK_LOST = "link lost: /dev/ttyACM0: not connected"
TACH = "tach-loss"


class LineTwin:
    """Twin's lockstep interface (advance_to, observe, reset_to_rest, time) without physics:
    a 5-link line that turns with the arm, so that the recording has tether shapes."""

    def __init__(self):
        self.time, self._angle, self._omega = 0.0, 0.0, 0.0

    def advance_to(self, t: float, angle: float, omega: float) -> bool:
        self.time, self._angle, self._omega = t, angle, omega
        return True

    def observe(self) -> Observation:
        z = -np.linspace(0.0, 1.0, 6)
        r = 0.1 + 0.01 * np.arange(6)
        poly = np.vstack([[0.0, 0.0, 0.0], np.stack([r * np.cos(self._angle), r * np.sin(self._angle), z], axis=1)])
        return Observation(self.time, self._angle, self._omega, float(r[-1]), 1.0, poly[-1].copy(), poly, 1e-3)

    def close(self) -> None:
        pass

    def reset_to_rest(self, t: float, angle: float, omega: float) -> None:
        self.time = t


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """(run folder, run.json as it stood while the daemon ran, the final run.json)."""
    tmp = tmp_path_factory.mktemp("session")
    tmp.chmod(0o700)                                  # the control socket's folder: owner only
    folder = RunFolder(tmp / "runs", "serve", {"name": "serve", "target": "sim (virtual rig)"})
    device, _ = make_device(False)
    sim = SimSession(device, speedup=20.0, tlog=folder.tlog)
    twin = LockstepTwin(None, threaded=False, twin=LineTwin())
    recorded = RecordedRun(folder, twin, None, link_summary=sim.link.summary)
    settings = LoopSettings(model=MotorModel.from_plant_params(MotorParams()), max_speed_rad_s=20.0)
    service = RigService(sim, settings, recorded)
    from rigd.link.link import LinkError
    with serving(service, tmp / "rigd.sock"):
        rig = Rig.connect(socket=tmp / "rigd.sock")
        assert rig.run(SCHEDULE)["ok"]                                 # job 1
        live = json.loads((folder.path / "run.json").read_text())     # the daemon still runs
        time.sleep(0.5)                                                # idle: 10 s of the rig's time
        assert rig.run(SCHEDULE)["ok"]                                 # job 2: the same schedule
        rig.settle(8.0, tolerance_frac=0.02, min_s=0.3, timeout_s=20)  # job 3 (end = hold)
        device.faults.tach_dropout.append(Window(device.time_s, 30.0))
        with pytest.raises(RigError, match="tach"):
            rig.hold(8.0, 10.0)                                        # job 4: tripped, holding 8
        device.faults.tach_dropout.clear()
        rig.arm()
        run_segment = service.loop.run_segment

        def unplugged(*a, **k):
            raise LinkError("/dev/ttyACM0: not connected")
        service.loop.run_segment = unplugged
        try:
            with pytest.raises(RigError, match="link lost"):
                rig.hold(5.0, 0.5)                                     # job 5: the link lost
        finally:
            service.loop.run_segment = run_segment
        rig.arm()
        assert rig.hold(5.0, 0.5)["ok"]                                # job 6
        rig.stop()
        rig.close()
    ending = service.ending
    recorded.close(ending.ended, firmware_version=sim.link.firmware_version, **ending.fields())
    sim.close()
    return folder.path, live, json.loads((folder.path / "run.json").read_text())


def rigd(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rigd.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def test_each_job_keeps_its_segment_table_end_trips_and_true_setpoints(session):
    _, live, meta = session
    jobs = meta["jobs"]
    assert [j["job_no"] for j in jobs] == [1, 2, 3, 4, 5, 6]
    for j in jobs[:2]:                           # the same schedule twice: both tables kept
        assert [(s["segment"], s["kind"]) for s in j["segments"]] == [("1", "ramp"), ("2", "hold")]
        assert j["segments"][1]["setpoint_rad_s"] == 6.0 and j["segments"][1]["duration_s"] == pytest.approx(1.0)
        assert j["trips"] == [] and "completed" in j["ended"]
        assert j["to_s"] > j["from_s"]
    assert jobs[0]["to_s"] <= jobs[1]["from_s"]
    tripped = jobs[3]
    assert tripped["status"] == "aborted" and len(tripped["trips"]) == 1 and TACH in tripped["trips"][0].lower()
    assert tripped["cut_segment"]["kind"] == "hold"
    assert tripped["cut_segment"]["setpoint_rad_s"] == 8.0      # the hold's, not the stop's 0
    assert jobs[4]["trips"] == [LINK_LOST]
    assert [t["job"] for t in meta["trips"]] == [4, 5]
    assert meta["trips"][1]["cause"] == LINK_LOST and meta["trips"][1]["at_s"] >= meta["trips"][0]["at_s"]
    assert all(isinstance(j["twin_lag_max_s"], float) for j in jobs if j["job"] != "stop" and j["segments"])
    # recorded as the session goes, not only when the daemon closes (a killed one keeps them)
    assert live["firmware_version"] == meta["firmware_version"] and re.fullmatch(r"\d+\.\d+\.\d+",
                                                                                  live["firmware_version"])
    assert live["twin_lag"]["samples"] > 0 and live["jobs"][0]["segments"][1]["setpoint_rad_s"] == 6.0


def test_the_recording_names_segments_by_job_and_a_cut_hold_keeps_its_setpoint(session):
    from rigd.plots.run_data import RunData
    run = RunData.load(session[0])
    names = [(w.name, w.kind, w.setpoint_rad_s, w.cut) for w in run.windows]
    assert names[:4] == [("1/1", "ramp", pytest.approx(5.88, abs=0.2), False), ("1/2", "hold", 6.0, False),
                         ("2/1", "ramp", pytest.approx(5.88, abs=0.2), False), ("2/2", "hold", 6.0, False)]
    cut = [w for w in run.windows if w.cut]
    assert [(w.job, w.kind, w.setpoint_rad_s) for w in cut] == [(4, "hold", 8.0)]
    trip_at = session[2]["trips"][0]["at_s"]
    assert cut[0].t1 == pytest.approx(trip_at, abs=0.02)      # it ends at its trip, not at the next job
    assert run.windows[1].stats["setpoint_rad_s"] == 6.0      # the job's own figures
    # the recording alone says the same (a session whose run.json kept no job: an older rigd)
    bare = RunData(run.path, {k: v for k, v in run.meta.items() if k != "jobs"}, run.rrds)
    assert [w.setpoint_rad_s for w in bare.windows if w.cut] == [8.0]


def test_the_speed_curves_break_across_the_idle_time_between_jobs(session, monkeypatch, tmp_path):
    from matplotlib.axes import Axes

    from rigd.plots.run_data import RunData
    from rigd.report.pictures import speed_and_duty
    run = RunData.load(session[0])
    jobs = session[2]["jobs"]
    gap = (jobs[0]["to_s"] + jobs[1]["from_s"]) / 2           # between the two runs: nothing ran
    assert jobs[1]["from_s"] - jobs[0]["to_s"] > 2.0
    drawn = []
    real = Axes.plot

    def plot(self, *args, **kwargs):
        if kwargs.get("label") in ("speed (estimate)", "setpoint", "duty"):
            drawn.append((kwargs["label"], np.asarray(args[0], float), np.asarray(args[1], float)))
        return real(self, *args, **kwargs)
    monkeypatch.setattr(Axes, "plot", plot)
    assert speed_and_duty(run, tmp_path / "speed.png").png is not None
    assert {d[0] for d in drawn} == {"speed (estimate)", "setpoint", "duty"}
    for label, t, v in drawn:
        inside = (t > jobs[0]["to_s"]) & (t < jobs[1]["from_s"])
        assert inside.any() and np.isnan(v[inside]).all(), label     # a break, no line across
        k = int(np.searchsorted(t, gap))
        assert np.isnan(v[max(k - 1, 0):k + 1]).any(), label
        assert np.isfinite(v).sum() >= 100                             # the jobs themselves drawn
    speed = run.trace("/rig/speed_rad_s")
    assert np.isnan(speed[1]).sum() >= 1 and np.isnan(run.series("/rig/speed_rad_s")[1]).sum() == 0


def test_the_report_shows_each_job_every_trip_and_the_true_status(session, tmp_path):
    out = tmp_path / "report.html"
    r = rigd("report", session[0], "-o", out, "--no-branch")
    assert r.returncode == 0, r.stderr
    page = out.read_text()
    ended = page[page.index("<h3>How it ended</h3>"):page.index("<h3>Jobs</h3>")]
    assert "completed, 2 jobs tripped" in ended and "status: completed<" not in ended
    assert LINK_LOST in ended and "tach" in ended and "(job 4: hold)" in ended and "(job 5: hold)" in ended
    assert 'class="banner alarm"' in ended
    jobs = re.findall(r'<tr class="job" data-job="(\d+)">(.*?)</tr>', page)
    assert [n for n, _ in jobs] == ["1", "2", "3", "4", "5", "6"]
    assert "run &#x27;twice&#x27;" in jobs[0][1] and "hold 8 rad/s" in jobs[3][1]
    seg = page[page.index('id="segments"'):]
    seg = seg[:seg.index("</table>")]
    rows = re.findall(r'<tr class="segment">(.*?)</tr>', seg)
    named = [re.search(r'<td class="segment"[^>]*>([^<]*)</td>', r).group(1) for r in rows]
    assert named[:4] == ["1/1", "1/2", "2/1", "2/2"]
    # both trips cut their hold (the lost link's too: the engine says what any exception cut)
    cut = [r for r in rows if "cut short" in r]
    assert len(cut) == 2 and 'data-value="8.0"' in cut[0] and "tach" in cut[0] and "link lost" in cut[1]
    assert all('<td class="setpoint_rad_s num" data-value="0.0"' not in r for r in cut)
    facts = page[page.index("<h3>What ran</h3>"):page.index("<h3>How it ended</h3>")]
    version = session[2]["firmware_version"]
    assert f"<td>{version}</td>" in facts
    twin = page[page.index("<h3>Twin: lag and restarts</h3>"):]
    assert "lag, largest (s)</th><td>not recorded" not in twin


def test_segment_names_a_hold_by_its_job_and_an_ambiguous_one_is_one_line(session, tmp_path):
    folder = session[0]
    r = rigd("plot", "tip-path", folder, "--segment", "2", "-o", tmp_path / "a.png")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--segment 2" in r.stderr and "1/2, 2/2" in r.stderr and "Traceback" not in r.stderr
    r = rigd("plot", "tip-path", folder, "--speed", "6", "-o", tmp_path / "b.png")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "1/2, 2/2" in r.stderr, r.stderr
    r = rigd("plot", "tip-path", folder, "--segment", "2/2", "-o", tmp_path / "c.png", "--json")
    assert r.returncode == 0, r.stderr
    second = json.loads(r.stdout)
    first = json.loads(rigd("plot", "tip-path", folder, "--segment", "1/2", "-o", tmp_path / "d.png",
                            "--json").stdout)
    assert second["from_s"] > first["to_s"]                   # two runs, two windows
    r = rigd("plot", "tip-path", folder, "--segment", "7/2", "-o", tmp_path / "e.png")
    assert r.returncode == 2 and "no hold segment by that name" in r.stderr and "1/2" in r.stderr
    r = rigd("export", folder, "--segments", "-")
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(io.StringIO(r.stdout)))
    assert [x["segment"] for x in rows][:4] == ["1/1", "1/2", "2/1", "2/2"]
    assert rows[1]["setpoint_rad_s"] == "6" and rows[1]["duration_s"] != ""
