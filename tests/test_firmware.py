"""The real firmware: host unit tests of its core, its budgets, and the ELF in simavr
driven through the pty exactly as the PC will drive the rig."""
import random
import re
import subprocess
import sys
import time

import pytest

from fil_support import ROOT, RigPort, ScriptedPlant, ServedDevice, build_firmware_and_harness
from rigd.link import rigd_mavlink as mav

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")


@pytest.fixture(scope="module")
def build_output():
    return build_firmware_and_harness()


@pytest.fixture
def rig(build_output, tmp_path, request):
    from sim.fil.harness import FirmwareInTheLoop
    plant = getattr(request, "param", None) or ScriptedPlant()
    served = ServedDevice(FirmwareInTheLoop(plant), tmp_path / "rig.pty")
    served.fil = served.device
    port = RigPort(served.link)
    port.plant, port.served = plant, served
    yield port
    port.close()
    served.close()


def test_host_unit_tests_of_the_core_pass(build_output):
    r = subprocess.run(["make", "-s", "-C", str(ROOT / "firmware"), "host-test", f"PYTHON={sys.executable}"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    passed, failed = map(int, re.search(r"(\d+) passed, (\d+) failed", r.stdout).groups())
    assert failed == 0 and passed >= 40


def test_flash_and_ram_within_budget(build_output):
    flash, ram = map(int, re.search(r"flash (\d+) B of 16384, static RAM (\d+) B of 1024", build_output).groups())
    assert flash <= 16384 and ram <= 1024


def test_heartbeat_carries_version_and_telemetry_runs_at_100_hz(rig):
    hb = rig.wait_for("HEARTBEAT", timeout=3)
    assert hb.custom_mode >> 24 == mav.RIG_DIALECT_VERSION_CURRENT
    assert hb.custom_mode & 0xFFFFFF == 0x000100          # firmware 0.1.0
    tel = rig.telemetry(rig.pump(1.0))
    dts = [b.time_us - a.time_us for a, b in zip(tel, tel[1:])]
    assert len(dts) > 50
    assert sum(dts) / len(dts) == pytest.approx(10_000, rel=0.02)
    assert tel[-1].state == mav.RIG_STATE_DISARMED and tel[-1].duty == 0


def test_commanded_duty_appears_at_the_pwm_register_and_pin(rig):
    rig.command(mav.RIG_CMD_ARM)
    seq = rig.command(mav.RIG_CMD_SET_DUTY, duty=40000)
    ack = rig.wait_for("RIG_ACK", lambda m: m.seq == seq, keepalive=True)
    assert ack.result == mav.RIG_RESULT_OK
    rig.pump(0.3, keepalive=True)
    fil = rig.served.fil
    ocr = fil.register(0xB3)
    expected = 40000 / 65535
    assert ocr in (int(expected * 256) - 1, int(expected * 256))   # dithered between two counts
    assert fil.duty == pytest.approx(expected, abs=2e-3)           # pin level over the last ms
    tel = rig.telemetry()[-1]
    assert tel.duty == 40000 and tel.state == mav.RIG_STATE_ARMED


EDGES = [0.8 + 0.0500005 * k for k in range(8)] + [1.2 + 0.0375 * k for k in range(1, 6)]


@pytest.mark.parametrize("rig", [ScriptedPlant(EDGES)], indirect=True)
def test_injected_edge_periods_come_back_exact(rig):
    """Each period to the 0.5 us tick: simavr delivers a pin change at the next
    instruction boundary (<= 4 cycles), which can move a capture by one tick."""
    tel = rig.wait_for("RIG_TELEMETRY", lambda m: m.edge_count >= 13, timeout=4)
    assert tel.edge_count == 13 and tel.rejected_edges == 0
    by_count = {m.edge_count: m for m in rig.telemetry()}
    stamps = [by_count[k].last_edge_ticks for k in sorted(by_count) if k >= 1]
    periods = [b - a for a, b in zip(stamps, stamps[1:])]
    expected = [round((b - a) * 2e6) for a, b in zip(EDGES, EDGES[1:])]
    assert len(periods) == 12
    assert all(abs(p - e) <= 1 for p, e in zip(periods, expected)), (periods, expected)
    assert stamps[-1] - stamps[0] == pytest.approx(round((EDGES[-1] - EDGES[0]) * 2e6), abs=1)
    assert abs(tel.edge_period_ticks - 75_000) <= 1                 # 37.5 ms, as reported


@pytest.mark.parametrize("rig", [ScriptedPlant([0.5, 0.5001, 0.6, 0.60005])], indirect=True)
def test_glitches_are_rejected_and_counted(rig):
    tel = rig.wait_for("RIG_TELEMETRY", lambda m: m.time_us > 700_000, timeout=4)
    assert tel.edge_count == 2 and tel.rejected_edges == 2         # 100 us and 50 us after
    assert abs(tel.edge_period_ticks - 200_000) <= 1


def test_watchdog_stops_the_motor_when_commands_stop(rig):
    rig.command(mav.RIG_CMD_ARM)
    rig.command(mav.RIG_CMD_SET_DUTY, duty=50000)
    rig.pump(0.3, keepalive=True)
    assert rig.served.fil.duty > 0.7
    silent_from = rig.telemetry()[-1].time_us
    tel = rig.wait_for("RIG_TELEMETRY", lambda m: m.state == mav.RIG_STATE_DISARMED, timeout=2)
    assert tel.faults & mav.RIG_FAULT_FAILSAFE and tel.duty == 0
    # 250 ms watchdog plus at most the 100 ms ramp (and the telemetry period)
    assert 250_000 <= tel.time_us - silent_from <= 380_000
    rig.pump(0.05)
    assert rig.served.fil.duty == 0.0


def test_estop_latches_until_cleared(rig):
    rig.command(mav.RIG_CMD_ARM)
    rig.command(mav.RIG_CMD_SET_DUTY, duty=30000)
    rig.pump(0.1, keepalive=True)
    rig.command(mav.RIG_CMD_ESTOP)
    rig.wait_for("RIG_TELEMETRY", lambda m: m.state == mav.RIG_STATE_ESTOP, keepalive=True)
    seq = rig.command(mav.RIG_CMD_ARM)
    assert rig.wait_for("RIG_ACK", lambda m: m.seq == seq).result == mav.RIG_RESULT_DENIED_ESTOP
    seq = rig.command(mav.RIG_CMD_SET_DUTY, duty=30000)
    assert rig.wait_for("RIG_ACK", lambda m: m.seq == seq).result == mav.RIG_RESULT_DENIED_ESTOP
    rig.pump(0.1, keepalive=True)
    assert rig.served.fil.duty == 0.0 and rig.telemetry()[-1].faults & mav.RIG_FAULT_ESTOP
    rig.command(mav.RIG_CMD_CLEAR_ESTOP)
    tel = rig.wait_for("RIG_TELEMETRY", lambda m: m.state == mav.RIG_STATE_DISARMED, keepalive=True)
    assert not tel.faults & mav.RIG_FAULT_ESTOP
    rig.command(mav.RIG_CMD_ARM)
    seq = rig.command(mav.RIG_CMD_SET_DUTY, duty=30000)
    assert rig.wait_for("RIG_ACK", lambda m: m.seq == seq, keepalive=True).result == mav.RIG_RESULT_OK


def test_garbage_and_truncated_frames_do_not_stop_telemetry(rig):
    rng = random.Random(7)
    before = rig.telemetry(rig.pump(0.3))[-1]
    good = rig.mav.rig_command_encode(0, 500, mav.RIG_CMD_KEEPALIVE, 0).pack(rig.mav)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    for _ in range(20):
        rig.port.write(bytes(rng.randrange(256) for _ in range(100)))
        rig.port.write(good[: rng.randrange(3, len(good) - 1)])   # truncated
        rig.port.write(bytes(bad_crc))
        rig.pump(0.01)
    tel = rig.telemetry(rig.pump(0.5))
    assert len(tel) > 30                                      # still ~100 Hz
    assert tel[-1].bad_frames >= before.bad_frames + 20
    seq = rig.command(mav.RIG_CMD_ARM)
    assert rig.wait_for("RIG_ACK", lambda m: m.seq == seq).result == mav.RIG_RESULT_OK


@pytest.mark.parametrize("rig", [ScriptedPlant([1.0 + 0.03 * k for k in range(12)] +
                                               [1.4 + 0.008 * k for k in range(1, 10)])], indirect=True)
def test_overspeed_trips_while_armed(rig):
    rig.send(rig.mav.rig_param_set_encode(10_000, mav.RIG_PARAM_OVERSPEED_US))
    rig.command(mav.RIG_CMD_ARM)
    rig.command(mav.RIG_CMD_SET_DUTY, duty=20000)
    tel = rig.wait_for("RIG_TELEMETRY", lambda m: m.faults & mav.RIG_FAULT_OVERSPEED, timeout=4, keepalive=True)
    assert tel.state == mav.RIG_STATE_DISARMED and tel.duty == 0
    assert tel.edge_period_ticks < 20_000                      # tripped on the first 8 ms period
    assert tel.time_us >= 1_400_000


def test_parameters_and_stack_high_water_mark(rig):
    rig.send(rig.mav.rig_param_set_encode(50, mav.RIG_PARAM_TELEMETRY_HZ))
    v = rig.wait_for("RIG_PARAM_VALUE", lambda m: m.param == mav.RIG_PARAM_TELEMETRY_HZ)
    assert v.result == mav.RIG_RESULT_OK and v.value == 50
    tel = rig.telemetry(rig.pump(0.6))[-10:]
    dts = [b.time_us - a.time_us for a, b in zip(tel, tel[1:])]
    assert sum(dts) / len(dts) == pytest.approx(20_000, rel=0.02)
    rig.send(rig.mav.rig_param_set_encode(3, mav.RIG_PARAM_WATCHDOG_MS))
    v = rig.wait_for("RIG_PARAM_VALUE", lambda m: m.param == mav.RIG_PARAM_WATCHDOG_MS)
    assert v.result == mav.RIG_RESULT_BAD_ARGUMENT and v.value == 250
    rig.send(rig.mav.rig_param_get_encode(mav.RIG_PARAM_STACK_FREE))
    free = rig.wait_for("RIG_PARAM_VALUE", lambda m: m.param == mav.RIG_PARAM_STACK_FREE).value
    print(f"stack never touched: {free} B of RAM")
    assert free > 100


def test_rigd_sim_fil_serves_the_pty(build_output, tmp_path):
    link = tmp_path / "cli.pty"
    proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "sim", "--fil", "--link", str(link),
                             "--realtime"], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 10
        while not link.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        port = RigPort(link)
        assert port.wait_for("HEARTBEAT", timeout=3).autopilot == mav.MAV_AUTOPILOT_INVALID
        port.close()
    finally:
        proc.terminate()
        proc.wait(5)
    assert proc.returncode == 0
    assert not link.exists()


def test_missing_elf_says_how_to_build_it(tmp_path):
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "sim", "--fil", "--link", str(tmp_path / "x"),
                        "--elf", str(tmp_path / "none.elf")], capture_output=True, text=True)
    assert r.returncode == 2
    assert "make -C firmware" in r.stderr
