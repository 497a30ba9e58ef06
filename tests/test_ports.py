"""Finding the board: `rigd link list` and `--port auto`, against ptys served by the virtual
rig and against a fake list of USB ports; exclusive opens that wait out an Arduino reset."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import pytest
import serial
from fil_support import ServedDevice

from rigd.config import LinkConfig
from rigd.link import ports
from rigd.link.link import LinkError, RigLink
from rigd.sim_command import make_device


@pytest.fixture
def rig(tmp_path):
    served = []

    def serve(name="rig", version=None):
        device, _ = make_device(False, firmware_version=version)
        served.append(ServedDevice(device, tmp_path / name))
        return tmp_path / name
    yield serve
    for s in served:
        s.close()


def usb(device, vid=None, pid=None, serial_number=None, description=""):
    return SimpleNamespace(device=str(device), vid=vid, pid=pid, serial_number=serial_number,
                           description=description)


def rigd(*args, env=None):
    return subprocess.run([sys.executable, "-m", "rigd.cli", *args], capture_output=True, text=True, env=env,
                          timeout=60)


@pytest.fixture(autouse=True)
def no_env_ports(monkeypatch):
    monkeypatch.delenv(ports.ENV_PORTS, raising=False)


def test_fake_usb_list_one_arduino_is_picked_without_opening_it(tmp_path):
    fake = [usb("/dev/ttyS0", description="n/a"),
            usb(tmp_path / "ttyACM0", 0x2341, 0x0043, "SN1", "Arduino Uno"),
            usb(tmp_path / "ttyUSB0", 0x067B, 0x2303, None, "PL2303 (not a rig board)")]
    assert ports.resolve("auto", comports=lambda: fake) == str(tmp_path / "ttyACM0")
    assert ports.resolve("/dev/ttyX", comports=lambda: fake) == "/dev/ttyX"


def test_fake_usb_list_without_a_board_lists_what_it_saw():
    fake = [usb("/dev/ttyS0"), usb("/dev/ttyUSB0", 0x067B, 0x2303, None, "PL2303")]
    with pytest.raises(ports.PortError) as err:
        ports.resolve("auto", comports=lambda: fake)
    assert "no rig board found" in str(err.value) and "/dev/ttyUSB0 067b:2303" in str(err.value)


def test_fake_usb_list_two_boards_for_flashing_is_an_error_naming_both():
    fake = [usb("/dev/ttyACM0", 0x2341, 0x0043, "SN1"), usb("/dev/ttyUSB0", 0x1A86, 0x7523, None)]
    with pytest.raises(ports.PortError) as err:
        ports.resolve("auto", purpose="board", comports=lambda: fake)
    assert "several boards" in str(err.value)
    assert "/dev/ttyACM0 2341:0043 serial SN1" in str(err.value) and "/dev/ttyUSB0 1a86:7523" in str(err.value)


def test_two_candidates_are_told_apart_by_their_heartbeat(rig, tmp_path, monkeypatch):
    the_rig = rig("rig")
    silent = tmp_path / "silent"                 # a pty nobody answers on: another board
    import pty
    master, slave = pty.openpty()
    silent.symlink_to(os.ttyname(slave))
    try:
        monkeypatch.setenv(ports.ENV_PORTS, os.pathsep.join([str(the_rig), str(silent)]))
        assert ports.resolve("auto", comports=lambda: [], timeout_s=1.5) == str(the_rig)
        two = rig("rig2")
        monkeypatch.setenv(ports.ENV_PORTS, os.pathsep.join([str(the_rig), str(two), str(silent)]))
        with pytest.raises(ports.PortError) as err:
            ports.resolve("auto", comports=lambda: [], timeout_s=1.5)
        text = str(err.value)
        assert "several rigs answer" in text and "rig firmware 0.2.0, dialect 2" in text and "silent" in text
    finally:
        os.close(master)
        os.close(slave)


def test_stable_udev_names_win_and_are_what_auto_returns(tmp_path, monkeypatch):
    dev = tmp_path / "ttyACM3"
    dev.touch()
    stable = tmp_path / "rigd"
    stable.symlink_to(dev)
    other = tmp_path / "ttyACM4"
    other.touch()
    monkeypatch.setattr(ports, "STABLE_GLOB", str(tmp_path / "rigd*"))
    fake = [usb(dev, 0x2341, 0x0043, "SN1"), usb(other, 0x2341, 0x0043, "SN2")]
    assert ports.resolve("auto", comports=lambda: fake) == str(stable)
    listed = ports.list_ports(lambda: fake)
    assert listed[0].links == [str(stable)] and listed[0].name == str(stable)


def test_rigd_link_list_shows_the_rig_on_a_pty(rig):
    port = rig()
    env = dict(os.environ, RIGD_PORTS=str(port))
    r = rigd("link", "list", "--json", env=env)
    assert r.returncode == 0, r.stderr
    (entry,) = [p for p in json.loads(r.stdout) if p["device"] == str(port)]
    assert entry["firmware"] == "0.2.0" and entry["dialect"] == 2
    r = rigd("link", "list", env=env)
    assert r.returncode == 0 and "firmware 0.2.0 (dialect 2)" in r.stdout
    r = rigd("link", "list", "--no-probe", env=env)
    assert r.returncode == 0 and str(port) in r.stdout and "firmware 0.2.0" not in r.stdout


def test_link_monitor_port_auto_uses_the_one_rig(rig):
    port = rig()
    r = rigd("link", "monitor", "--port", "auto", "--seconds", "0.5", "--json",
             env=dict(os.environ, RIGD_PORTS=str(port)))
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["firmware_version"] == "0.2.0"


def test_port_auto_with_nothing_is_one_line(tmp_path):
    r = rigd("link", "monitor", "--port", "auto", env=dict(os.environ, RIGD_PORTS=str(tmp_path / "none*")))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.startswith("rigd: error: --port auto: no rig board found")


def test_ports_open_exclusively(rig):
    port = rig()
    link = RigLink(LinkConfig(port=str(port))).open()
    try:
        with pytest.raises(serial.SerialException, match="busy: another program has it open"):
            RigLink(LinkConfig(port=str(port))).open()
        r = rigd("link", "monitor", "--port", str(port), "--seconds", "0.2")
        assert r.returncode == 1 and "busy" in r.stderr and "Traceback" not in r.stderr
    finally:
        link.close()


def test_open_writes_nothing_until_the_first_heartbeat(tmp_path):
    """An Arduino resets on open and its bootloader reads the first bytes as commands: the
    link must not write before the firmware has said HEARTBEAT."""
    import pty

    from rigd.link import rigd_mavlink as mav
    master, slave = pty.openpty()
    path = os.ttyname(slave)
    got = bytearray()
    stop = threading.Event()
    fw = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    hb = fw.heartbeat_encode(mav.MAV_TYPE_GENERIC, mav.MAV_AUTOPILOT_INVALID, 0, (2 << 24) | (0 << 16) | (2 << 8),
                             3).pack(fw)
    t_hb = []

    def board():                                   # "bootloader" for 0.4 s, then the firmware
        os.set_blocking(master, False)
        t0 = time.monotonic()
        while not stop.is_set():
            try:
                got.extend(os.read(master, 256))
            except (BlockingIOError, OSError):
                pass
            if time.monotonic() - t0 > 0.4 and not t_hb:
                t_hb.append(len(got))
                os.write(master, hb)
            time.sleep(0.005)
    thread = threading.Thread(target=board, daemon=True)
    thread.start()
    try:
        link = RigLink(LinkConfig(port=path, heartbeat_timeout_s=2)).open()
        link.send_command(mav.RIG_CMD_KEEPALIVE)
        time.sleep(0.1)
        link.close()
        assert t_hb and t_hb[0] == 0, "bytes were written into the bootloader"
        assert len(got) > 0
        with pytest.raises(LinkError, match="no HEARTBEAT within 0.3 s"):
            RigLink(LinkConfig(port=path, heartbeat_timeout_s=0.3)).open()
    finally:
        stop.set()
        thread.join(2)
        os.close(master)
        os.close(slave)
