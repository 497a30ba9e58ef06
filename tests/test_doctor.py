"""`rigd doctor`: passes on this machine (CI installs what it checks), and fails clearly
with a missing port or a firmware of the wrong version."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from fil_support import ServedDevice

from rigd import doctor
from rigd.sim_command import make_device


@pytest.fixture
def rig(tmp_path):
    served = []

    def serve(version=None, name="rig"):
        device, _ = make_device(False, firmware_version=version)
        served.append(ServedDevice(device, tmp_path / name))
        return tmp_path / name
    yield serve
    for s in served:
        s.close()


def run_doctor(*args, env=None):
    if env is None:                      # no $RIGD_PORTS of the caller's
        env = {k: v for k, v in os.environ.items() if k != "RIGD_PORTS"}
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "doctor", "--json", *args], capture_output=True,
                       text=True, env=env, timeout=60)
    assert "Traceback" not in r.stderr, r.stderr
    return r, {c["name"]: c for c in json.loads(r.stdout)["checks"]}


def test_doctor_passes_against_the_virtual_rig(rig, tmp_path):
    port = rig()
    r, checks = run_doctor("--port", str(port), "--runs-dir", str(tmp_path / "runs"))
    assert r.returncode == 0, json.dumps(checks, indent=2)
    for name in ("python", "packages", "compiled drag", "serial port", "firmware", "avr toolchain", "avrdude",
                 "disk for runs", "rerun viewer"):
        assert checks[name]["status"] == "pass", checks[name]
    assert "firmware 0.2.0, dialect 2" in checks["firmware"]["detail"]
    assert checks["clock"]["status"] in ("pass", "warn")
    assert checks["simavr harness"]["status"] in ("pass", "warn")


def test_doctor_without_a_board_warns_and_passes(tmp_path):
    env = dict(os.environ, RIGD_PORTS=str(tmp_path / "none*"))
    r, checks = run_doctor(env=env)
    assert checks["serial port"]["status"] == "warn" and "firmware" not in checks
    assert r.returncode == (1 if any(c["status"] == "FAIL" for c in checks.values()) else 0)


def test_doctor_fails_clearly_with_a_missing_port(tmp_path):
    r, checks = run_doctor("--port", str(tmp_path / "ttyACM0"))
    assert r.returncode == 1
    assert checks["serial port"]["status"] == "FAIL"
    assert "no such port" in checks["serial port"]["detail"] and "plug the board in" in checks["serial port"]["fix"]


def test_doctor_fails_clearly_with_a_wrong_firmware_version(rig):
    r, checks = run_doctor("--port", str(rig("0.1.0")))
    assert r.returncode == 1 and checks["serial port"]["status"] == "pass"
    fw = checks["firmware"]
    assert fw["status"] == "FAIL" and "firmware 0.1.0 is not accepted" in fw["detail"]
    assert fw["fix"].startswith("rigd flash --port")
    r, checks = run_doctor("--port", str(rig("0.2.9", name="rig2")))
    assert r.returncode == 1 and "source is 0.2.0" in checks["firmware"]["detail"]


def test_doctor_text_output_has_a_fix_under_each_failure(tmp_path):
    r = subprocess.run([sys.executable, "-m", "rigd.cli", "doctor", "--port", str(tmp_path / "nope")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    lines = r.stdout.splitlines()
    i = next(i for i, line in enumerate(lines) if line.startswith("FAIL  serial port"))
    assert lines[i + 1].strip().startswith("fix: plug the board in")
    assert lines[-1].startswith("rigd doctor: ") and "failed" in lines[-1]


def test_checks_that_fail_say_how_to_fix(monkeypatch, tmp_path):
    monkeypatch.setattr("shutil.which", lambda name: None)
    avr, dude = doctor.check_avr()
    assert avr.status == dude.status == doctor.FAIL
    assert "apt-get install gcc-avr" in avr.fix and "apt-get install avrdude" in dude.fix
    monkeypatch.setattr(doctor, "MIN_FREE_BYTES", 1 << 62)
    disk = doctor.check_disk(str(tmp_path))
    assert disk.status == doctor.FAIL and "--runs-dir" in disk.fix


def test_every_command_takes_v_and_q():
    import argparse

    from rigd.cli import build_parser
    parser = build_parser()

    def leaves(p, path=()):
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            yield path, p
        for a in subs:
            for name, child in a.choices.items():
                yield from leaves(child, path + (name,))
    count = 0
    for path, p in leaves(parser):
        opts = {s for a in p._actions for s in a.option_strings}
        assert {"-v", "-q"} <= opts, path
        count += 1
    assert count > 20
    assert parser.parse_args(["-v", "doctor"]).verbose == 1
    assert parser.parse_args(["doctor", "-vv"]).verbose == 2
    assert parser.parse_args(["install", "udev", "-q"]).quiet == 1


def test_logs_carry_journal_levels_under_systemd(tmp_path, monkeypatch):
    import logging

    from rigd import logs
    out = open(tmp_path / "journal", "w+")
    st = os.fstat(out.fileno())
    monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
    logs.setup(1, stream=out)
    try:
        logging.getLogger("rigd.test").info("hello")
        logging.getLogger("rigd.test").warning("careful")
        logging.getLogger("rigd.test").debug("hidden at -v")
    finally:
        logs.setup(0)
    out.seek(0)
    assert out.read().splitlines() == ["<6>rigd.test: hello", "<4>rigd.test: careful"]
    assert logs.level_for(-1) == logging.ERROR and logs.level_for(2) == logging.DEBUG
