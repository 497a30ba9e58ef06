"""The daemon: one job at a time, stop and e-stop preempt, a local control socket."""
import json
import os
import stat
import subprocess
import sys
import threading
import time

import pytest

from rigd.client import Rig, RigError
from rigd.control.loop import LoopSettings
from rigd.control.model import MotorModel
from rigd.service.daemon import Client, RigService, TcpControlServer, UnixControlServer
from rigd.service.runner import SimSession
from rigd.sim_command import make_device
from sim.faults import Window
from sim.plant import MotorParams


@pytest.fixture
def daemon(tmp_path):
    device, _ = make_device(False)
    session = SimSession(device, speedup=20.0)
    service = RigService(session, LoopSettings(model=MotorModel.from_plant_params(MotorParams())))
    path = tmp_path / "rigd.sock"
    server = UnixControlServer(path, service)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    loop = threading.Thread(target=service.run, daemon=True)
    loop.start()
    yield path, service, device
    service.shutdown()
    loop.join(5)
    server.shutdown()
    server.server_close()


def test_socket_is_owner_only_and_a_second_daemon_is_refused(daemon, tmp_path):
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
    rig.stop()
    time.sleep(0.2)
    assert rig.status()["armed"] is False and device.duty == 0
    rig.close()


def test_estop_preempts_a_running_job_and_latches(daemon):
    path, _, device = daemon
    rig = Rig.connect(socket=path)
    rig.settle(10.0, tolerance_frac=0.01, min_s=0.5, timeout_s=20)
    other = Rig.connect(socket=path)
    threading.Timer(0.3, other.estop).start()
    t0 = time.monotonic()
    with pytest.raises(RigError, match="preempted: estop"):
        rig.hold(10.0, 60.0)                       # 3 s of wall time at 20x: cut short
    assert time.monotonic() - t0 < 2.0
    st = rig.status()
    assert st["estop"] and not st["armed"] and device.duty == 0
    with pytest.raises(RigError, match="e-stop latched"):
        rig.hold(5.0, 1.0)
    rig._b.call("clear_estop")
    assert rig.hold(5.0, 1.0)["segments"][0]["setpoint_rad_s"] == 5.0
    rig.stop()
    rig.close()
    other.close()


def test_bad_requests_get_clear_errors(daemon):
    path, _, _ = daemon
    c = Client(path)
    assert "unknown command 'spin'" in c.call("spin")["error"]
    assert "to_rad_s" in c.call("ramp", to_rad_s=-1, duration_s=1)["error"]
    bad = c.call("run", schedule='name = "x"\n[[segment]]\nkind = "hold"\n')
    assert not bad["ok"] and "duration_s" in bad["error"]
    c.file.write(b"not json\n")
    c.file.flush()
    assert json.loads(c.file.readline())["error"] == "not JSON"
    c.close()


def test_tcp_listener_is_loopback_and_needs_the_token(daemon):
    _, service, _ = daemon
    tcp = TcpControlServer(0, service, token="s3cret")
    port = tcp.server_address[1]
    assert tcp.server_address[0] == "127.0.0.1"
    threading.Thread(target=tcp.serve_forever, daemon=True).start()
    try:
        assert Client(tcp=port).call("status")["error"] == "bad or missing token"
        assert Client(tcp=port, token="s3cret").call("status")["ok"] is True
    finally:
        tcp.shutdown()
        tcp.server_close()


def test_cli_status_and_stop(daemon):
    path, _, _ = daemon
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "status", "--socket", str(path)],
                       capture_output=True, text=True, timeout=20)
    assert r.returncode == 0 and json.loads(r.stdout)["ok"] is True
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "stop", "--socket", str(path)],
                       capture_output=True, text=True, timeout=20)
    assert r.returncode == 0
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "status", "--socket", str(path) + ".none"],
                       capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and "no rigd daemon there" in r.stderr


def test_after_a_trip_nothing_moves_until_an_explicit_arm(daemon):
    path, service, device = daemon
    rig = Rig.connect(socket=path)
    rig.settle(10.0, tolerance_frac=0.01, min_s=0.5, timeout_s=20)
    device.faults.tach_dropout.append(Window(device.time_s, 30.0))     # the tach goes dark
    with pytest.raises(RigError, match="tach lost while driven"):
        rig.hold(10.0, 60.0)
    assert device.duty == 0
    with pytest.raises(RigError, match=r"tripped \(tach lost.*send arm to re-arm"):
        rig.hold(10.0, 1.0)
    device.faults.tach_dropout.clear()
    rig.arm()
    assert rig.hold(8.0, 1.0)["segments"][0]["setpoint_rad_s"] == 8.0
    samples = list(rig.telemetry(20))
    assert len(samples) == 20 and samples[-1]["setpoint_rad_s"] == 8.0
    rig.stop()
    rig.close()


@pytest.mark.filterwarnings("ignore:RRD file has no footer")   # expected of a killed daemon
def test_kill_9_mid_run_leaves_a_readable_recording_and_the_next_start_finalizes(tmp_path):
    import signal
    from rerun.chunk import RrdReader
    sock, runs = tmp_path / "d.sock", tmp_path / "runs"
    cmd = [sys.executable, "-m", "rigd.cli", "serve", "--sim", "--speedup", "1", "--socket", str(sock),
           "--runs-dir", str(runs), "--serve-port", "9561"]
    first = subprocess.Popen(cmd, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 20
    while not sock.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    def long_job():
        try:
            Client(sock).call("hold", speed_rad_s=9.0, duration_s=60.0)
        except ConnectionError:
            pass                                   # the daemon dies under it: expected

    job = threading.Thread(target=long_job, daemon=True)
    job.start()
    time.sleep(3.0)
    os.kill(first.pid, signal.SIGKILL)
    first.wait()
    folder = next(runs.iterdir())
    assert json.loads((folder / "run.json").read_text())["status"] == "running"
    speeds = []
    for chunk in RrdReader(str(folder / "run.rrd")).stream():
        if chunk.entity_path == "/rig/speed_rad_s":
            speeds += chunk.to_record_batch().column("Scalars:scalars").to_pylist()
    assert len(speeds) > 150 and max(s[0] for s in speeds) > 8.0        # it was spinning, and we have it
    second = subprocess.Popen(cmd, stderr=subprocess.DEVNULL)         # the stale socket is replaced
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            if json.loads((folder / "run.json").read_text())["status"] == "interrupted":
                break
            time.sleep(0.1)
        assert json.loads((folder / "run.json").read_text())["status"] == "interrupted"
        while time.monotonic() < deadline:
            try:
                assert Client(sock).call("status")["ok"]
                break
            except OSError:
                time.sleep(0.1)
    finally:
        second.terminate()
        second.wait(10)
