"""`rigd flash` end to end with a fake avrdude on PATH (it records its arguments), the
"board" being the virtual rig on a pty; and each way it can fail, as one line."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import serial
from fil_support import ServedDevice

from rigd.flash import explain_avrdude
from rigd.sim_command import make_device

ROOT = Path(__file__).resolve().parents[1]

FAKE_AVRDUDE = """#!/bin/sh
printf '%s\\n' "$@" > "$AVRDUDE_ARGS"
printf '%s\\n' "$AVRDUDE_SAYS" >&2
exit ${AVRDUDE_EXIT:-0}
"""


@pytest.fixture
def rig(tmp_path):
    """serve(version=None) -> the pty path of a virtual rig claiming that firmware version."""
    served = []

    def serve(version=None, name="rig"):
        device, _ = make_device(False, firmware_version=version)
        link = tmp_path / name
        served.append(ServedDevice(device, link))
        return link
    yield serve
    for s in served:
        s.close()


@pytest.fixture
def fake_avrdude(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "avrdude").write_text(FAKE_AVRDUDE)
    (bin_dir / "avrdude").chmod(0o755)
    args_file = tmp_path / "avrdude.args"
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}", AVRDUDE_ARGS=str(args_file),
               AVRDUDE_SAYS="avrdude: 7888 bytes of flash verified")
    env.pop("RIGD_PORTS", None)
    return env, args_file


def flash(*args, env):
    return subprocess.run([sys.executable, "-m", "rigd.cli", "flash", *args], capture_output=True, text=True,
                          env=env, timeout=120)


def one_line_error(r) -> str:
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("rigd: error:")]
    assert len(errors) == 1, r.stderr
    return errors[0]


def test_flash_builds_flashes_and_confirms_the_version(rig, fake_avrdude):
    env, args_file = fake_avrdude
    port = rig()
    r = flash("--port", str(port), env=env)
    assert r.returncode == 0, r.stderr
    hexfile = ROOT / "firmware" / "build" / "rig.hex"
    assert hexfile.is_file()
    assert args_file.read_text().split("\n")[:-1] == [
        "-p", "m328p", "-c", "arduino", "-P", str(port), "-b", "115200", "-D", "-U", f"flash:w:{hexfile}:i"]
    assert f"{port}: firmware 0.2.0, dialect 2 running" in r.stdout


def test_flash_port_auto_finds_the_one_board(rig, fake_avrdude):
    env, args_file = fake_avrdude
    port = rig()
    env["RIGD_PORTS"] = str(port.parent / "ri*")
    r = flash("--no-build", "--baud", "57600", "-v", env=env)
    assert r.returncode == 0, r.stderr
    argv = args_file.read_text().split("\n")
    assert argv[argv.index("-P") + 1] == str(port) and argv[argv.index("-b") + 1] == "57600"


def test_flash_port_auto_with_two_boards_lists_them(rig, fake_avrdude):
    env, args_file = fake_avrdude
    a, b = rig(name="rig-a"), rig(name="rig-b")
    env["RIGD_PORTS"] = str(a.parent / "rig-*")
    line = one_line_error(flash("--no-build", env=env))
    assert "several boards" in line and str(a) in line and str(b) in line
    assert not args_file.exists()


def test_a_missing_avrdude_is_one_line(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "flash", "--port", "/dev/null"], capture_output=True,
                       text=True, env=dict(os.environ, PATH=str(empty)))
    assert "avrdude: not found: sudo apt-get install avrdude" in one_line_error(r)


def test_a_busy_port_is_one_line_and_avrdude_never_runs(rig, fake_avrdude):
    env, args_file = fake_avrdude
    port = rig()
    holder = serial.Serial(str(port), 250000, exclusive=True)     # e.g. a running `rigd serve`
    try:
        line = one_line_error(flash("--port", str(port), "--no-build", env=env))
    finally:
        holder.close()
    assert "busy: another program has it open" in line
    assert not args_file.exists()


def test_a_missing_port_is_one_line(fake_avrdude, tmp_path):
    env, _ = fake_avrdude
    line = one_line_error(flash("--port", str(tmp_path / "ttyACM9"), "--no-build", env=env))
    assert "no such port" in line


def test_a_wrong_board_is_one_line(rig, fake_avrdude):
    env, _ = fake_avrdude
    port = rig()
    env.update(AVRDUDE_EXIT="1", AVRDUDE_SAYS="avrdude: Device signature = 0x1e9587\n"
               "avrdude error: expected signature for ATmega328P is 1E 95 0F\n"
               "        double check chip or use -F to override this check")
    line = one_line_error(flash("--port", str(port), "--no-build", env=env))
    assert "wrong board: its chip signature is 0x1e9587" in line and "ATmega328P" in line


def test_a_board_answering_another_version_fails_clearly(rig, fake_avrdude):
    env, _ = fake_avrdude
    line = one_line_error(flash("--port", str(rig("0.1.0")), "--no-build", env=env))
    assert "flashed firmware 0.2.0 (dialect 2) but the board answers 0.1.0" in line and "make -C" not in line
    assert "this rigd accepts firmware 0.2 or newer" in line
    line = one_line_error(flash("--port", str(rig("0.2.7", name="rig2")), "--no-build", env=env))
    assert "flashed firmware 0.2.0 (dialect 2) but the board answers 0.2.7" in line


def test_a_silent_board_after_flashing_is_one_line(fake_avrdude, tmp_path):
    env, _ = fake_avrdude
    import pty
    master, slave = pty.openpty()
    try:
        line = one_line_error(flash("--port", os.ttyname(slave), "--no-build", "--timeout", "0.5", env=env))
    finally:
        os.close(master)
        os.close(slave)
    assert "flashed, but" in line and "no HEARTBEAT within 0.5 s" in line


@pytest.mark.parametrize("output, expect", [
    ("avrdude warning: attempt 10 of 10: not in sync: resp=0xfd\n"
     "avrdude error: unable to open programmer arduino on port /dev/ttyACM0", "bootloader did not answer"),
    ("avrdude: stk500_recv(): programmer is not responding", "bootloader did not answer"),
    ("avrdude error: cannot open port /dev/ttyACM0: Permission denied", "permission denied"),
    ("avrdude error: cannot open port /dev/ttyACM0: Device or resource busy", "busy"),
    ("avrdude: ser_open(): can't open device \"/dev/ttyACM0\": No such file or directory", "cannot open it"),
    ("avrdude: something new", "avrdude failed (exit 1): avrdude: something new"),
])
def test_avrdude_messages_become_one_line(output, expect):
    text = explain_avrdude("/dev/ttyACM0", 115200, 1, output)
    assert expect in text and "\n" not in text


def test_make_finds_the_projects_venv_on_its_own():
    venv_python = ROOT / ".venv" / "bin" / "python"
    if not venv_python.exists():
        pytest.skip("no .venv in the checkout")
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHON")}
    r = subprocess.run(["make", "-s", "-C", str(ROOT / "firmware"), "--eval", "rigd-show-python: ; @echo $(PYTHON)",
                        "rigd-show-python"], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "../.venv/bin/python"
