"""The schedule language (issue 13): staircases, speeds in rpm, ramps by rate, operator
pauses, abort conditions, the end policy; and `rigd run`'s results (one JSON object, progress
lines with elapsed/remaining time as segments end, a final table). Virtual time throughout."""
import json
import math
import os
import pty
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from daemon_support import served_daemon

from rigd.control.loop import LoopSettings
from rigd.control.model import MotorModel
from rigd.schedule.model import RPM, ScheduleError, load_schedule, load_text
from rigd.schedule.profile import dry_run
from rigd.service.daemon import Client
from rigd.control.loop import ControlLoop
from rigd.service.engine import run_schedule
from rigd.service.runner import SimSession
from rigd.sim_command import make_device
from sim.plant import MotorParams

ROOT = Path(__file__).resolve().parents[1]
MODEL = MotorModel.from_plant_params(MotorParams())
RIGD = [sys.executable, "-m", "rigd.cli"]


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def dumps(schedule):
    return [s.model_dump() for _, s in schedule.primitives()]


# ------------------------------------------------------------------ the language
def test_the_thesis_staircase_expands_to_exactly_the_old_42_segments():
    new = load_schedule(ROOT / "examples" / "thesis-experiment.toml")
    old = load_schedule(ROOT / "tests" / "data" / "thesis-experiment-v1.toml")
    assert len(dumps(old)) == 42 and dumps(new) == dumps(old)
    assert new.name == old.name and new.max_speed_rad_s == old.max_speed_rad_s and new.end == "stop"
    code = [l for l in (ROOT / "examples" / "thesis-experiment.toml").read_text().splitlines()
            if l.strip() and not l.startswith("#")]
    assert len(code) <= 12                                  # a few lines, not 228
    assert dry_run(new)["total_s"] == dry_run(old)["total_s"] == [392.0, 1190.0]


def test_units_are_read_whatever_their_case():
    a = load_text('name = "x"\n[[segment]]\nkind = "hold"\nspeed = "120 RPM"\nduration_s = 1\n', "a.toml")
    b = load_text('name = "x"\n[[segment]]\nkind = "ramp"\nto = "12 Rad/s"\nrate = "30 RPM/s"\n', "b.toml")
    assert a.primitives()[0][1].speed_rad_s == pytest.approx(120 * RPM)
    assert b.primitives()[0][1].to_rad_s == pytest.approx(12.0) and b.primitives()[0][1].rate_rad_s2 == pytest.approx(30 * RPM)


def test_speeds_in_rpm_per_value_and_per_file_are_converted_once_at_load():
    per_value = load_text('name = "x"\n[[segment]]\nkind = "hold"\nspeed = "120 rpm"\nduration_s = 1\n'
                          '[[segment]]\nkind = "ramp"\nto = "5 rad/s"\nduration_s = 1\n'
                          '[[segment]]\nkind = "hold"\nspeed_rad_s = 7\nduration_s = 1\n')   # old form
    speeds = [s.speed_rad_s if s.kind == "hold" else s.to_rad_s for _, s in per_value.primitives()]
    assert speeds == pytest.approx([120 * 2 * math.pi / 60, 5.0, 7.0], rel=1e-12)
    per_file = load_text('name = "x"\nunits = "rpm"\nmax_speed = 250\n[[segment]]\nkind = "staircase"\n'
                         'from = 100\nto = 200\nstep = 50\nsegment = [{kind = "hold", duration_s = 1},'
                         '{kind = "mark", text = "{speed} {unit} = {speed_rad_s} rad/s"}]\n')
    prims = per_file.primitives()
    assert [s.speed_rad_s for _, s in prims if s.kind == "hold"] == pytest.approx([v * RPM for v in (100, 150, 200)])
    assert per_file.max_speed_rad_s == pytest.approx(250 * RPM)
    assert prims[1][1].text == "100 rpm = 10.47197551 rad/s"
    plan = dry_run(per_file)
    assert plan["segments"][2]["to_rpm"] == pytest.approx(150) and plan["total_s"] == 3.0


def test_a_ramp_by_rate_takes_its_duration_from_where_it_starts(tmp_path):
    s = load_text('name = "x"\n[[segment]]\nkind = "ramp"\nto = 10\nrate_rad_s2 = 5\n'
                  '[[segment]]\nkind = "ramp"\nto = "60 rpm"\nrate = "30 rpm/s"\n')
    (_, a), (_, b) = s.primitives()
    assert a.duration_s == pytest.approx(2.0)                        # 0 -> 10 at 5 rad/s^2
    assert b.duration_s == pytest.approx((10 - 2 * math.pi) / math.pi)   # 10 -> 60 rpm at 30 rpm/s
    device, _ = make_device(False)
    session = SimSession(device)
    try:
        result = run_schedule(s, session, LoopSettings(model=MODEL))
    finally:
        session.close()
    assert [r["duration_s"] for r in result.segments] == pytest.approx([2.0, b.duration_s], abs=0.011)


@pytest.mark.parametrize("text,want", [
    ('[[segment]]\nkind = "hold"\nspeed_rad = 5\nduration_s = 1\n',
     "bad.toml: segment 1 (hold): speed_rad: unknown field (did you mean speed_rad_s?)"),
    ('[[segment]]\nkind = "hold"\nspeed = "5 rmp"\nduration_s = 1\n',
     "bad.toml: segment 1 (hold): speed: '5 rmp': unknown unit 'rmp' (rad/s, rpm)"),
    ('[[segment]]\nkind = "hold"\nspeed = 5\nspeed_rad_s = 5\nduration_s = 1\n',
     "bad.toml: segment 1 (hold): speed: give speed or speed_rad_s, not both"),
    ('[[segment]]\nkind = "hold"\nduration_s = 1\n', "bad.toml: segment 1 (hold): speed: missing"),
    ('[[segment]]\nkind = "ramp"\nto = 5\nduration_s = 1\nrate = 2\n',
     "bad.toml: segment 1 (ramp): give duration_s or rate (rate_rad_s2), one of them"),
    ('[[segment]]\nkind = "staircase"\nfrom = 1\nto = 3\nsegment = [{kind = "hold", duration_s = 1}]\n',
     "bad.toml: segment 1 (staircase): give from, to and step (or a list speeds)"),
    ('[[segment]]\nkind = "staircase"\nspeeds = [1, 2]\nsegment = [{kind = "hold", duration_s = 1}, '
     '{kind = "mark", text = "{sped}"}]\n', "bad.toml: segment 1 (staircase): body segment 2 (mark): text"),
    ('[[segment]]\nkind = "hold"\nspeed = 1\nduration_s = 1\nabort = {speed_eror = 1}\n',
     "bad.toml: segment 1 (hold): abort: speed_eror: unknown field (did you mean speed_error?)"),
    ('end = "coast"\n[[segment]]\nkind = "hold"\nspeed = 1\nduration_s = 1\n', "bad.toml: end: Input should be"),
    ('[[segment]]\nkind = "pause"\nstop = "yes"\n', "bad.toml: segment 1 (pause): stop: Input should be a valid boolean"),
])
def test_bad_inputs_give_one_line_naming_file_segment_and_field(tmp_path, text, want):
    with pytest.raises(ScheduleError) as info:
        load_schedule(write(tmp_path, 'name = "x"\n' + text, "bad.toml"))
    msg = str(info.value)
    assert msg.startswith(str(tmp_path / want)) and "\n" not in msg, msg


def test_a_bad_schedule_through_the_cli_moves_nothing(tmp_path):
    bad = write(tmp_path, 'name = "x"\n[[segment]]\nkind = "hold"\nspeed = "900 rpm"\nduration_s = 1\n'
                          'max_speed = 10\n', "bad.toml")
    r = subprocess.run([*RIGD, "run", str(bad), "--sim", "--no-record", "--json"], capture_output=True, text=True)
    assert r.returncode == 2 and r.stdout == "" and "bad.toml: segment 1 (hold): max_speed: unknown field" in r.stderr


# ------------------------------------------------------------------ runs from the outside
SHORT = 'name = "short"\n' + "".join(f'[[segment]]\nkind = "hold"\nspeed = {v}\nduration_s = 1\n' for v in (8, 9, 10))


def test_progress_lines_arrive_before_the_run_ends_and_json_is_one_object(tmp_path):
    f = write(tmp_path, SHORT)
    t0 = time.monotonic()
    p = subprocess.Popen([*RIGD, "run", str(f), "--sim", "--speedup", "2", "--runs-dir", str(tmp_path / "runs"),
                          "--twin-preset", "none", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    seen = []
    for line in p.stderr:
        seen.append((time.monotonic() - t0, line.rstrip()))
    out, rc = p.stdout.read(), p.wait()
    t_end = time.monotonic() - t0
    assert rc == 0, seen
    progress = [(t, l) for t, l in seen if "] segment " in l]
    assert len(progress) == 3
    assert t_end - progress[0][0] >= 0.8                   # 2 s of device time still to run at 2x
    assert "elapsed 1.0 s, remaining 2.0 s" in progress[0][1]
    folder_line = next(i for i, (_, l) in enumerate(seen) if "run folder" in l)
    assert folder_line < seen.index(progress[0])           # the run folder first
    res = json.loads(out)
    assert set(res) >= {"run_folder", "status", "ended", "exit_code", "segments"}
    assert res["status"] == "completed" and res["exit_code"] == 0 and len(res["segments"]) == 3
    meta = json.loads((Path(res["run_folder"]) / "run.json").read_text())
    assert [s["setpoint_rad_s"] for s in meta["segments"]] == [8.0, 9.0, 10.0]
    assert meta["segments"][2]["mean_rad_s"] == pytest.approx(10.0, rel=0.01)


def test_the_human_form_ends_with_a_table(tmp_path):
    r = subprocess.run([*RIGD, "run", str(write(tmp_path, SHORT)), "--sim", "--no-record"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert "RMS err rad/s" in lines[0] and "settle s" in lines[0] and len(lines) == 5
    assert lines[3].split()[2:4] == ["hold", "10.0000"] and lines[-1].startswith("completed")


def test_a_standalone_pause_waits_for_enter_and_without_a_terminal_is_refused(tmp_path):
    f = write(tmp_path, 'name = "p"\n[[segment]]\nkind = "hold"\nspeed = 8\nduration_s = 0.5\n'
                        '[[segment]]\nkind = "pause"\ntext = "fit the line"\n'
                        '[[segment]]\nkind = "hold"\nspeed = 9\nduration_s = 0.5\n')
    r = subprocess.run([*RIGD, "run", str(f), "--sim", "--no-record"], stdin=subprocess.DEVNULL,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "segment 2 (pause): a standalone run without a terminal" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    master, slave = pty.openpty()
    p = subprocess.Popen([*RIGD, "run", str(f), "--sim", "--no-record", "--json"], stdin=slave,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    os.close(slave)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(iter(p.stderr.readline, "")), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 60
        while not any("press Enter" in l for l in lines) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert any("paused at segment 2 (fit the line): holding 8 rad/s" in l for l in lines), lines
        time.sleep(0.3)
        assert p.poll() is None                             # still waiting
        os.write(master, b"\n")
        out = p.stdout.read()
        p.wait(60)
        reader.join(5)
        rest = "".join(lines)
    finally:
        os.close(master)
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, rest
    segs = json.loads(out)["segments"]
    # the pause ticked while it waited (virtual time, paced at most at real time: how much of
    # the 0.3 s wall it got depends on the machine)
    assert [s["kind"] for s in segs] == ["hold", "pause", "hold"] and segs[1]["duration_s"] > 0


def test_an_abort_condition_ends_the_run_aborted_with_its_cause_exit_3(tmp_path):
    f = write(tmp_path, 'name = "a"\n[[segment]]\nkind = "hold"\nspeed = 6\nduration_s = 2\n'
                        '[[segment]]\nkind = "step"\nto = 15\nduration_s = 5\n'
                        'abort = { speed_error = 0.5, for_s = 0.2 }\n')
    r = subprocess.run([*RIGD, "run", str(f), "--sim", "--no-record", "--json"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 3, r.stderr
    res = json.loads(r.stdout)
    assert res["status"] == "aborted" and res["exit_code"] == 3
    assert "above speed_error 0.5 rad/s for 0.2 s (in segment 2 (step), its abort)" in res["ended"]
    assert [s["kind"] for s in res["segments"]] == ["hold"]
    # the twin's ranges need the twin: refused before anything moves
    twin = write(tmp_path, 'name = "t"\n[abort]\ntip_radius_m = [0.2, 0.6]\n[[segment]]\nkind = "hold"\n'
                           'speed = 6\nduration_s = 1\n', "t.toml")
    r = subprocess.run([*RIGD, "run", str(twin), "--sim", "--no-record"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "abort (top level): tip radius and verticality come from the lockstep twin" in r.stderr


def test_twin_and_time_abort_conditions_in_process():
    class Obs:
        tip_radius_m, verticality_m = 0.3, 0.1

    class FakeTwin:
        latest = Obs()
    s = load_text('name = "t"\n[[segment]]\nkind = "hold"\nspeed = 6\nduration_s = 3\n'
                  'abort = { verticality_m = [0.2, 0.5], for_s = 0.5 }\n')
    device, _ = make_device(False)
    session = SimSession(device)
    with pytest.raises(ValueError, match="needs the lockstep twin"):
        run_schedule(s, session, LoopSettings(model=MODEL))
    ending = run_schedule(s, session, LoopSettings(model=MODEL), twin=FakeTwin())
    assert ending.status == "aborted" and re.search(r"the twin's verticality 0.1 m outside verticality_m \[0.2, 0.5\] "
                                                    r"for 0.5 s \(in segment 1 \(hold\)", ending.cause), ending.cause
    assert device.duty == 0 and ending.stop_confirmed    # the motor stopped, as the rig said
    s = load_text('name = "t"\n[abort]\nmax_time_s = 1.5\n[[segment]]\nkind = "hold"\nspeed = 6\nduration_s = 1\n'
                  '[[segment]]\nkind = "hold"\nspeed = 7\nduration_s = 1\n')
    ending = run_schedule(s, session, LoopSettings(model=MODEL))
    assert ending.status == "aborted" and re.search(r"passed max_time_s 1.5 s \(in segment 2 \(hold\)\)", ending.cause)
    assert len(ending.segments) == 1 and ending.cut["segment"] == "2"
    session.close()


def test_a_standalone_run_stops_by_default_and_holds_when_asked(tmp_path):
    device, _ = make_device(False)
    session = SimSession(device)
    stop = load_text('name = "s"\n[[segment]]\nkind = "hold"\nspeed = 9\nduration_s = 1\n')
    loop = ControlLoop(session, LoopSettings(model=MODEL))
    result = run_schedule(stop, session, loop.s, loop)
    assert result.held is None and device.duty == 0 and not loop.armed and result.stop_confirmed
    calls = []

    def resume():                       # the operator presses Enter after 100 ticks (1 s)
        calls.append(device.plant.omega_rad_s)
        return len(calls) > 100
    hold = load_text('name = "h"\nend = "hold"\n[[segment]]\nkind = "hold"\nspeed = 9\nduration_s = 1\n')
    result = run_schedule(hold, session, LoopSettings(model=MODEL), resume=resume)
    assert "held 9 rad/s for 1.0 s after the schedule (end = hold)" in result.held
    assert calls[-1] == pytest.approx(9.0, rel=0.01) and device.duty == 0    # held, then stopped
    session.close()
    # from the outside: the held run keeps the motor until a signal, then completes (exit 0)
    f = write(tmp_path, 'name = "h"\nend = "hold"\n[[segment]]\nkind = "hold"\nspeed = 9\nduration_s = 0.5\n')
    p = subprocess.Popen([*RIGD, "run", str(f), "--sim", "--runs-dir", str(tmp_path / "runs"), "--twin-preset",
                          "none", "--json"], stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = ""
    while "holding 9 rad/s" not in err:
        line = p.stderr.readline()
        assert line, err
        err += line
    time.sleep(0.3)
    assert p.poll() is None
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=60)
    res = json.loads(out)
    assert p.returncode == 0 and res["status"] == "completed" and "until SIGINT" in res["held"]
    meta = json.loads((Path(res["run_folder"]) / "run.json").read_text())     # the folder says so too
    assert meta["held"] == res["held"]


# ------------------------------------------------------------------ the daemon
@pytest.fixture
def daemon(tmp_path):
    with served_daemon(tmp_path, LoopSettings(model=MODEL, max_speed_rad_s=20.0)) as served:
        yield served


def _run_in_thread(path, text):
    box = {}

    def go():
        c = Client(path)
        try:
            box["reply"] = c.call("run", schedule=text)
        finally:
            c.close()
    t = threading.Thread(target=go)
    t.start()
    return t, box


def _wait_paused(c, seconds=20):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        st = c.call("status")
        if st.get("paused"):
            return st
        time.sleep(0.02)
    raise AssertionError("never paused")


@pytest.mark.parametrize("stop", [False, True])
def test_daemon_pause_waits_for_resume(daemon, stop):
    path, service, device = daemon
    c = Client(path)
    assert c.call("resume") == {"ok": False, "error": "resume: nothing is paused (no job is running)"}
    t, box = _run_in_thread(path, 'name = "p"\n[[segment]]\nkind = "hold"\nspeed = 8\nduration_s = 0.5\n'
                                  f'[[segment]]\nkind = "pause"\ntext = "look"\nstop = {str(stop).lower()}\n'
                                  '[[segment]]\nkind = "hold"\nspeed = 9\nduration_s = 0.5\n')
    st = _wait_paused(c)
    assert st["job"] == "run" and "paused at segment 2 (look)" in st["paused"]
    time.sleep(0.3)
    st = c.call("status")
    if stop:
        assert not st["armed"] and device.duty == 0
    else:
        assert st["armed"] and st["setpoint_rad_s"] == 8.0
        # held while paused: the speed gets there (on a loaded machine the 0.5 s hold before the
        # pause, and 0.3 s of wall, can be too little device time to arrive)
        deadline = time.monotonic() + 10
        while abs(device.plant.omega_rad_s - 8) > 0.16 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert device.plant.omega_rad_s == pytest.approx(8, rel=0.02)
    reply = c.call("resume")
    assert reply["ok"] and "resumed: paused at segment 2" in reply["text"]
    t.join(30)
    done = box["reply"]
    assert done["ok"] and [s["kind"] for s in done["segments"]] == ["hold", "pause", "hold"]
    assert done["segments"][2]["setpoint_rad_s"] == 9.0
    # the end policy's default: stopped after the job, on the daemon too
    assert "stop confirmed" in done["stopped"] and done["end"] == "stop"
    st = c.call("status")
    assert not st["armed"] and st["paused"] is None and device.duty == 0
    c.close()


def test_daemon_end_policy_hold_and_abort_without_a_trip(daemon):
    path, service, device = daemon
    c = Client(path)
    done = c.call("run", schedule='name = "h"\nend = "hold"\n[[segment]]\nkind = "hold"\nspeed = "100 rpm"\n'
                                  'duration_s = 0.5\n')
    assert done["ok"] and done["end"] == "hold" and "holding 10.472 rad/s until the next job or stop" in done["text"]
    time.sleep(0.2)
    st = c.call("status")
    assert st["armed"] and st["job"] is None and st["holding_rad_s"] == pytest.approx(100 * RPM)
    assert "after schedule 'h' (end = hold)" in st["holding"] and device.duty > 0
    # a segment job may end stopped too
    done = c.call("hold", speed_rad_s=6, duration_s=0.3, end="stop")
    assert done["ok"] and "stop confirmed" in done["stopped"] and not c.call("status")["armed"]
    # an abort condition: aborted with its cause, motor stopped, and no re-arm needed after
    done = c.call("run", schedule='name = "a"\n[abort]\nmax_time_s = 0.5\n[[segment]]\nkind = "hold"\n'
                                  'speed = 6\nduration_s = 2\n')
    assert not done["ok"] and done["status"] == "aborted" and "passed max_time_s 0.5 s" in done["error"]
    st = c.call("status")
    assert not st["armed"] and device.duty == 0 and st["ready"]
    assert c.call("hold", speed_rad_s=5, duration_s=0.2)["ok"]
    c.call("stop")
    c.close()
