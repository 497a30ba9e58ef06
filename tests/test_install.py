"""`rigd install udev|service`: what they write, only under --root, and that systemd and udev
accept it (systemd-analyze verify; udevadm verify where this udev has it, else a parser)."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rigd.install import service_unit, udev_rule


def rigd(*args, env=None, cwd=None):
    return subprocess.run([sys.executable, "-m", "rigd.cli", *args], capture_output=True, text=True,
                          env=env, cwd=cwd)


def isolated_env(tmp_path) -> dict:
    """HOME and XDG dirs in tmp: anything written outside --root would land there."""
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("XDG_")}
    env.update(HOME=str(home), XDG_CONFIG_HOME=str(home / ".config"))
    return env


def files_under(path: Path) -> list[Path]:
    return sorted(p for p in path.rglob("*") if p.is_file())


# ------------------------------------------------------------------------------- udev
MATCH_KEYS = {"SUBSYSTEM", "SUBSYSTEMS", "KERNEL", "KERNELS", "ATTRS", "ATTR", "ENV", "DRIVERS", "ACTION"}
ASSIGN_KEYS = {"SYMLINK", "GROUP", "MODE", "OWNER", "TAG", "ENV", "RUN"}
TOKEN = re.compile(r'\s*([A-Z]+)(\{[A-Za-z0-9_]+\})?\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(,|$)')


def parse_udev_rules(text: str) -> list[list[tuple]]:
    """A strict reader of the subset of udev(7) rule syntax rules may use: each line a
    comma-separated list of KEY[{attr}]OP"value", matches with == or !=, assignments with
    = += -= :=, at least one match and one assignment."""
    rules = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pos, items = 0, []
        while pos < len(line):
            m = TOKEN.match(line, pos)
            assert m, f"line {n}: cannot parse at column {pos}: {line[pos:]!r}"
            key, attr, op, value, _ = m.groups()
            if op in ("==", "!="):
                assert key in MATCH_KEYS, f"line {n}: {key} is not a match key"
            else:
                assert key in ASSIGN_KEYS, f"line {n}: {key} cannot be assigned"
            if key in ("ATTRS", "ATTR", "ENV"):
                assert attr, f"line {n}: {key} needs {{attribute}}"
            assert "\\" not in value
            items.append((key, attr, op, value))
            pos = m.end()
        assert any(op in ("==", "!=") for _, _, op, _ in items), f"line {n}: no match"
        assert any(op not in ("==", "!=") for _, _, op, _ in items), f"line {n}: assigns nothing"
        rules.append(items)
    return rules


def _udevadm_verify(path: Path):
    """udevadm verify (systemd >= 254) when installed; else None."""
    if shutil.which("udevadm") is None:
        return None
    if subprocess.run(["udevadm", "verify", "--help"], capture_output=True).returncode != 0:
        return None
    return subprocess.run(["udevadm", "verify", str(path)], capture_output=True, text=True)


def test_udev_rule_by_serial_is_well_formed(tmp_path):
    env = isolated_env(tmp_path)
    root = tmp_path / "root"
    r = rigd("install", "udev", "--root", str(root), "--serial", "75735353038351F0C1A1",
             "--vid", "2341", "--pid", "0043", env=env)
    assert r.returncode == 0, r.stderr
    assert files_under(root) == [root / "etc/udev/rules.d/99-rigd.rules"]
    assert files_under(tmp_path / "home") == []
    text = (root / "etc/udev/rules.d/99-rigd.rules").read_text()
    (rule,) = parse_udev_rules(text)
    assert ("ATTRS", "{serial}", "==", "75735353038351F0C1A1") in rule
    assert ("ATTRS", "{idVendor}", "==", "2341") in rule and ("ATTRS", "{idProduct}", "==", "0043") in rule
    assert ("SYMLINK", None, "+=", "rigd") in rule and ("GROUP", None, "=", "dialout") in rule
    assert ("MODE", None, "=", "0660") in rule
    verified = _udevadm_verify(root / "etc/udev/rules.d/99-rigd.rules")
    if verified is not None:
        assert verified.returncode == 0, verified.stdout + verified.stderr


def test_udev_rule_for_any_board_is_well_formed():
    rules = parse_udev_rules(udev_rule(None))
    assert len(rules) >= 4
    for rule in rules:
        assert ("SYMLINK", None, "+=", "rigd-%s{serial}") in rule
        assert any(k == "ATTRS" and a == "{idVendor}" for k, a, _, _ in rule)


def test_udev_refuses_values_that_would_break_the_rule(tmp_path):
    r = rigd("install", "udev", "--root", str(tmp_path), "--serial", 'ab", RUN+="/bin/sh')
    assert r.returncode == 2 and "not usable in a udev rule" in r.stderr
    assert files_under(tmp_path) == []


def test_udev_reads_the_serial_number_of_the_one_board(tmp_path, monkeypatch):
    from types import SimpleNamespace

    import rigd.link.ports as ports
    from rigd.install import cmd_udev
    dev = tmp_path / "ttyACM0"
    dev.touch()
    fake = [SimpleNamespace(device=str(dev), vid=0x2341, pid=0x0043, serial_number="SN123",
                            description="Arduino Uno")]
    monkeypatch.setattr("serial.tools.list_ports.comports", lambda: fake)
    monkeypatch.delenv(ports.ENV_PORTS, raising=False)
    args = SimpleNamespace(root=str(tmp_path / "root"), port="auto", serial=None, vid=None, pid=None,
                           group="dialout", any_board=False)
    assert cmd_udev(args) == 0
    text = (tmp_path / "root/etc/udev/rules.d/99-rigd.rules").read_text()
    assert 'ATTRS{serial}=="SN123"' in text and 'ATTRS{idVendor}=="2341"' in text


def test_udev_without_a_board_says_what_to_give(tmp_path):
    env = isolated_env(tmp_path)
    env["RIGD_PORTS"] = str(tmp_path / "none*")
    r = rigd("install", "udev", "--root", str(tmp_path / "root"), "--port", str(tmp_path / "nothing"), env=env)
    assert r.returncode == 2
    assert "--serial SN" in r.stderr and "Traceback" not in r.stderr


# ------------------------------------------------------------------------------- systemd
def _verify(unit: Path):
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    # verify exits 0 on some parse errors ("... ignoring"): count those as failures too
    bad = [line for line in (r.stdout + r.stderr).splitlines()
           if re.search(r"ignoring|Unknown|Failed|not executable|Invalid|Missing", line)]
    return r, bad


needs_systemd = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                   reason="systemd-analyze missing (Debian's systemd; .ci/run installs it)")


@needs_systemd
def test_system_unit_passes_systemd_analyze_verify(tmp_path):
    env = isolated_env(tmp_path)
    root = tmp_path / "root"
    r = rigd("install", "service", "--root", str(root), "--as-user", "daemon", env=env)
    assert r.returncode == 0, r.stderr
    unit = root / "etc/systemd/system/rigd.service"
    assert files_under(root) == [unit] and files_under(tmp_path / "home") == []
    text = unit.read_text()
    assert re.search(r"^ExecStart=/\S+ serve --port auto --model %E/rigd/motor.toml$", text, re.M)
    assert re.search(r"^ExecStop=-/\S+ stop$", text, re.M)
    for line in ("Restart=on-failure", "User=daemon", "SupplementaryGroups=dialout", "RuntimeDirectory=rigd",
                 "Environment=XDG_RUNTIME_DIR=%t/rigd", "WantedBy=multi-user.target"):
        assert line in text.splitlines()
    done, bad = _verify(unit)
    assert done.returncode == 0 and not bad, done.stdout + done.stderr


@needs_systemd
def test_user_unit_lands_in_the_xdg_config_dir_under_root(tmp_path):
    env = isolated_env(tmp_path)
    root = tmp_path / "root"
    r = rigd("install", "service", "--user", "--root", str(root), "--port", "/dev/rigd", env=env)
    assert r.returncode == 0, r.stderr
    unit = root / str(tmp_path / "home/.config/systemd/user/rigd.service").lstrip("/")
    assert files_under(root) == [unit] and files_under(tmp_path / "home") == []
    text = unit.read_text()
    assert "serve --port /dev/rigd --model %E/rigd/motor.toml" in text
    assert "WantedBy=default.target" in text and "User=" not in text
    done, bad = _verify(unit)
    assert done.returncode == 0 and not bad, done.stdout + done.stderr


@needs_systemd
def test_the_verifier_does_catch_a_broken_unit(tmp_path):
    text = service_unit(False, as_user="daemon").replace("Restart=on-failure", "Restart=sometimes")
    (tmp_path / "rigd.service").write_text(text.replace("ExecStart=/", "ExecStart=/nonexistent/"))
    done, bad = _verify(tmp_path / "rigd.service")
    assert bad


def test_system_unit_refuses_to_run_as_root_unless_told(tmp_path, monkeypatch):
    from types import SimpleNamespace

    from rigd.config import ConfigError
    from rigd.install import cmd_service
    monkeypatch.delenv("SUDO_USER", raising=False)
    monkeypatch.setattr("getpass.getuser", lambda: "root")
    args = SimpleNamespace(user=False, as_user=None, root=str(tmp_path), port="auto", model=None,
                           group="dialout", rigd=None)
    with pytest.raises(ConfigError, match="--as-user"):
        cmd_service(args)
    assert files_under(tmp_path) == []


def test_paths_with_percent_and_spaces_are_quoted_for_systemd():
    text = service_unit(True, port="/dev/serial/by-id/usb-Arduino 100%", rigd=["/opt/my rigd/bin/rigd"])
    assert "ExecStart='/opt/my rigd/bin/rigd' serve --port '/dev/serial/by-id/usb-Arduino 100%%'" in text


def test_install_into_a_read_only_root_is_one_line(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as root: a read-only folder is writable")
        r = rigd("install", "udev", "--root", str(ro), "--serial", "SN1")
        assert r.returncode == 2 and "permission denied" in r.stderr and "Traceback" not in r.stderr
    finally:
        ro.chmod(0o700)


def test_serve_reads_the_xdg_config_file_by_default(tmp_path):
    """The unit passes no --config: `rigd serve` must find ~/.config/rigd/rigd.toml itself
    (a bad key there is refused naming that file, before anything opens)."""
    env = isolated_env(tmp_path)
    cfg = tmp_path / "home" / ".config" / "rigd" / "rigd.toml"
    cfg.parent.mkdir(parents=True)
    cfg.write_text("[control]\nno_such_key = 1\n")
    (tmp_path / "s").mkdir(mode=0o700)
    r = rigd("serve", "--sim", "--no-record", "--socket", str(tmp_path / "s" / "rigd.sock"), env=env)
    assert r.returncode == 2 and str(cfg) in r.stderr and "no_such_key" in r.stderr, r.stderr
    r = rigd("serve", "--sim", "--no-record", "--config", str(tmp_path / "none.toml"),
             "--socket", str(tmp_path / "s" / "rigd.sock"), env=env)
    assert r.returncode != 0 and str(cfg) not in r.stderr


def test_the_next_steps_identify_the_motor_on_the_units_own_port():
    # a unit installed for /dev/rigd: its missing motor model is made on /dev/rigd, not on
    # whatever `--port auto` finds (another board, or none, on a PC with two)
    from rigd.install import next_steps
    lines = next_steps(True, None, Path("/home/lab/.config/rigd/motor.toml"), True, port="/dev/rigd")
    assert "rigd identify --port /dev/rigd -o /home/lab/.config/rigd/motor.toml" in lines[0]
    assert "--port auto" in next_steps(True, None, Path("m.toml"), True, port="auto")[0]
