"""Run folders: the Rerun recording of rig and twin, the tlog, run.json, and the CSV export."""
import csv
from pathlib import Path
import json
import subprocess
import sys

import numpy as np
import pytest
from rerun.chunk import RrdReader

from net_support import free_port
from rigd import _sim_import
from rigd.record.run_folder import RunFolder
from rigd.twin.lockstep import LockstepTwin
from rigd.twin.presets import load_twin_config

_sim_import.ensure()                # `sim` as rigd's simulated rigs (rigd.cli does it for a command)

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
    for chunk in RrdReader(str(rrd)).stream():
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
    assert meta["status"] == "completed" and meta["ended"].startswith("completed; motor stopped")
    assert set(meta["files"]) == {"run.rrd", "link.tlog"} and not (recorded / "run.json.reserve").exists()
    from sim.virtual_rig import FIRMWARE_VERSION
    assert meta["firmware_version"] == ".".join(map(str, FIRMWARE_VERSION)) and meta["software_version"]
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
    # the live twin is the rig's own line, which whirls well outside its 9 in tow radius at 10
    # rad/s (0.4585 m measured 3 s into the hold)
    print("twin tip radius at the end:", last["twin.tip_radius_m"])
    assert float(last["twin.tip_radius_m"]) == pytest.approx(0.4585, abs=0.005)


def test_aborted_run_says_why(tmp_path):
    r, folders = run_cli(tmp_path, "--fault", "tach-dropout=2.5:10")
    assert r.returncode == 3 and "tach lost" in r.stderr
    meta = json.loads((folders[-1] / "run.json").read_text())
    assert meta["status"] == "aborted" and "tach lost" in meta["ended"]


def test_an_unfinished_run_is_finalized_by_the_next(tmp_path):
    old = RunFolder(tmp_path, "killed", {})
    assert json.loads((old.path / "run.json").read_text())["status"] == "running"
    old.release()                  # its process died: the kernel dropped the run's lock
    new = RunFolder(tmp_path, "next", {})
    assert new.recovered == [old.path]
    assert json.loads((old.path / "run.json").read_text())["status"] == "interrupted"


def test_a_diverging_twin_restarts_and_never_stops_the_rig():
    # the rig's line at a 4 ms step diverges (bench/bench_live_setting.py); the motor unloaded at
    # 0.9 duty passes 40 rad/s (the preset itself at 29 links diverged there, at 36 it does not)
    twin = LockstepTwin(load_twin_config("spiderwire-58in", overrides=["physics.timestep=0.004"]), threaded=False)
    from sim.plant import MotorPlant
    plant = MotorPlant()
    for k in range(3000):                      # the motor's own 0.3 s spin-up, fed at 100 Hz
        for _ in range(10):
            plant.step(1e-3, 0.9)
        twin.post(plant.time_s, plant.angle_rad, plant.omega_rad_s)
    assert twin.resets >= 1 and "diverged" in twin.last_error
    assert twin.twin.time == pytest.approx(plant.time_s, abs=0.011)     # back in step after each reset


@pytest.mark.filterwarnings("ignore:RRD file has no footer")   # expected of a killed writer
def test_sigkill_loses_at_most_the_last_100_ms_and_the_next_run_finalizes(tmp_path):
    import os
    import signal
    import struct
    import time
    sched = tmp_path / "long.toml"
    sched.write_text('name = "long"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 8\nduration_s = 60\n')
    proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "run", str(sched), "--sim", "--speedup", "1",
                             "--runs-dir", str(tmp_path / "runs")], stderr=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 30
    folder = None
    while time.monotonic() < deadline:
        folders = list((tmp_path / "runs").glob("*")) if (tmp_path / "runs").exists() else []
        if folders and (folders[0] / "run.rrd").exists() and (folders[0] / "run.rrd").stat().st_size > 50_000:
            folder = folders[0]
            break
        time.sleep(0.1)
    assert folder is not None
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # the tlog is written frame by frame: its last stamp is (about) the moment of the kill
    raw = (folder / "link.tlog").read_bytes()
    last_frame_wall = None
    i = 0
    from rigd.link import rigd_mavlink as mav
    m = mav.MAVLink(None)
    m.robust_parsing = True
    while i + 8 < len(raw):
        stamp = struct.unpack(">Q", raw[i:i + 8])[0] / 1e6
        m.buf, m.buf_index = bytearray(), 0
        msg = m.parse_char(raw[i + 8:i + 8 + 300])       # one frame after each stamp
        if msg is None or msg.get_type() == "BAD_DATA":
            break
        last_frame_wall = stamp
        i += 8 + len(msg.get_msgbuf())
    walls = []
    for chunk in RrdReader(str(folder / "run.rrd")).stream():     # no footer: still readable
        batch = chunk.to_record_batch()
        if chunk.entity_path == "/rig/speed_rad_s" and "wall" in batch.schema.names:
            walls += (batch.column("wall").to_numpy().astype("datetime64[ns]").astype(np.int64) / 1e9).tolist()
    assert walls and last_frame_wall is not None
    assert last_frame_wall - max(walls) <= 0.1 + 0.05      # the 100 ms batch, plus one tick of slack
    RunFolder(tmp_path / "runs", "next", {})
    assert json.loads((folder / "run.json").read_text())["status"] == "interrupted"


def test_recorded_values_are_what_the_loop_produced(tmp_path):
    from rigd.control.loop import ControlLoop, LoopSettings
    from rigd.control.model import MotorModel
    from rigd.record.export import read_scalars
    from rigd.schedule.model import load_schedule
    from rigd.service.recorded import RecordedRun
    from rigd.service.engine import run_schedule
    from rigd.service.runner import SimSession
    from rigd.sim_command import make_device
    from sim.plant import MotorParams
    sched = tmp_path / "s.toml"
    sched.write_text(SCHEDULE)
    device, _ = make_device(False)
    session = SimSession(device)
    twin = LockstepTwin(load_twin_config("russell-anderson-1977"), threaded=False)
    rec = RecordedRun(RunFolder(tmp_path / "runs", "values", {}), twin, link_summary=session.link.summary)
    settings = LoopSettings(model=MotorModel.from_plant_params(MotorParams()))
    loop = ControlLoop(session, settings, on_sample=rec.on_sample, on_event=rec.on_event)
    run_schedule(load_schedule(sched), session, settings, loop)
    rec.close("completed")
    series = read_scalars(rec.folder.rrd)
    t0 = loop.samples[0].t
    for entity, attr in (("/rig/speed_rad_s", "estimate"), ("/rig/setpoint_rad_s", "setpoint"),
                         ("/rig/duty", "duty"), ("/rig/arm_angle_rad", "angle")):
        t, v = series[entity]
        np.testing.assert_allclose(t, [s.t - t0 for s in loop.samples], atol=1e-9)
        np.testing.assert_allclose(v, [getattr(s, attr) for s in loop.samples], rtol=0, atol=0)
    # the error against the setpoint, and the plant's truth (an in-process simulated rig has it)
    for entity, value in (("/rig/speed_error_rad_s", lambda s: s.estimate - s.setpoint),
                          ("/rig/true_speed_rad_s", lambda s: s.true),
                          ("/rig/true_speed_error_rad_s", lambda s: s.true - s.setpoint)):
        t, v = series[entity]
        np.testing.assert_allclose(t, [s.t - t0 for s in loop.samples], atol=1e-9)
        np.testing.assert_allclose(v, [value(s) for s in loop.samples], rtol=0, atol=0)
    t, r = series["/twin/tip_radius_m"]
    assert r[-1] == pytest.approx(twin.latest.tip_radius_m)
    assert len(series["/rig/link/frames"][0]) >= 5                      # once a second


def test_a_viewer_that_connects_late_gets_the_whole_run(tmp_path):
    import time
    sched = tmp_path / "s.toml"
    # a hold long enough that the run is still serving whenever the viewer gets to connect (on a
    # loaded machine it took more than the 3 s left of a 6 s hold); ended once the viewer has it
    sched.write_text('name = "late"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 8\nduration_s = 120\n')
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "run", str(sched), "--sim", "--speedup", "1",
                             "--runs-dir", str(tmp_path / "runs"), "--serve-port", str(port)],
                            stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        url = None
        for line in proc.stderr:
            if "live view: rerun " in line:
                url = line.split("live view: rerun ", 1)[1].strip()
                break
        assert url == f"rerun+http://127.0.0.1:{port}/proxy"
        time.sleep(3.0)                                # the viewer joins ~3 s into the run
        late = tmp_path / "late.rrd"
        viewer = subprocess.Popen([str(Path(sys.executable).parent / "rerun"), url, "--save", str(late)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 90                 # the viewer saves at its own pace (a loaded
        t = []                                           # machine): wait for 5.5 s of the run in the file
        while time.monotonic() < deadline and not (t and max(t) > 5.5):
            time.sleep(0.5)
            try:
                t = _entities(late)["/rig/speed_rad_s"]["t"]
            except (ValueError, KeyError, OSError, RuntimeError):
                t = []
        viewer.terminate()
        viewer.wait(10)
    finally:
        proc.kill()
    assert t and min(t) == 0.0 and max(t) > 5.5         # from the start, though it joined at ~3 s


def test_daemon_recordings_rotate_and_the_oldest_go_first_past_the_budget(tmp_path):
    from rigd.control.loop import ControlLoop, LoopSettings
    from rigd.control.model import MotorModel
    from rigd.record.export import read_scalars
    from rigd.record.run_folder import recording_files, recordings_bytes
    from rigd.service.recorded import RecordedRun
    from rigd.service.runner import SimSession
    from rigd.sim_command import make_device
    from sim.plant import MotorParams
    device, _ = make_device(False)
    folder = RunFolder(tmp_path, "serve", {})
    session = SimSession(device, tlog=folder.tlog)
    rec = RecordedRun(folder, link_summary=session.link.summary)
    rec.enable_rotation(link=session.link, clock=session.clock, budget_mb=0.3, segment_s=5)
    loop = ControlLoop(session, LoopSettings(model=MotorModel.from_plant_params(MotorParams())),
                       on_sample=rec.on_sample, on_event=rec.on_event)
    loop.start()
    for _ in range(3000):                          # 30 s of virtual time: a segment every 5 s
        loop.tick(10.0)
    assert not rec.new_segment("hold")             # a job right after a rotation shares its segment
    loop.stop("done")
    rec.close("completed")
    meta = json.loads((folder.path / "run.json").read_text())
    assert meta["recording_policy"]["budget_mb"] == 0.3 and "oldest" in meta["recording_policy"]["removal"]
    kept = [s["index"] for s in meta["segments"][:-1]]
    assert meta["segments_removed"] >= 1 and kept == list(range(meta["segments_removed"] + 1, rec._seg_index + 1))
    assert meta["segments"][-1]["rrd"] == "run.rrd" and (folder.path / "blueprint.rbl").exists()
    files = recording_files(folder.path)
    assert [f.name for f in files] == [s["rrd"] for s in meta["segments"]]
    for s in meta["segments"][:-1]:                # whole pairs: an .rrd with its .tlog
        assert (folder.path / s["tlog"]).stat().st_size > 1000
    live = (folder.path / "run.rrd").stat().st_size + (folder.path / "link.tlog").stat().st_size
    assert recordings_bytes(folder.path) <= 0.3 * 2 ** 20 + live
    # the kept segments are readable and follow each other without a gap or an overlap
    spans = []
    for f in files:
        t, _ = read_scalars(f)["/rig/speed_rad_s"]
        spans.append((t[0], t[-1], len(t)))
    for (_, end, _), (start, _, _) in zip(spans, spans[1:]):
        assert 0 < start - end <= 0.0101
    assert spans[-1][1] == pytest.approx(29.99, abs=0.02)
    assert all(400 <= n <= 600 for _, _, n in spans[:-1])   # ~5 s at 100 Hz each


# ---------------------------------------------------------------- ready to read (issue 13)
def _blueprints(rrd) -> list[dict]:
    """Each blueprint store of a recording, in file order: {entity path: {column: value}}."""
    reader = RrdReader(str(rrd))
    out = []
    for store in reader.blueprints():
        parts: dict = {}
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            entry = parts.setdefault(str(chunk.entity_path), {})
            for name in batch.schema.names:
                if ":" in name and not name.startswith("rerun."):
                    entry[name] = batch.column(name).to_pylist()[-1]
        out.append(parts)
    return out


def _views(bp: dict) -> dict:
    """display name -> {property archetype: its columns} for one blueprint."""
    views = {}
    for path, cols in bp.items():
        if path.startswith("/view/") and "ViewBlueprint:display_name" in cols:
            props = {p.rsplit("/", 1)[1]: c for p, c in bp.items() if p.startswith(path + "/")}
            views[cols["ViewBlueprint:display_name"][0]] = {**props, "origin": cols["ViewBlueprint:space_origin"][0]}
    return views


def test_the_run_opens_following_on_its_end(recorded):
    # one blueprint, following: the cursor ends on the run's last time (a paused one stayed
    # where the web viewer's first data ended, t = 0; a second blueprint at close, to select
    # the whole run, made rerun 0.41's web viewer open on its welcome page:
    # tests/test_viewer_browser.py)
    from rerun.blueprint.components import LoopMode, PlayState
    bps = _blueprints(recorded / "run.rrd")
    assert len(bps) == 1
    panel = bps[0]["/time_panel"]
    assert panel["TimePanelBlueprint:play_state"] == [PlayState.Following.value]
    assert panel["TimePanelBlueprint:loop_mode"] == [LoopMode.Off.value]
    assert panel["TimePanelBlueprint:timeline"] == ["time"]


def test_the_views_show_the_error_the_line_and_the_events(recorded):
    from rigd.record.blueprint import DEFAULT_LINE_LENGTH_M, ERROR_RANGE_RAD_S, GRID_SPACING_M, ground_z
    views = _views(_blueprints(recorded / "run.rrd")[-1])
    speed = views["speed (rad/s)"]["ViewContents"]["ViewContents:query"]
    assert {"/rig/speed_rad_s", "/rig/setpoint_rad_s", "/rig/true_speed_rad_s"} <= set(speed)
    (err_name,) = [n for n in views if n.startswith("speed error")]
    err = views[err_name]
    assert set(err["ViewContents"]["ViewContents:query"]) == {"/rig/speed_error_rad_s", "/rig/true_speed_error_rad_s"}
    assert err["ScalarAxis"]["ScalarAxis:range"] == [[-ERROR_RANGE_RAD_S, ERROR_RANGE_RAD_S]]
    (tether_name,) = [n for n in views if n.startswith("tether")]
    tether = views[tether_name]
    assert {"/twin/tether", "/twin/arm", "/twin/axis", "/twin/scale"} <= set(tether["ViewContents"]["ViewContents:query"])
    grid = tether["LineGrid3D"]
    assert grid["LineGrid3D:visible"] == [True] and grid["LineGrid3D:spacing"] == [pytest.approx(GRID_SPACING_M)]
    length = 1.4732                                   # the rig's own line, as the twin measured it
    assert grid["LineGrid3D:plane"][0][3] == pytest.approx(ground_z(length), rel=1e-3)
    eye = tether["EyeControls3D"]
    target, pos = np.array(eye["EyeControls3D:look_target"][0]), np.array(eye["EyeControls3D:position"][0])
    assert target[2] == pytest.approx(-0.45 * DEFAULT_LINE_LENGTH_M, rel=1e-3)
    assert np.linalg.norm(pos - target) > 1.5 * (0.2286 + length)   # back far enough for the whole reach
    cols = views["events"]["TextLogColumns"]["TextLogColumns:text_log_columns"]
    assert {c["kind"]: c["visible"] for c in cols} == {3: True, 1: False, 2: False}   # body only


def test_the_recording_has_the_error_true_speed_and_the_rigs_geometry(recorded):
    from rigd.record.export import read_scalars
    series = read_scalars(recorded / "run.rrd")
    _, speed = series["/rig/speed_rad_s"]
    _, sp = series["/rig/setpoint_rad_s"]
    _, err = series["/rig/speed_error_rad_s"]
    np.testing.assert_array_equal(err, speed - sp)
    _, true = series["/rig/true_speed_rad_s"]
    _, true_err = series["/rig/true_speed_error_rad_s"]
    np.testing.assert_array_equal(true_err, true - sp)
    assert abs(true[-1] - 10.0) < 0.05 and np.max(np.abs(err[-100:])) < 0.05   # holding 10 rad/s
    static = {}
    for chunk in RrdReader(str(recorded / "run.rrd")).stream():
        if chunk.is_static:
            static[chunk.entity_path] = chunk.to_record_batch()
    assert {"/twin/axis", "/twin/scale", "/twin"} <= set(static)
    assert "ViewCoordinates:xyz" in static["/twin"].schema.names                 # z up
    assert "/twin/arm" in _entities(recorded / "run.rrd")


def test_a_live_view_follows_the_data(tmp_path):
    from rerun.blueprint.components import PlayState
    from rigd.record.blueprint import run_blueprint
    run_blueprint(live=True).save("rigd", str(tmp_path / "live.rbl"))
    (bp,) = _blueprints(tmp_path / "live.rbl")
    assert bp["/time_panel"]["TimePanelBlueprint:play_state"] == [PlayState.Following.value]


def test_the_exported_mjcf_can_be_driven_in_mujocos_viewer(tmp_path):
    """`rigd twin export` carries a velocity actuator on the arm and a camera; the twin's own
    model has neither and is exactly the export without them (so its dynamics are unchanged)."""
    import xml.etree.ElementTree as ET

    import mujoco

    from rigd.twin.engine import Twin
    from rigd.twin.mjcf import ARM_ACTUATOR, ARM_JOINT, CAMERA, build_mjcf
    out = tmp_path / "rig.xml"
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "twin", "export", "--preset", "spiderwire-58in",
                        "-o", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    m = mujoco.MjModel.from_xml_path(str(out))
    assert m.nu == 1 and mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, 0) == ARM_ACTUATOR
    assert m.actuator_trnid[0, 0] == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, ARM_JOINT)
    assert m.ncam == 1 and mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, 0) == CAMERA
    d = mujoco.MjData(m)
    d.ctrl[0] = 10.0                                   # the slider: arm speed, rad/s
    for _ in range(2000):
        mujoco.mj_step(m, d)
    assert d.qvel[0] == pytest.approx(10.0, rel=0.01)
    # the camera sees the axis, the tow point and the line's tip hanging at rest
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cam_pos, cam_mat = d.cam_xpos[0], d.cam_xmat[0].reshape(3, 3)
    fovy = np.radians(m.cam_fovy[0])
    for point in ([0, 0, 0], [0.2286, 0, 0], [0.2286, 0, -1.4732]):
        local = cam_mat.T @ (np.asarray(point) - cam_pos)          # camera frame: looks along -z
        assert local[2] < 0 and abs(local[1] / -local[2]) < np.tan(fovy / 2) * 0.9, point
    # the twin's model: no actuator, no camera, and otherwise the very same text
    cfg = load_twin_config("spiderwire-58in")
    twin_xml = build_mjcf(cfg)
    assert Twin(cfg).xml == twin_xml                  # what the twin runs
    tm = mujoco.MjModel.from_xml_string(twin_xml)
    assert tm.nu == 0 and tm.ncam == 0
    root = ET.fromstring(build_mjcf(cfg, for_export=True))
    for parent in root.iter():
        for child in list(parent):
            if child.tag in ("actuator", "camera", "statistic"):
                parent.remove(child)
    root.find("visual/global").attrib.pop("azimuth")
    root.find("visual/global").attrib.pop("elevation")
    ET.indent(root)
    assert ET.tostring(root, encoding="unicode") == twin_xml


def test_a_twin_run_recording_has_the_arm(tmp_path):
    from rigd.record.twin_stream import TwinStream, file_recording
    from rigd.twin.engine import Twin
    twin = Twin(load_twin_config("russell-anderson-1977"))
    rec = file_recording(tmp_path / "twin.rrd")
    stream = TwinStream(rec)
    for k in range(20):
        twin.advance_to((k + 1) * 0.01, 0.05 * (k + 1), 5.0)
        stream.add(twin.observe())
    stream.flush()
    rec.flush()
    rec.disconnect()
    seen = _entities(tmp_path / "twin.rrd")
    assert "/twin/arm" in seen and "/twin/tether" in seen


class _CountingTwin:
    """A twin without physics that records the longest stretch it was asked to integrate."""

    def __init__(self):
        self.time, self.longest, self.rests = 0.0, 0.0, []

    def advance_to(self, t, angle, omega):
        self.longest = max(self.longest, t - self.time)
        self.time = t
        return 1

    def observe(self):
        return None

    def reset_to_rest(self, t, angle=0.0, omega=0.0):
        self.rests.append(t)
        self.time = t

    def close(self):
        pass


@pytest.mark.parametrize("threaded", [False, True])
def test_an_idle_gap_between_jobs_restarts_the_line_at_rest_not_integrated(threaded):
    """Reproduced on the daemon's soak (firmware in simavr, a job every 10 minutes): the twin
    is posted only while a job runs, so the next job's first post came 390 s on, the twin's
    process tried to integrate the idle line through it, missed its 2 s tick deadline and was
    restarted at every job after the first, and run.json said the twin lagged 393 s."""
    import time
    fake = _CountingTwin()
    twin = LockstepTwin(None, threaded=threaded, twin=fake)
    t = 1000.0                                          # the MCU clock when the first job began
    for k in range(100):                                # a job: 1 s of ticks
        twin.post(t + k * 0.01, 0.0, 0.0)
    for k in range(100):                                # the next job, 390 s later
        twin.post(t + 390.0 + k * 0.01, 0.0, 0.0)
    deadline = time.monotonic() + 10
    while threaded and fake.time < 390.98 and time.monotonic() < deadline:
        time.sleep(0.01)
    twin.close()
    # restarted once, at the first post after the gap (threaded: at the latest post the worker took)
    assert len(fake.rests) == 1 and 390.0 <= fake.rests[0] < 391.0, fake.rests
    assert twin.resyncs == 1 and twin.resets == 0
    assert fake.longest < 1.0                           # never the gap in one go
    # the gap is not lag (threaded, the burst of posts can outrun the worker by its 1 s of ticks)
    assert twin.lag_summary()["max_s"] < (1.0 if threaded else 0.05)


def test_a_sample_and_an_event_at_one_time_read_back_at_that_time(tmp_path):
    """The recording's clock is whole nanoseconds: a sample's time was truncated to them
    (rerun's column path) while an event's was rounded (its set_time), so a job's first
    sample could read back 1 ns before the job's start in run.json (rounded to the
    microsecond): a plot then drew it in the idle time between two daemon jobs (seen beside
    two busy loops, where the jobs' times fall on other floats)."""
    from rigd.record.export import read_channels
    from rigd.record.run_recording import RunRecording
    times = [sum([0.01] * n) for n in (1442, 1824, 2917)]          # a 10 ms tick's clock, summed
    assert any(t * 1e9 < round(t * 1e9) for t in times)             # floats just under the nanosecond
    rec = RunRecording(tmp_path / "t.rrd", flush_s=0.01)
    for t in times:
        rec.rig(t, 1.0, 2.0, 0.1, 0.0)
        rec.event(t, f"at {t!r}")
    rec.close()
    scalars, events, _ = read_channels(tmp_path / "t.rrd")
    expect = [round(t, 6) for t in times]                           # run.json's times
    assert list(scalars["/rig/setpoint_rad_s"][0]) == expect
    assert [t for t, _ in events] == expect
