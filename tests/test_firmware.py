"""The real firmware: host unit tests of its core, its budgets, and the ELF in simavr,
driven through the pty exactly as the PC will drive the rig, or in lockstep from the test
(DirectRig) where MCU time must be measured exactly or there is a lot of it."""
import random
import re
import subprocess
import sys
import time

import pytest

from fil_support import ROOT, DirectRig, RigPort, ScriptedPlant, ServedDevice, build_firmware_and_harness, make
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
    r = make("-s", "-C", str(ROOT / "firmware"), "host-test", f"PYTHON={sys.executable}")
    assert r.returncode == 0, r.stdout + r.stderr
    passed, failed = map(int, re.search(r"(\d+) passed, (\d+) failed", r.stdout).groups())
    assert failed == 0 and passed >= 40


@pytest.fixture
def direct(build_output):
    rigs = []

    def make(plant=None):
        rigs.append(DirectRig(plant))
        rigs[-1].step(0.02)
        return rigs[-1]
    yield make
    for r in rigs:
        r.close()


def test_flash_and_ram_within_budget(build_output, direct):
    flash, ram = map(int, re.search(r"flash (\d+) B of 16384, static RAM (\d+) B of 1024", build_output).groups())
    assert flash <= 16384 and ram <= 1024
    # stack margin after the deepest paths: commands, params, edges, failsafe, e-stop input
    rig = direct(ScriptedPlant([0.05 + 0.02 * k for k in range(20)]))
    assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK
    assert rig.command(mav.RIG_CMD_SET_DUTY, 40000) == mav.RIG_RESULT_OK
    assert rig.param(mav.RIG_PARAM_OVERSPEED_US, 5000) == (5000, mav.RIG_RESULT_OK)
    rig.step(0.5)                                              # edges; the watchdog expires
    assert rig.tel.state == mav.RIG_STATE_FAILSAFE
    rig.fil.set_estop_input(True)
    rig.step(0.01)
    free, result = rig.param(mav.RIG_PARAM_STACK_FREE)
    print(f"flash {flash} B of 16384, static RAM {ram} B of 1024, stack never touched {free} B")
    assert result == mav.RIG_RESULT_OK and free > 100 and ram + free <= 2048


def test_heartbeat_carries_version_and_telemetry_runs_at_100_hz(rig):
    hb = rig.wait_for("HEARTBEAT", timeout=3)
    assert hb.custom_mode >> 24 == mav.RIG_DIALECT_VERSION_CURRENT
    assert hb.custom_mode & 0xFFFFFF == 0x000200          # firmware 0.2.0
    tel = rig.telemetry(rig.pump(1.0))
    dts = [b.time_us - a.time_us for a, b in zip(tel, tel[1:])]
    assert len(dts) > 50
    assert sum(dts) / len(dts) == pytest.approx(10_000, rel=0.02)
    assert tel[-1].state == mav.RIG_STATE_DISARMED and tel[-1].duty == 0
    assert tel[-1].reset_cause == 1 and tel[-1].faults == 0          # power-on, e-stop closed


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
    # pin level over the last ms: the 16-bit duty is dithered over 8-bit PWM periods, so one
    # 1 ms window is within ~0.5 % (the mean over 100 ms is exact to 1e-4)
    assert fil.duty == pytest.approx(expected, abs=6e-3)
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
    tel = rig.wait_for("RIG_TELEMETRY", lambda m: m.state == mav.RIG_STATE_FAILSAFE and m.duty == 0,
                       timeout=2)
    assert tel.faults & mav.RIG_FAULT_FAILSAFE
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
    assert tel.state == mav.RIG_STATE_FAILSAFE and tel.duty == 0     # at once, no ramp
    assert not tel.faults & mav.RIG_FAULT_FAILSAFE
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


# ---------------------------------------------------------------- issue 10, in lockstep

def _ms(us: int) -> float:
    return us / 1000


def test_set_duty_is_refused_during_and_after_the_failsafe_ramp_until_arm(direct):
    rig = direct()
    assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK
    assert rig.command(mav.RIG_CMD_SET_DUTY, 60000) == mav.RIG_RESULT_OK
    for _ in range(6):
        rig.step(0.05)
        assert rig.command(mav.RIG_CMD_KEEPALIVE) == mav.RIG_RESULT_OK
    last_cmd = rig.tel.time_us
    assert rig.fil.duty == pytest.approx(60000 / 65535, abs=6e-3)
    tel = rig.until(lambda m: m.state == mav.RIG_STATE_FAILSAFE, 0.4, "FAILSAFE")
    assert tel.faults & mav.RIG_FAULT_FAILSAFE and 0 < tel.duty < 60000
    assert 250_000 <= tel.time_us - last_cmd <= 262_000
    # commands keep coming during the ramp: every SET_DUTY refused, the duty keeps falling
    ramp = [(tel.time_us, tel.duty)]
    while rig.tel.duty > 0:
        assert rig.command(mav.RIG_CMD_SET_DUTY, 65535) == mav.RIG_RESULT_DENIED_FAILSAFE
        rig.step(0.005)
        ramp.append((rig.tel.time_us, rig.tel.duty))
        assert rig.tel.time_us - last_cmd < 250_000 + 100_000 + 12_000, "ramp longer than 100 ms"
    duties = [d for _, d in ramp]
    assert all(b <= a for a, b in zip(duties, duties[1:])) and len(set(duties)) > 5
    # the ramp follows the elapsed time from one expiry instant: 65535 per 100 ms (the
    # duty steps each whole ms, so each point dates the expiry to within ~1 ms)
    t_exp = [t - (60000 - d) * 100_000 / 65535 for t, d in ramp if 0 < d < 60000]
    assert len(t_exp) > 5 and max(t_exp) - min(t_exp) < 1_100, t_exp
    assert 249_000 <= min(t_exp) - last_cmd <= 262_000        # last command + 250 ms watchdog
    rig.step(0.002)
    assert rig.fil.duty == 0.0 and not rig.fil.register(0x2B) & 0x40  # output disabled
    # after the ramp: refused, held at zero, still FAILSAFE
    for _ in range(20):
        assert rig.command(mav.RIG_CMD_SET_DUTY, 65535) == mav.RIG_RESULT_DENIED_FAILSAFE
        assert rig.command(mav.RIG_CMD_KEEPALIVE) == mav.RIG_RESULT_OK
        rig.step(0.02)
        assert rig.fil.duty == 0.0 and rig.tel.state == mav.RIG_STATE_FAILSAFE and rig.tel.duty == 0
    assert rig.command(mav.RIG_CMD_DISARM) == mav.RIG_RESULT_OK
    rig.step(0.02)
    assert rig.tel.state == mav.RIG_STATE_FAILSAFE
    # only ARM leaves it
    assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK
    rig.step(0.01)
    assert rig.tel.state == mav.RIG_STATE_ARMED and not rig.tel.faults & mav.RIG_FAULT_FAILSAFE
    assert rig.command(mav.RIG_CMD_SET_DUTY, 30000) == mav.RIG_RESULT_OK
    rig.step(0.02)
    assert rig.fil.duty == pytest.approx(30000 / 65535, abs=6e-3) and rig.tel.duty == 30000


def test_estop_pin_stops_the_duty_within_1_ms_and_stays_latched(direct):
    rig = direct()
    assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK
    assert rig.command(mav.RIG_CMD_SET_DUTY, 40000) == mav.RIG_RESULT_OK
    latencies = []
    for k in range(5):                                        # the pin opens at various phases
        rig.step(0.013 + 0.0007 * k)
        assert rig.fil.duty > 0.5
        rig.fil.set_estop_input(True)
        opened = rig.fil.estop_changed_cycle
        rig.step(0.001)
        rig.step(0.001)
        enable_off = rig.fil.last_change_cycle("enable") - opened
        pwm_off = rig.fil.last_change_cycle("pwm") - opened
        assert 0 < enable_off < 16_000 and 0 < pwm_off < 16_000        # < 1 ms at 16 MHz
        assert not rig.fil.register(0xB0) & 0x80                        # COM2A1: OC2A disconnected
        assert not rig.fil.register(0x25) & 0x08 and not rig.fil.register(0x2B) & 0x40  # PB3, PD6 low
        latencies.append(max(enable_off, pwm_off) / 16)
        rig.step(0.01)
        tel = rig.tel
        assert tel.state == mav.RIG_STATE_ESTOP and tel.duty == 0 and rig.fil.duty == 0.0
        assert tel.faults & mav.RIG_FAULT_ESTOP and tel.faults & mav.RIG_FAULT_ESTOP_INPUT
        assert rig.command(mav.RIG_CMD_CLEAR_ESTOP) == mav.RIG_RESULT_DENIED_ESTOP
        assert rig.command(mav.RIG_CMD_SET_DUTY, 40000) == mav.RIG_RESULT_DENIED_ESTOP
        assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_DENIED_ESTOP
        rig.fil.set_estop_input(False)                         # the switch closes again
        rig.step(0.01)
        tel = rig.tel
        assert tel.state == mav.RIG_STATE_ESTOP and tel.faults & mav.RIG_FAULT_ESTOP   # latched
        assert not tel.faults & mav.RIG_FAULT_ESTOP_INPUT and rig.fil.duty == 0.0
        assert rig.command(mav.RIG_CMD_SET_DUTY, 40000) == mav.RIG_RESULT_DENIED_ESTOP
        assert rig.command(mav.RIG_CMD_CLEAR_ESTOP) == mav.RIG_RESULT_OK
        assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK
        assert rig.command(mav.RIG_CMD_SET_DUTY, 40000) == mav.RIG_RESULT_OK
        tel = rig.until(lambda m: m.state == mav.RIG_STATE_ARMED, 0.02, "ARMED")
        assert not tel.faults & mav.RIG_FAULT_ESTOP
    print(f"e-stop pin open -> duty off: {min(latencies):.0f}..{max(latencies):.0f} us of MCU time")
    # a glitch shorter than the debounce does nothing
    rig.fil.set_estop_input(True)
    rig.fil.run_cycles(1600)                                   # 100 us
    rig.fil.set_estop_input(False)
    rig.step(0.01)
    assert rig.tel.state == mav.RIG_STATE_ARMED and rig.fil.duty > 0.5


def test_direction_flip_at_speed_is_refused(direct):
    rig = direct()
    assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK
    assert rig.command(mav.RIG_CMD_SET_DUTY, 30000, direction=0) == mav.RIG_RESULT_OK
    rig.step(0.02)
    assert rig.command(mav.RIG_CMD_SET_DUTY, 30000, direction=1) == mav.RIG_RESULT_DENIED_DIRECTION
    assert rig.command(mav.RIG_CMD_SET_DUTY, 65535, direction=1) == mav.RIG_RESULT_DENIED_DIRECTION
    rig.step(0.02)
    assert (rig.tel.duty, rig.tel.direction) == (30000, 0)
    assert rig.fil.direction == 0 and rig.fil.duty == pytest.approx(30000 / 65535, abs=6e-3)
    assert rig.command(mav.RIG_CMD_SET_DUTY, 0, direction=0) == mav.RIG_RESULT_OK
    assert rig.command(mav.RIG_CMD_SET_DUTY, 20000, direction=1) == mav.RIG_RESULT_OK
    rig.step(0.02)
    assert (rig.tel.duty, rig.tel.direction) == (20000, 1) and rig.fil.direction == 1


def test_30_s_of_commands_after_failsafes_never_reset_the_mcu(direct):
    """The issue-10 failure on the ELF: SET_DUTY in the ramp restarted the motor, the ramp
    went stale, and a later expiry's catch-up loop tripped the 120 ms hardware watchdog."""
    rig = direct()
    expiries, k = 0, 0
    holds = (0.05, 0.3, 1.5, 0.12)
    while rig.tel.time_us < 30_000_000:
        assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK
        assert rig.command(mav.RIG_CMD_SET_DUTY, 65535) == mav.RIG_RESULT_OK
        for _ in range(3):                                     # driven a while
            rig.step(0.04)
            assert rig.command(mav.RIG_CMD_KEEPALIVE) == mav.RIG_RESULT_OK
        rig.step(0.26 + 0.05 * (k % 3))                         # a gap longer than the watchdog
        assert rig.tel.state == mav.RIG_STATE_FAILSAFE
        expiries += 1
        t_end = rig.tel.time_us + holds[k % len(holds)] * 1e6
        while rig.tel.time_us < t_end:                          # commands keep coming
            assert rig.command(mav.RIG_CMD_SET_DUTY, 65535) == mav.RIG_RESULT_DENIED_FAILSAFE
            assert rig.command(mav.RIG_CMD_KEEPALIVE) == mav.RIG_RESULT_OK
            rig.step(0.008)
        if k % 4 == 3:                                          # an expiry at duty 0 too
            assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK
            rig.step(0.3)
            assert rig.tel.state == mav.RIG_STATE_FAILSAFE and rig.tel.duty == 0
        k += 1
    times = [m.time_us for m in rig.telemetry]
    assert all(b > a for a, b in zip(times, times[1:])), "MCU time went back: it reset"
    assert max(b - a for a, b in zip(times, times[1:])) < 20_000
    assert all(m.reset_cause == 1 and not m.faults & mav.RIG_FAULT_WDT_RESET for m in rig.telemetry)
    assert expiries >= 15


def test_reset_reads_external_and_boots_disarmed(direct):
    rig = direct()
    assert rig.param(mav.RIG_PARAM_TELEMETRY_HZ, 50) == (50, mav.RIG_RESULT_OK)
    assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK
    assert rig.command(mav.RIG_CMD_SET_DUTY, 30000) == mav.RIG_RESULT_OK
    rig.step(0.1)
    before = rig.tel
    assert before.reset_cause == 1 and before.state == mav.RIG_STATE_ARMED
    n = len(rig.telemetry)
    rig.fil.reset()
    rig.step(0.05)
    assert rig.fil.duty == 0.0
    after = rig.telemetry[n:]
    assert after and after[0].time_us < 15_000 < before.time_us         # its clock restarted
    assert all(m.reset_cause == 2 and m.state == mav.RIG_STATE_DISARMED and m.duty == 0 and
               not m.faults & mav.RIG_FAULT_WDT_RESET for m in after)
    assert rig.param(mav.RIG_PARAM_TELEMETRY_HZ) == (100, mav.RIG_RESULT_OK)   # defaults again
    assert rig.command(mav.RIG_CMD_SET_DUTY, 30000) == mav.RIG_RESULT_DENIED_DISARMED
    assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK
    assert rig.command(mav.RIG_CMD_SET_DUTY, 30000) == mav.RIG_RESULT_OK


def test_estop_input_open_through_a_reset_boots_into_estop(direct):
    rig = direct()
    rig.fil.set_estop_input(True)
    rig.fil.reset()
    rig.step(0.03)
    assert rig.tel.state == mav.RIG_STATE_ESTOP and rig.tel.reset_cause == 2
    assert rig.tel.faults & mav.RIG_FAULT_ESTOP_INPUT
    assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_DENIED_ESTOP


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


def test_the_firmware_trips_on_duty_without_tach_edges_on_its_own(direct):
    """Issue 21: the ELF, no host check involved: duty above break-away and no tach edge for
    TACH_LOSS_MS (2000 by default) is FAILSAFE with TACH_LOSS, duty 0, on the MCU's clock."""
    rig = direct()                                        # a plant that never makes an edge
    assert rig.param(mav.RIG_PARAM_TACH_LOSS_MS) == (2000, mav.RIG_RESULT_OK)
    assert rig.param(mav.RIG_PARAM_BREAKAWAY_DUTY, 11440) == (11440, mav.RIG_RESULT_OK)
    assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK
    assert rig.command(mav.RIG_CMD_SET_DUTY, 30000) == mav.RIG_RESULT_OK
    t0 = rig.until(lambda t: t.duty == 30000, 0.05, "duty applied").time_us
    tel = None
    for _ in range(30):                                   # keepalives every 100 ms
        assert rig.command(mav.RIG_CMD_KEEPALIVE) == mav.RIG_RESULT_OK
        rig.step(0.1)
        if rig.tel.state == mav.RIG_STATE_FAILSAFE:
            tel = rig.tel
            break
    assert tel is not None and tel.faults & mav.RIG_FAULT_TACH_LOSS and tel.duty == 0
    assert not tel.faults & mav.RIG_FAULT_FAILSAFE          # not the command watchdog
    trip = next(t for t in rig.telemetry if t.state == mav.RIG_STATE_FAILSAFE)
    print(f"firmware tach-loss trip {(trip.time_us - t0) / 1e6:.3f} s after the duty")
    assert 2.0 <= (trip.time_us - t0) / 1e6 <= 2.015
    assert rig.command(mav.RIG_CMD_ARM) == mav.RIG_RESULT_OK  # ARM clears it
    assert not rig.until(lambda t: t.state == mav.RIG_STATE_ARMED, 0.05, "armed").faults & mav.RIG_FAULT_TACH_LOSS
