"""One conformance suite, run unchanged against the virtual rig and against the real
firmware in simavr: where they differ, one of them is wrong. Through the pty, with the
PC-side link rigd uses (rigd.link.RigLink), in real time."""
import runpy
import sys
import threading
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
R = mav


@pytest.fixture(scope="module")
def built():
    build_firmware_and_harness()


def make_device(backend, faults: Faults, **virtual_kw):
    if backend == "fil":
        from sim.fil.harness import FirmwareInTheLoop
        return FirmwareInTheLoop(MotorPlant(), faults=faults)
    from sim.virtual_rig import VirtualRig
    return VirtualRig(MotorPlant(), faults=faults, **virtual_kw)


class FastServed:
    """Served on a pty at `speed` times real time (ServedDevice is 1x)."""

    def __init__(self, device, link, faults, speed):
        from sim.pty_server import serve_pty
        self.device, self._stop = device, False
        self.thread = threading.Thread(target=serve_pty, args=(device, link), daemon=True,
                                       kwargs=dict(realtime=True, speed=speed, faults=faults,
                                                   stop=lambda: self._stop))
        self.thread.start()
        deadline = time.monotonic() + 5
        while not link.exists() and time.monotonic() < deadline:
            time.sleep(0.01)

    def close(self):
        self._stop = True
        self.thread.join(5)
        getattr(self.device, "close", lambda: None)()


@pytest.fixture
def serve(built, tmp_path):
    made = []

    def start(backend, faults=(), speed=1.0, **kw):
        f = Faults.parse(list(faults))
        link = tmp_path / f"{backend}.pty"
        device = make_device(backend, f, **kw)
        made.append(ServedDevice(device, link, faults=f) if speed == 1.0 else
                    FastServed(device, link, f, speed))
        return link
    yield start
    for s in made:
        s.close()


# waits for a moment of MCU time: simavr fell to ~45 % of real time under a 2-core CPU load
# (measured), so the wall-clock bound is wide; what is asserted is timed on the MCU's clock
MCU_WAIT_S = 10.0


def wait_until(pred, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, f"not within {timeout_s} s: {what}"
        time.sleep(0.001)


def open_link(port, tmp_path, on_telemetry=None, **kw):
    """Open, and wait for the first telemetry (a HEARTBEAT may come before it)."""
    link = RigLink(LinkConfig(port=str(port), tlog=str(tmp_path / "link.tlog"), **kw),
                   on_telemetry=on_telemetry).open()
    try:
        wait_until(lambda: link.telemetry is not None, 1.0, "first telemetry")
    except AssertionError:
        link.close()
        raise
    return link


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
        assert link.firmware_version == "0.2.0"
        assert link.telemetry.reset_cause == 1                   # power-on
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
def test_watchdog_stops_a_silent_pc_and_latches(serve, tmp_path, backend):
    link = open_link(serve(backend), tmp_path)
    try:
        link.command(mav.RIG_CMD_ARM)
        link.command(mav.RIG_CMD_SET_DUTY, 40000)
        time.sleep(0.6)
        tel = link.telemetry
        assert tel.state == mav.RIG_STATE_FAILSAFE and tel.faults & mav.RIG_FAULT_FAILSAFE and tel.duty == 0
    finally:
        link.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_set_duty_is_refused_during_and_after_the_failsafe_ramp_until_arm(serve, tmp_path, backend):
    tel = []
    link = open_link(serve(backend), tmp_path, on_telemetry=tel.append)
    try:
        assert link.command(R.RIG_CMD_ARM) == R.RIG_RESULT_OK
        assert link.command(R.RIG_CMD_SET_DUTY, 65535) == R.RIG_RESULT_OK    # a 100 ms ramp from full
        wait_until(lambda: link.telemetry.state == R.RIG_STATE_FAILSAFE, 1.0, "FAILSAFE after silence")
        assert link.command(R.RIG_CMD_SET_DUTY, 65535) == R.RIG_RESULT_DENIED_FAILSAFE
        seq = link.stats.commands & 0xFFFF
        n = len(tel)
        wait_until(lambda: any(m.last_cmd_seq == seq for m in tel[n:]), 1.0, "telemetry after the refusal")
        during = next(m for m in tel[n:] if m.last_cmd_seq == seq)
        assert during.state == R.RIG_STATE_FAILSAFE and during.duty > 0, "the refusal came after the ramp"
        time.sleep(0.2)                                                      # the ramp is over
        for _ in range(5):
            assert link.command(R.RIG_CMD_SET_DUTY, 30000) == R.RIG_RESULT_DENIED_FAILSAFE
        assert link.command(R.RIG_CMD_DISARM) == R.RIG_RESULT_OK           # FAILSAFE stays
        time.sleep(0.05)
        after = tel[n:]
        ramp = [m.duty for m in after]
        assert all(b <= a for a, b in zip(ramp, ramp[1:])), "the duty came back up in FAILSAFE"
        assert all(m.state == R.RIG_STATE_FAILSAFE and m.faults & R.RIG_FAULT_FAILSAFE for m in after)
        assert after[-1].duty == 0
        ramp_start = next(m for m in tel if m.state == R.RIG_STATE_FAILSAFE)
        assert ramp_start.duty > 0                                         # a ramp, not a step
        assert link.command(R.RIG_CMD_ARM) == R.RIG_RESULT_OK
        assert link.command(R.RIG_CMD_SET_DUTY, 30000) == R.RIG_RESULT_OK
        n = len(tel)
        wait_until(lambda: len(tel) > n + 1, 1.0, "telemetry after ARM")
        assert tel[-1].state == R.RIG_STATE_ARMED and tel[-1].duty == 30000
        assert not tel[-1].faults & R.RIG_FAULT_FAILSAFE
    finally:
        link.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_direction_flip_at_speed_is_refused(serve, tmp_path, backend):
    tel = []
    link = open_link(serve(backend), tmp_path, on_telemetry=tel.append)
    try:
        assert link.command(R.RIG_CMD_ARM) == R.RIG_RESULT_OK
        assert link.command(R.RIG_CMD_SET_DUTY, 30000, 0) == R.RIG_RESULT_OK
        assert link.command(R.RIG_CMD_SET_DUTY, 30000, 1) == R.RIG_RESULT_DENIED_DIRECTION
        assert link.command(R.RIG_CMD_SET_DUTY, 10000, 1) == R.RIG_RESULT_DENIED_DIRECTION
        assert link.command(R.RIG_CMD_SET_DUTY, 1000, 2) == R.RIG_RESULT_BAD_ARGUMENT
        n = len(tel)
        wait_until(lambda: len(tel) > n + 1, 1.0, "telemetry")
        assert (tel[-1].state, tel[-1].duty, tel[-1].direction) == (R.RIG_STATE_ARMED, 30000, 0)
        assert link.command(R.RIG_CMD_SET_DUTY, 0, 0) == R.RIG_RESULT_OK          # stop first
        assert link.command(R.RIG_CMD_SET_DUTY, 20000, 1) == R.RIG_RESULT_OK      # then reverse
        n = len(tel)
        wait_until(lambda: len(tel) > n + 1, 1.0, "telemetry")
        assert (tel[-1].duty, tel[-1].direction) == (20000, 1)
    finally:
        link.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_estop_input_latches_and_clear_is_refused_while_open(serve, tmp_path, backend):
    tel = []
    link = open_link(serve(backend, ["estop=2.0:0.5"]), tmp_path, on_telemetry=tel.append)
    try:
        assert link.telemetry.time_us < 1_800_000, "the link opened too late for the test"
        assert link.command(R.RIG_CMD_ARM) == R.RIG_RESULT_OK
        assert link.command(R.RIG_CMD_SET_DUTY, 30000) == R.RIG_RESULT_OK
        wait_until(lambda: link.command(R.RIG_CMD_KEEPALIVE) == 0 and
                   link.telemetry.time_us >= 2_100_000, MCU_WAIT_S, "e-stop input open")
        assert link.command(R.RIG_CMD_CLEAR_ESTOP) == R.RIG_RESULT_DENIED_ESTOP
        assert link.command(R.RIG_CMD_ARM) == R.RIG_RESULT_DENIED_ESTOP
        assert link.command(R.RIG_CMD_SET_DUTY, 30000) == R.RIG_RESULT_DENIED_ESTOP
        before = [m for m in tel if m.time_us < 2_000_000]
        assert before[-1].state == R.RIG_STATE_ARMED and before[-1].duty == 30000
        opened = [m for m in tel if 2_002_000 <= m.time_us < 2_500_000]      # within 1 ms + a slice
        assert opened and all(m.state == R.RIG_STATE_ESTOP and m.duty == 0 and
                              m.faults & R.RIG_FAULT_ESTOP_INPUT and m.faults & R.RIG_FAULT_ESTOP
                              for m in opened)
        wait_until(lambda: link.command(R.RIG_CMD_KEEPALIVE) == 0 and
                   link.telemetry.time_us >= 2_600_000, MCU_WAIT_S, "e-stop input closed again")
        closed = [m for m in tel if m.time_us >= 2_502_000]
        assert closed and all(m.state == R.RIG_STATE_ESTOP and not m.faults & R.RIG_FAULT_ESTOP_INPUT
                              and m.faults & R.RIG_FAULT_ESTOP for m in closed)      # still latched
        assert link.command(R.RIG_CMD_ARM) == R.RIG_RESULT_DENIED_ESTOP
        assert link.command(R.RIG_CMD_CLEAR_ESTOP) == R.RIG_RESULT_OK
        assert link.command(R.RIG_CMD_ARM) == R.RIG_RESULT_OK
        n = len(tel)
        wait_until(lambda: len(tel) > n + 1, 1.0, "telemetry")
        assert tel[-1].state == R.RIG_STATE_ARMED and not tel[-1].faults & R.RIG_FAULT_ESTOP
    finally:
        link.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_mcu_reset_sets_time_back_and_reports_an_external_reset(serve, tmp_path, backend):
    tel = []
    link = open_link(serve(backend, ["reset=2.0"]), tmp_path, on_telemetry=tel.append)
    try:
        assert link.telemetry.time_us < 1_800_000, "the link opened too late for the test"
        assert link.param_set(R.RIG_PARAM_TELEMETRY_HZ, 50) == (50, R.RIG_RESULT_OK)
        assert link.command(R.RIG_CMD_ARM) == R.RIG_RESULT_OK
        assert link.command(R.RIG_CMD_SET_DUTY, 30000) == R.RIG_RESULT_OK
        wait_until(lambda: link.command(R.RIG_CMD_KEEPALIVE) == 0 and
                   any(b.time_us < a.time_us for a, b in zip(tel, tel[1:])), MCU_WAIT_S, "time going back")
        k = next(i for i, (a, b) in enumerate(zip(tel, tel[1:])) if b.time_us < a.time_us)
        last, first = tel[k], tel[k + 1]
        assert last.time_us >= 1_970_000 and last.reset_cause == 1 and last.state == R.RIG_STATE_ARMED
        assert last.edge_count > 0
        assert first.time_us < 20_000 and first.reset_cause == 2
        assert first.state == R.RIG_STATE_DISARMED and first.duty == 0 and first.edge_count <= 1
        assert link.param_get(R.RIG_PARAM_TELEMETRY_HZ) == (100, R.RIG_RESULT_OK)    # defaults again
        assert link.command(R.RIG_CMD_SET_DUTY, 30000) == R.RIG_RESULT_DENIED_DISARMED
        time.sleep(0.3)
        assert all(b.time_us > a.time_us for a, b in zip(tel[k + 1:], tel[k + 2:]))   # only one reset
        assert all(m.reset_cause == 2 for m in tel[k + 1:])
    finally:
        link.close()


# the ELF's own 30 s soak is tests/test_firmware.py::test_30_s_of_commands_after_failsafes_never_reset_the_mcu
@pytest.mark.parametrize("backend", ["virtual"])
def test_30_s_of_commands_with_repeated_watchdog_expiries_never_reset_the_mcu(serve, tmp_path, backend):
    """The issue-10 failure: a SET_DUTY in the ramp restarted the motor, the ramp went stale
    and the next expiry's catch-up loop tripped the hardware watchdog. 30 s of MCU time at
    5x real time: expiries, commands during and after the ramp, long FAILSAFE holds, re-arms."""
    tel = []
    link = open_link(serve(backend, speed=5.0), tmp_path, on_telemetry=tel.append, ack_timeout_s=0.2)
    try:
        expiries = 0
        hold_s = (0.05, 0.3, 1.5)
        while link.telemetry.time_us < 30_000_000:
            assert link.command(R.RIG_CMD_ARM) == R.RIG_RESULT_OK
            assert link.command(R.RIG_CMD_SET_DUTY, 65535) in (R.RIG_RESULT_OK, R.RIG_RESULT_DENIED_FAILSAFE)
            seq = link.stats.commands & 0xFFFF
            wait_until(lambda: link.telemetry.last_cmd_seq == seq and
                       link.telemetry.state == R.RIG_STATE_FAILSAFE, 2.0, "FAILSAFE")
            expiries += 1
            t_end = link.telemetry.time_us + hold_s[expiries % 3] * 1e6
            while link.telemetry.time_us < t_end:                     # commands keep coming
                assert link.command(R.RIG_CMD_SET_DUTY, 65535) == R.RIG_RESULT_DENIED_FAILSAFE
                time.sleep(0.01)
        times = [m.time_us for m in tel]
        assert all(b > a for a, b in zip(times, times[1:])), "MCU time went back: it reset"
        assert max(b - a for a, b in zip(times, times[1:])) < 100_000
        assert all(m.reset_cause == 1 and not m.faults & R.RIG_FAULT_WDT_RESET for m in tel)
        assert expiries >= 20
    finally:
        link.close()


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_percent_garbage_leaves_telemetry_flowing_and_every_loss_counted(serve, tmp_path, backend):
    # a command and its ack cross ~40 bytes: ~1 in 3 tries is garbled, so allow 8 tries
    link = open_link(serve(backend, ["garbage=0.01"]), tmp_path, heartbeat_timeout_s=6, retries=8)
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
    with pytest.raises(FirmwareMismatch, match=r"firmware 3\.0\.0 is not accepted.*rigd flash --port"):
        open_link(serve("virtual", firmware_version=(3, 0, 0)), tmp_path)


def test_wrong_dialect_is_refused(serve, tmp_path):
    with pytest.raises(FirmwareMismatch, match=r"dialect version 1"):
        open_link(serve("virtual", dialect_version=1), tmp_path)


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
    assert out["firmware_version"] == "0.2.0" and out["frames"] > 100 and out["seq_gaps"] == 0
