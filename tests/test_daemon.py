"""The daemon: one job at a time, stop and e-stop preempt, one request schema for the socket
and the in-process client, every failure answered. In process, virtual rig at 20x."""
import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time

import pytest
from daemon_support import served_daemon

from rigd.client import Rig, RigError
from rigd.control.loop import LoopSettings
from rigd.control.model import MotorModel
from rigd.record.run_folder import RunFolder, finalize_unfinished
from rigd.service.daemon import Client, UnixControlServer
from rigd.service.protocol import COMMANDS
from sim.faults import Window
from sim.plant import MotorParams

MAX = 20.0                         # control.max_speed_rad_s for these tests


def settings():
    return LoopSettings(model=MotorModel.from_plant_params(MotorParams()), max_speed_rad_s=MAX)


@pytest.fixture
def daemon(tmp_path):
    with served_daemon(tmp_path, settings()) as served:
        yield served


def local_rig():
    rig = Rig.connect(sim=True)
    rig._b.service.loop.s.max_speed_rad_s = MAX
    return rig


def test_socket_is_owner_only_and_a_second_daemon_is_refused(daemon):
    path, service, _ = daemon
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    with pytest.raises(RuntimeError, match="already serving"):
        UnixControlServer(path, service)


def test_scripted_calls_through_the_daemon(daemon):
    path, _, device = daemon
    rig = Rig.connect(socket=path)
    s = rig.settle(16.0, tolerance_frac=0.005, min_s=1.0, timeout_s=20)["segments"][0]
    assert s["settled"] and s["kind"] == "settle"
    st = rig.status()
    assert st["armed"] and st["measured_rad_s"] == pytest.approx(16.0, rel=0.01)
    assert st["rig_state"] == "armed" and st["connected"] is True       # names, not enum numbers
    reply = rig.stop()
    assert "text" in reply and "confirmed" in reply
    assert rig.status()["armed"] is False and device.duty == 0
    rig.close()


def test_three_client_sessions_in_a_row_all_succeed(daemon):
    """Each `with` block ends with a stop; an idle stop must leave nothing behind that fails
    the next session's first job (it used to: ok, fail, fail)."""
    path, service, _ = daemon
    for k in range(3):
        with Rig.connect(socket=path) as rig:
            assert rig.hold(4.0 + k, 0.5)["ok"]
    rig = Rig.connect(socket=path)
    rig.stop()                                      # idle stops and e-stops, twice
    rig.stop()
    assert rig.hold(5.0, 0.3)["ok"]
    rig.estop()
    rig.clear_estop()
    rig.arm()
    assert rig.hold(5.0, 0.3)["ok"]
    assert service.loop.preempt is None
    rig.close()


def test_estop_preempts_a_running_job_and_latches(daemon):
    path, _, device = daemon
    rig = Rig.connect(socket=path)
    rig.settle(10.0, tolerance_frac=0.01, min_s=0.5, timeout_s=20)
    other = Rig.connect(socket=path)
    replies = []
    threading.Timer(0.3, lambda: replies.append(other.estop())).start()
    t0 = device.time_s
    with pytest.raises(RigError, match="preempted: estop"):
        rig.hold(10.0, 60.0)                       # 3 s of wall time at 20x: cut short
    # on the rig's clock (at most 20x the wall's: the e-stop at 0.3 s of wall is at most 6 s of
    # it, plus however late a loaded machine runs the timer); the hold asked for 60 s
    assert device.time_s - t0 < 30.0
    for _ in range(100):                           # (carried out before the job's reply; the
        if replies:                                # timer thread may read its own a bit later)
            break
        time.sleep(0.01)
    assert replies and replies[0]["ok"] and "e-stop" in replies[0]["text"]
    st = rig.status()
    assert st["estop"] and not st["armed"] and device.duty == 0
    with pytest.raises(RigError, match="e-stop latched"):
        rig.hold(5.0, 1.0)
    with pytest.raises(RigError, match=r"`rigd clear-estop` \(clear_estop\) first"):
        rig.arm()
    assert "clear" in rig.clear_estop()["text"]
    assert rig.arm()["ok"]
    assert rig.hold(5.0, 1.0)["segments"][0]["setpoint_rad_s"] == 5.0
    rig.stop()
    rig.close()
    other.close()


def test_a_request_that_timed_out_is_cancelled_never_run_later(daemon):
    path, service, _ = daemon
    service.job_wait_s = 0.3
    a, b = Rig.connect(socket=path), Rig.connect(socket=path)
    long_job = threading.Thread(target=lambda: a.hold(6.0, 30.0))      # 1.5 s of wall time
    long_job.start()
    time.sleep(0.2)
    with pytest.raises(RigError, match=r"timed out after 0.3 s .*busy with hold.*cancelled: nothing ran"):
        b.hold(11.0, 0.5)
    long_job.join(10)
    time.sleep(0.3)
    assert max(s.setpoint for s in service.loop.samples) == 6.0        # 11 rad/s never ran
    assert b.status()["queued"] == 0
    a.stop()
    a.close()
    b.close()


def test_two_clients_jobs_queue_in_order(daemon):
    path, service, _ = daemon
    a, b = Rig.connect(socket=path), Rig.connect(socket=path)
    out = {}
    ta = threading.Thread(target=lambda: out.__setitem__("a", a.hold(6.0, 2.0)))
    ta.start()
    time.sleep(0.05)
    out["b"] = b.hold(8.0, 2.0)                # waits for a's job, then runs
    ta.join(10)
    assert out["a"]["ok"] and out["b"]["ok"]
    assert out["a"]["segments"][0]["setpoint_rad_s"] == 6.0 and out["b"]["segments"][0]["setpoint_rad_s"] == 8.0
    a.stop()
    a.close()
    b.close()


def test_any_exception_in_a_job_answers_not_ok_with_its_cause(daemon, monkeypatch):
    from rigd.link.link import LinkError
    path, service, device = daemon
    rig = Rig.connect(socket=path)
    assert rig.hold(5.0, 0.3)["ok"]

    def broken(*a, **k):
        raise LinkError("/dev/ttyACM0: not connected")
    monkeypatch.setattr(service.loop, "run_segment", broken)
    with pytest.raises(RigError, match="link lost: /dev/ttyACM0: not connected"):
        rig.hold(5.0, 1.0)
    monkeypatch.undo()
    st = rig.status()
    assert st["tripped"].startswith("link lost") and not st["armed"]
    with pytest.raises(RigError, match="tripped .*re-arm with `rigd arm`"):
        rig.hold(5.0, 0.3)                     # refused until an explicit arm
    rig.arm()
    assert rig.hold(5.0, 0.3)["ok"]            # and the loop thread survived
    rig.stop()
    rig.close()


BAD = [("hold", dict(speed_rad_s=float("nan"), duration_s=1), "speed_rad_s"),
       ("hold", dict(speed_rad_s=float("inf"), duration_s=1), "speed_rad_s"),
       ("hold", dict(speed_rad_s=1e9, duration_s=1), "speed_rad_s"),
       ("hold", dict(speed_rad_s=MAX + 1, duration_s=1), "speed_rad_s"),
       ("hold", dict(speed_rad_s=5, duration_s=float("inf")), "duration_s"),
       ("hold", dict(speed_rad_s=5, duration_s=0), "duration_s"),
       ("hold", dict(speed_rad_s=5, duration_s=-1), "duration_s"),
       ("ramp", dict(to_rad_s=float("nan"), duration_s=1), "to_rad_s"),
       ("ramp", dict(to_rad_s=1e9, duration_s=1), "to_rad_s"),
       ("settle", dict(speed_rad_s=MAX + 5, tolerance_frac=0.01, min_s=1, timeout_s=5), "speed_rad_s"),
       ("settle", dict(speed_rad_s=5, tolerance_frac=0.01, min_s=1, timeout_s=float("inf")), "timeout_s"),
       ("set_speed", dict(rad_s=float("nan")), "rad_s"),
       ("set_speed", dict(rad_s=1e9), "rad_s"),
       ("run", dict(schedule=5), "schedule"),
       ("run", dict(schedule='name = "x"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 5\n'), "duration_s"),
       ("run", dict(schedule='name = "x"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 50\nduration_s = 1\n'),
        "speed_rad_s")]


@pytest.mark.parametrize("backend", ["socket", "in-process"])
def test_bad_values_are_refused_naming_the_field_and_nothing_moves(daemon, backend):
    path, service, device = daemon
    rig = Rig.connect(socket=path) if backend == "socket" else local_rig()
    loop = service.loop if backend == "socket" else rig._b.loop
    for cmd, fields, field in BAD:
        with pytest.raises(RigError) as err:
            rig.call(cmd, **fields)
        msg = str(err.value)
        assert "\n" not in msg and msg.startswith(f"{cmd}: ") and field in msg, msg
        assert not loop.armed and loop.setpoint == 0.0
    with pytest.raises(RigError, match="unknown command 'spin'"):
        rig.call("spin")
    with pytest.raises(RigError, match="unknown field"):
        rig.call("hold", speed_rad_s=5, duration_s=1, speed=3)
    assert not loop.armed
    if backend == "socket":
        assert device.duty == 0
    rig.close()


@pytest.mark.parametrize("backend", ["socket", "in-process"])
def test_the_same_commands_over_the_socket_and_in_process(daemon, backend):
    path, _, _ = daemon
    rig = Rig.connect(socket=path) if backend == "socket" else local_rig()
    seen = set()
    seen.add("status"), rig.status()
    seen.add("arm"), rig.arm()
    seen.add("set_speed"), rig.set_speed(6.0)
    seen.add("ramp"), rig.ramp(7.0, 0.5)
    seen.add("hold"), rig.hold(7.0, 0.3)
    seen.add("settle"), rig.settle(7.0, tolerance_frac=0.05, min_s=0.2, timeout_s=5)
    seen.add("mark"), rig.mark("here")
    rows = list(rig.telemetry(5))                  # a segment job leaves the motor held
    seen.add("telemetry")
    assert len(rows) == 5 and all(r["setpoint_rad_s"] == 7.0 and r["armed"] for r in rows)
    seen.add("run")
    done = rig.run('name = "r"\n[[segment]]\nkind = "hold"\nspeed_rad_s = 7\nduration_s = 0.2\n')
    assert "stop confirmed" in done["stopped"]     # a whole schedule ends stopped
    assert rig.status()["armed"] is False
    seen.add("stop"), rig.stop()
    seen.add("estop"), rig.estop()
    seen.add("clear_estop"), rig.clear_estop()
    seen.add("resume")
    with pytest.raises(RigError, match="nothing is paused"):
        rig.call("resume")
    assert seen == set(COMMANDS)
    rig.close()


def test_bad_requests_get_clear_errors_and_the_connection_stays(daemon):
    path, _, _ = daemon
    c = Client(path)
    for raw, want in ((b"not json\n", "not JSON"), (b"[1, 2]\n", "not a JSON array"),
                      (b"5\n", "not a JSON number"), (b'"status"\n', "not a JSON string"),
                      (b'{"no": "cmd"}\n', 'needs "cmd"'),
                      (b"[" * 5000 + b"]" * 5000 + b"\n", "not JSON")):      # deep: the connection dropped
        c.file.write(raw)
        c.file.flush()
        reply = json.loads(c.file.readline())
        assert reply["ok"] is False and want in reply["error"]
    assert "schedule: Input should be a valid string" in c.call("run", schedule=5)["error"]
    assert c.call("status")["ok"]
    c.close()


def test_cli_status_stop_estop_clear_arm(daemon):
    path, _, _ = daemon

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "rigd.cli", *args, "--socket", str(path)],
                              capture_output=True, text=True, timeout=20)
    r = cli("estop")
    assert r.returncode == 0 and "e-stop" in r.stdout
    r = cli("clear-estop")
    assert r.returncode == 0 and "clear" in r.stdout
    r = cli("arm")
    assert r.returncode == 0 and "arm" in r.stdout
    r = cli("stop")
    assert r.returncode == 0 and "stop" in r.stdout
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "status", "--socket", str(path) + ".none"],
                       capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and "no rigd daemon there" in r.stderr


def test_after_a_trip_nothing_moves_until_an_explicit_arm(daemon):
    path, service, device = daemon
    rig = Rig.connect(socket=path)
    rig.settle(10.0, tolerance_frac=0.01, min_s=0.5, timeout_s=20)
    device.faults.tach_dropout.append(Window(device.time_s, 30.0))     # the tach goes dark
    with pytest.raises(RigError, match="tach"):
        rig.hold(10.0, 60.0)
    assert device.duty == 0
    with pytest.raises(RigError, match=r"tripped \(.*tach.*re-arm with `rigd arm` \(arm\)"):
        rig.hold(10.0, 1.0)
    device.faults.tach_dropout.clear()
    rig.arm()
    assert rig.hold(8.0, 1.0)["segments"][0]["setpoint_rad_s"] == 8.0
    samples = list(rig.telemetry(20))
    assert len(samples) == 20 and samples[-1]["setpoint_rad_s"] == 8.0
    rig.stop()
    rig.close()


LIVE_RUN = """
import sys, time
from rigd.record.run_folder import RunFolder
f = RunFolder(sys.argv[1], "live", {})
print(f.path, flush=True)
time.sleep(60)
"""


def test_a_live_run_in_another_process_is_never_marked_interrupted(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", LIVE_RUN, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        live = proc.stdout.readline().strip()
        assert finalize_unfinished(tmp_path) == []                        # it holds its lock
        assert json.loads(open(f"{live}/run.json").read())["status"] == "running"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    new = RunFolder(tmp_path, "next", {})                                 # dead now: marked
    assert [str(p) for p in new.recovered] == [live]
    assert json.loads(open(f"{live}/run.json").read())["status"] == "interrupted"
    new.close("completed")
    assert finalize_unfinished(tmp_path) == []


def test_a_bad_value_is_refused_without_a_trip():
    rig = local_rig()
    with pytest.raises(RigError, match="speed_rad_s"):
        rig.hold(1e9, 1)
    assert "tripped" not in str(rig.status().get("tripped") or "")
    assert rig.hold(7.0, 0.3)["ok"]                  # the next good job runs: no re-arm needed
    rig.close()


def test_after_clear_estop_nothing_moves_until_arm():
    rig = local_rig()
    rig.hold(7.0, 0.3)
    rig.estop()
    rig.clear_estop()
    with pytest.raises(RigError, match="arm"):
        rig.hold(7.0, 0.3)
    rig.arm()
    assert rig.hold(7.0, 0.3)["ok"]
    rig.close()
