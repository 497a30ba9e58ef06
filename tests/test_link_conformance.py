"""One conformance suite, run unchanged against the virtual rig and against the real
firmware in simavr: where they differ, one of them is wrong. Through the pty, with the
PC-side link rigd uses (rigd.link.RigLink), in real time."""
import runpy
import sys
import time

import pytest

from fil_support import ServedDevice, build_firmware_and_harness
from rigd.config import LinkConfig
from rigd.link import rigd_mavlink as mav
from rigd.link.link import FirmwareMismatch, RigLink
from rigd.link.tlog import register_with_pymavlink
from sim.faults import Faults
from sim.plant import MotorPlant, steady_speed

BACKENDS = ["virtual", "fil"]


@pytest.fixture(scope="module")
def built():
    build_firmware_and_harness()


def served(backend, link_path, faults=(), **virtual_kw) -> ServedDevice:
    f = Faults.parse(list(faults))
    if backend == "fil":
        from sim.fil.harness import FirmwareInTheLoop
        device = FirmwareInTheLoop(MotorPlant(), faults=f)
    else:
        from sim.virtual_rig import VirtualRig
        device = VirtualRig(MotorPlant(), faults=f, **virtual_kw)
    return ServedDevice(device, link_path, faults=f)


@pytest.fixture
def serve(built, tmp_path):
    made = []

    def start(backend, faults=(), **kw):
        s = served(backend, tmp_path / f"{backend}.pty", faults, **kw)
        made.append(s)
        return tmp_path / f"{backend}.pty"
    yield start
    for s in made:
        s.close()


def open_link(port, tmp_path, **kw):
    return RigLink(LinkConfig(port=str(port), tlog=str(tmp_path / "link.tlog"), **kw)).open()


def wait_mcu(link, seconds):
    """Let `seconds` of MCU time pass, keeping the command watchdog fed."""
    t_end = link.telemetry.time_us + seconds * 1e6
    while link.telemetry.time_us < t_end:
        link.command(mav.RIG_CMD_KEEPALIVE)
        time.sleep(0.05)


@pytest.mark.parametrize("backend", BACKENDS)
def test_telemetry_rate_within_2_percent(serve, tmp_path, backend):
    link = open_link(serve(backend), tmp_path)
    try:
        time.sleep(2.0)
        assert link.stats.telemetry_hz() == pytest.approx(100.0, rel=0.02)
        value, result = link.param_set(mav.RIG_PARAM_TELEMETRY_HZ, 50)
        assert (value, result) == (50, mav.RIG_RESULT_OK)
        link.stats.telemetry_times_us.clear()
        time.sleep(1.5)
        assert link.stats.telemetry_hz() == pytest.approx(50.0, rel=0.02)
        assert link.firmware_version == "0.1.0"
    finally:
        link.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_commands_are_acknowledged_and_drive_the_motor(serve, tmp_path, backend):
    link = open_link(serve(backend), tmp_path)
    try:
        assert link.command(mav.RIG_CMD_SET_DUTY, 30000) == mav.RIG_RESULT_DENIED_DISARMED
        assert link.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK
        assert link.command(mav.RIG_CMD_SET_DUTY, 39321) == mav.RIG_RESULT_OK      # 60 %
        wait_mcu(link, 3.0)
        tel = link.telemetry
        assert tel.state == mav.RIG_STATE_ARMED and tel.duty == 39321
        speed = 4 * 3.141592653589793 / (tel.edge_period_ticks / 2e6) / 2      # one marker
        assert speed == pytest.approx(steady_speed(MotorPlant().motor, 0.6), rel=0.03)
        assert link.stats.failed_commands == 0 and len(link.stats.latency_s) >= 3
        assert link.command(mav.RIG_CMD_ESTOP) == mav.RIG_RESULT_OK
        assert link.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_DENIED_ESTOP
    finally:
        link.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_watchdog_disarms_a_silent_pc(serve, tmp_path, backend):
    link = open_link(serve(backend), tmp_path)
    try:
        link.command(mav.RIG_CMD_ARM)
        link.command(mav.RIG_CMD_SET_DUTY, 40000)
        time.sleep(0.6)
        tel = link.telemetry
        assert tel.state == mav.RIG_STATE_DISARMED and tel.faults & mav.RIG_FAULT_FAILSAFE and tel.duty == 0
    finally:
        link.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_percent_garbage_leaves_telemetry_flowing_and_every_loss_counted(serve, tmp_path, backend):
    link = open_link(serve(backend, ["garbage=0.01"]), tmp_path, heartbeat_timeout_s=6)
    try:
        first = link.telemetry.time_us
        frames0, gaps0 = link.stats.frames, link.stats.seq_gaps
        time.sleep(3.0)
        last = link.telemetry.time_us
        received = link.stats.frames - frames0
        lost = link.stats.seq_gaps - gaps0
        sent = round((last - first) / 1e4) + round((last - first) / 1e6)   # 100 Hz + heartbeat
        assert received > 0.5 * sent                       # still flowing
        assert abs(received + lost - sent) <= 3             # each frame arrived or is counted lost
        assert link.stats.bad_crc > 0
        assert link.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK   # retries get through
    finally:
        link.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_unplug_for_2_s_is_survived(serve, tmp_path, backend):
    port = serve(backend, ["unplug=1.5:2.0"])
    link = open_link(port, tmp_path)
    try:
        while link.telemetry.time_us < 1_400_000:
            time.sleep(0.01)
        before = link.stats.frames
        while port.exists():
            time.sleep(0.005)
        while not port.exists():
            time.sleep(0.005)
        returned = time.monotonic()
        while link.stats.reconnects < 1 or link.telemetry.time_us < 3_500_000:
            assert time.monotonic() - returned < 1.0, "no telemetry within 1 s of the device's return"
            time.sleep(0.005)
        assert link.stats.reconnects == 1
        assert link.command(mav.RIG_CMD_KEEPALIVE) == mav.RIG_RESULT_OK
    finally:
        link.close()
    # nothing from before the unplug is missing from the tlog
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(tmp_path / "link.tlog"), dialect=register_with_pymavlink())
    logged = 0
    while log.recv_match() is not None:
        logged += 1
    assert logged >= before + link.stats.commands


def test_wrong_firmware_version_is_refused(serve, tmp_path):
    with pytest.raises(FirmwareMismatch, match=r"firmware 3\.0\.0 is not accepted.*make -C firmware flash"):
        open_link(serve("virtual", firmware_version=(3, 0, 0)), tmp_path)


def test_wrong_dialect_is_refused(serve, tmp_path):
    with pytest.raises(FirmwareMismatch, match=r"dialect version 2"):
        open_link(serve("virtual", dialect_version=2), tmp_path)


def test_tlog_reads_with_mavlogdump(serve, tmp_path, capsys):
    link = open_link(serve("virtual"), tmp_path)
    link.command(mav.RIG_CMD_ARM)
    time.sleep(0.3)
    link.close()
    argv = sys.argv
    sys.argv = ["mavlogdump.py", "--dialect", register_with_pymavlink(), "--types", "RIG_ACK,RIG_COMMAND,HEARTBEAT",
                str(tmp_path / "link.tlog")]
    try:
        runpy.run_module("pymavlink.tools.mavlogdump", run_name="__main__")
    except SystemExit:
        pass
    finally:
        sys.argv = argv
    out = capsys.readouterr().out
    assert "RIG_COMMAND" in out and "RIG_ACK" in out and "HEARTBEAT" in out


def test_monitor_contract(serve, tmp_path):
    import json
    import subprocess
    port = serve("virtual")
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "link", "monitor", "--port", str(port),
                        "--seconds", "1.5", "--json"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) >= {"firmware_version", "telemetry_hz", "frames", "bad_crc", "seq_gaps", "edges",
                        "reconnects"}
    assert out["firmware_version"] == "0.1.0" and out["frames"] > 100 and out["seq_gaps"] == 0
