"""Issue 23 item 6, setup that finishes: `rigd install service` prints the commands that follow
and will not install a unit that can only crash-loop; `rigd doctor` checks the udev rule, the
motor model and the unit; `rigd identify` shows its progress and answers in words.

Before: install printed one "now:" line to stderr (nothing under --root) and wrote a unit whose
model did not exist (it then restarted every 5 s forever); doctor had none of these checks;
identify was silent for its whole staircase, then printed JSON and never named the file."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rigd import doctor
from rigd.control.model import MotorModel

RIGD = [sys.executable, "-m", "rigd.cli"]
GOOD = MotorModel(a_duty_per_rad_s=0.0196, b_duty=0.0376, tau_s=0.203)


def rigd(*args, env=None, timeout=60):
    return subprocess.run([*RIGD, *map(str, args)], capture_output=True, text=True, env=env, timeout=timeout)


@pytest.fixture
def home(tmp_path):
    """A HOME and XDG config dir in tmp: a live `install service --user` writes only there."""
    h = tmp_path / "home"
    (h / ".config" / "rigd").mkdir(parents=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith("XDG_") and k != "RIGD_PORTS"}
    env.update(HOME=str(h), XDG_CONFIG_HOME=str(h / ".config"))
    return h, env


def no_traceback(r):
    assert "Traceback" not in r.stderr, r.stderr


# ------------------------------------------------------------------------ install service
def test_user_install_prints_the_commands_that_follow(home):
    h, env = home
    (h / ".config/rigd/motor.toml").write_text(GOOD.to_toml())
    r = rigd("install", "service", "--user", env=env)
    no_traceback(r)
    assert r.returncode == 0, r.stderr
    assert (h / ".config/systemd/user/rigd.service").is_file()
    commands = [line.split("#")[0].strip() for line in r.stdout.splitlines()[1:]]
    assert commands == ["systemctl --user daemon-reload", "systemctl --user enable --now rigd",
                        "journalctl --user -u rigd -f", "rigd status", "sudo loginctl enable-linger $USER"]
    assert "warning" not in r.stderr


def test_system_install_prints_the_system_commands(tmp_path, home):
    _, env = home
    root = tmp_path / "root"
    (root / "etc/rigd").mkdir(parents=True)
    (root / "etc/rigd/motor.toml").write_text(GOOD.to_toml())
    r = rigd("install", "service", "--root", root, "--as-user", "daemon", env=env)
    assert r.returncode == 0, r.stderr
    assert "nothing is installed" in r.stdout.splitlines()[0]          # --root is a preview
    commands = [line.split("#")[0].strip() for line in r.stdout.splitlines()[1:]]
    assert commands == ["sudo systemctl daemon-reload", "sudo systemctl enable --now rigd",
                        "sudo journalctl -u rigd -f", "rigd status --socket /run/rigd/rigd.sock"]
    assert "as daemon" in r.stdout and "warning" not in r.stderr


def test_a_live_install_refuses_a_unit_whose_model_is_missing(home):
    h, env = home
    model = h / ".config/rigd/motor.toml"
    r = rigd("install", "service", "--user", env=env)
    no_traceback(r)
    assert r.returncode == 1
    (line,) = r.stderr.strip().splitlines()
    assert f"{model}: no such file" in line and "restart every 5 s" in line and "--force" in line
    assert f"rigd identify --port auto -o {model}" in line
    assert not (h / ".config/systemd/user/rigd.service").exists()


def test_force_installs_it_with_a_warning_and_identify_first(home):
    h, env = home
    model = h / ".config/rigd/motor.toml"
    r = rigd("install", "service", "--user", "--force", env=env)
    assert r.returncode == 0, r.stderr
    assert (h / ".config/systemd/user/rigd.service").is_file()
    (warning,) = [line for line in r.stderr.splitlines() if "warning" in line]
    assert f"{model}: no such file" in warning
    assert r.stdout.splitlines()[1].split("#")[0].strip() == f"rigd identify --port auto -o {model}"


def test_a_model_that_does_not_parse_is_refused_naming_the_field(home, tmp_path):
    h, env = home
    bad = tmp_path / "bad.toml"
    bad.write_text("[model]\na_duty_per_rad_s = -1\nb_duty = 0.03\ntau_s = 0.2\n")
    r = rigd("install", "service", "--user", "--model", bad, env=env)
    no_traceback(r)
    assert r.returncode == 1
    (line,) = r.stderr.strip().splitlines()
    assert f"{bad}: a_duty_per_rad_s: Input should be greater than 0" in line


def test_a_preview_under_root_warns_in_one_line_naming_the_model(tmp_path, home):
    _, env = home
    root = tmp_path / "root"
    r = rigd("install", "service", "--root", root, "--as-user", "daemon", env=env)
    assert r.returncode == 0, r.stderr
    (warning,) = [line for line in r.stderr.splitlines() if "warning" in line]
    assert f"{root}/etc/rigd/motor.toml: no such file" in warning and "every 5 s" in warning


def test_a_relative_model_is_written_as_an_absolute_path(home, tmp_path):
    """A unit's relative path is read from the service manager's folder, not the installer's."""
    h, env = home
    (tmp_path / "m.toml").write_text(GOOD.to_toml())
    r = subprocess.run([*RIGD, "install", "service", "--user", "--model", "m.toml"], capture_output=True,
                       text=True, env=env, cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    assert f"--model {tmp_path / 'm.toml'}" in (h / ".config/systemd/user/rigd.service").read_text()


# ------------------------------------------------------------------------ doctor
def test_doctor_checks_the_motor_model(tmp_path):
    good, bad = tmp_path / "good.toml", tmp_path / "bad.toml"
    good.write_text(GOOD.to_toml())
    bad.write_text("[model]\nb_duty = 0.03\n")
    c = doctor.check_model(str(good), units=[])
    assert c.status == doctor.PASS and str(good) in c.detail and "tau 0.203 s" in c.detail
    c = doctor.check_model(str(bad), units=[])
    assert c.status == doctor.FAIL and f"{bad}: a_duty_per_rad_s: Field required" == c.detail
    assert c.fix == f"rigd identify --port auto -o {bad}"
    c = doctor.check_model(str(tmp_path / "none.toml"), units=[])
    assert c.status == doctor.FAIL and c.detail.endswith("none.toml: no such file")


def test_doctor_checks_the_model_the_installed_unit_names(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    unit = tmp_path / "rigd.service"
    from rigd.install import service_unit
    unit.write_text(service_unit(True, rigd=[sys.executable]))       # --model %E/rigd/motor.toml
    read = doctor.read_unit(unit, user=True)
    assert read.program == sys.executable and read.model == str(tmp_path / "cfg/rigd/motor.toml")
    c = doctor.check_model(None, units=[read])
    assert c.status == doctor.FAIL and c.detail == f"{tmp_path}/cfg/rigd/motor.toml: no such file"


def _fake_systemctl(tmp_path, enabled: str, active: str) -> str:
    script = tmp_path / "systemctl"
    script.write_text(f'#!/bin/sh\ncase "$*" in *is-enabled*) echo {enabled};; *is-active*) echo {active};; esac\n')
    script.chmod(0o755)
    return str(script)


def test_doctor_checks_the_installed_unit(tmp_path):
    model = tmp_path / "motor.toml"
    model.write_text(GOOD.to_toml())
    unit = doctor.Unit(tmp_path / "rigd.service", True, sys.executable, str(model))
    c = doctor.check_unit(unit, _fake_systemctl(tmp_path, "enabled", "active"))
    assert c.status == doctor.PASS and c.detail.endswith("; enabled, active"), c
    c = doctor.check_unit(unit, _fake_systemctl(tmp_path, "enabled", "activating"))   # restarting
    assert c.status == doctor.FAIL and "journalctl --user -u rigd" in c.fix
    c = doctor.check_unit(unit, _fake_systemctl(tmp_path, "disabled", "inactive"))
    assert c.status == doctor.WARN and "enable --now rigd" in c.fix
    missing = doctor.Unit(unit.path, True, str(tmp_path / "no-rigd"), str(model))
    c = doctor.check_unit(missing, None)
    assert c.status == doctor.FAIL and f"its program {tmp_path}/no-rigd is not there" in c.detail
    no_model = doctor.Unit(unit.path, True, sys.executable, str(tmp_path / "none.toml"))
    c = doctor.check_unit(no_model, None)
    assert c.status == doctor.FAIL and "none.toml: no such file" in c.detail and "every 5 s" in c.detail


def test_doctor_says_not_checked_where_systemd_cannot_be_asked(tmp_path):
    model = tmp_path / "motor.toml"
    model.write_text(GOOD.to_toml())
    unit = doctor.Unit(tmp_path / "rigd.service", False, sys.executable, str(model))
    for systemctl in (None, _fake_systemctl(tmp_path, "", "")):     # absent; no manager to answer
        c = doctor.check_unit(unit, systemctl)
        assert c.status == doctor.WARN and "not checked" in c.detail, c
    assert doctor.check_units(None, units=[])[0].status == doctor.WARN


def test_doctor_checks_the_udev_rule(tmp_path):
    from rigd.install import udev_rule
    rule, dev = tmp_path / "99-rigd.rules", tmp_path / "dev"
    dev.mkdir()
    c = doctor.check_udev(rule, dev)
    assert c.status == doctor.WARN and "not installed" in c.detail and "rigd install udev" in c.fix
    rule.write_text(udev_rule("SN123", "2341", "0043"))
    c = doctor.check_udev(rule, dev)
    assert c.status == doctor.WARN and "board SN123" in c.detail and "absent" in c.detail
    (dev / "ttyACM0").touch()
    (dev / "rigd").symlink_to(dev / "ttyACM0")
    c = doctor.check_udev(rule, dev)
    assert c.status == doctor.PASS and f"{dev}/rigd ({dev}/ttyACM0)" in c.detail
    rule.write_text('SUBSYSTEM=="tty", MODE="0666"\n')
    assert doctor.check_udev(rule, dev).status == doctor.FAIL


def test_doctor_end_to_end_fails_on_a_forced_unit_without_its_model(home):
    h, env = home
    assert rigd("install", "service", "--user", "--force", env=env).returncode == 0
    env["RIGD_PORTS"] = str(h / "none*")
    r = rigd("doctor", "--json", env=env)
    no_traceback(r)
    checks = {c["name"]: c for c in json.loads(r.stdout)["checks"]}
    assert r.returncode == 1
    assert checks["motor model"]["status"] == "FAIL" and "motor.toml: no such file" in checks["motor model"]["detail"]
    assert checks["service unit"]["status"] == "FAIL" and "every 5 s" in checks["service unit"]["detail"]
    assert "udev rule" in checks


# ------------------------------------------------------------------------ identify
@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    """One `rigd identify --sim` in words, its stderr read as it comes: (lines seen while it
    still ran, all stderr, stdout, exit code, output path)."""
    out = tmp_path_factory.mktemp("identify") / "motor.toml"
    proc = subprocess.Popen([*RIGD, "identify", "--sim", "-o", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    live, err = [], []
    for line in proc.stderr:
        err.append(line)
        if proc.poll() is None:
            live.append(line)
    stdout = proc.stdout.read()
    proc.wait(timeout=120)
    return live, "".join(err), stdout, proc.returncode, out


def test_identify_shows_a_line_per_stair_as_it_happens(identified):
    live, err, _, code, _ = identified
    assert code == 0, err
    stairs = [line for line in err.splitlines() if line.startswith("rigd identify: stair ")]
    assert [s.split()[3] for s in stairs] == [f"{i}/7:" for i in range(1, 8)]
    assert all("rad/s" in s for s in stairs)
    assert any("stair 1/7" in line for line in live)      # seen before identify was done
    assert err.splitlines()[0].startswith("rigd identify: probing")


def test_identify_answers_in_words_and_names_the_file(identified):
    _, err, stdout, code, out = identified
    assert code == 0, err
    lines = stdout.splitlines()
    assert lines[0].startswith("motor model: a ") and "tau" in lines[0]
    assert lines[-1] == f"wrote motor model to {out}"
    assert not stdout.lstrip().startswith("{")
    m = MotorModel.load(out)
    assert f"a {m.a_duty_per_rad_s:.4g} duty per rad/s" in lines[0]


def test_identify_json_only_with_json(tmp_path):
    out = tmp_path / "motor.toml"
    r = rigd("identify", "--sim", "-o", out, "--json", "-q", timeout=120)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["output"] == str(out) and len(doc["stairs"]) == 7
    assert r.stderr == ""                                 # -q: no progress
