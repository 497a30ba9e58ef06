"""`rigd doctor`: check a lab PC's setup, each item pass/fail with what to do about it.

Exit status 1 when any check fails; warnings (what is optional, or cannot be checked
here, e.g. no board plugged in and none named) do not fail it."""
from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path

PASS, WARN, FAIL = "pass", "warn", "FAIL"
REQUIRED = ("rigd", "mujoco", "numpy", "pydantic", "rerun-sdk", "pyserial", "pymavlink", "scipy", "matplotlib", "tqdm",
            "opencv-python-headless")
OPTIONAL = {"dask": "dask"}
MUJOCO_PIN = "4.0.1"
MIN_FREE_BYTES = 2 * 1024 ** 3
AVR_LIBC_HEADER = Path("/usr/lib/avr/include/avr/io.h")
GOOD_CLOCKS = ("tsc", "kvm-clock", "arch_sys_counter", "hyperv_clocksource_tsc_page")


@dataclass
class Check:
    name: str
    status: str
    detail: str
    fix: str = ""


def add_parser(sub) -> None:
    p = sub.add_parser("doctor", help="check the setup: packages, drag, port, firmware, tools, disk, viewer, clock, "
                                      "priority, udev rule, motor model, service unit")
    p.add_argument("--port", help="the rig's port, or auto (default: auto when a board is plugged in; "
                                  "else the port checks are skipped)")
    p.add_argument("--runs-dir", help="where runs are recorded (default ~/.local/share/rigd/runs)")
    p.add_argument("--timeout", type=float, default=3.0, help="wait this long for the rig's HEARTBEAT, s")
    p.add_argument("--model", help="the motor model to check (default: the one the installed unit names, else "
                                   "~/.config/rigd/motor.toml or /etc/rigd/motor.toml)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_doctor, port_auto_self=True)


def check_python() -> Check:
    v = sys.version_info
    ok = v >= (3, 11)
    return Check("python", PASS if ok else FAIL, f"{sys.version.split()[0]} ({sys.executable})",
                 "" if ok else "rigd needs Python 3.11 or newer")


def check_packages() -> list[Check]:
    out, missing, found = [], [], []
    for name in REQUIRED:
        try:
            found.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            missing.append(name)
    out.append(Check("packages", FAIL if missing else PASS,
                     ", ".join(found) + (f"; missing: {', '.join(missing)}" if missing else ""),
                     "pip install -e . (from the checkout) or pip install rigd" if missing else ""))
    try:
        mj = metadata.version("mujoco")
        if mj != MUJOCO_PIN:
            out.append(Check("mujoco pin", FAIL, f"mujoco {mj}, rigd pins {MUJOCO_PIN}",
                             f"pip install mujoco=={MUJOCO_PIN}, then reinstall rigd"))
    except metadata.PackageNotFoundError:
        pass
    extras = []
    for name, extra in OPTIONAL.items():
        try:
            extras.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            extras.append(f"{name} not installed (optional: pip install 'rigd[{extra}]')")
    out.append(Check("optional", PASS, "; ".join(extras)))
    return out


def check_drag() -> Check:
    try:
        from rigd.twin import drag
        drag.check_abi()
    except Exception as exc:                     # noqa: BLE001 - any failure is the finding
        return Check("compiled drag", FAIL, f"{type(exc).__name__}: {exc}",
                     "reinstall rigd so the drag is rebuilt (pip install -e .; needs a C compiler and "
                     "python3-dev)")
    import mujoco
    return Check("compiled drag", PASS, f"loads, built for the running MuJoCo {mujoco.__version__}")


def _expected_version():
    from rigd.build import firmware_source_version
    return firmware_source_version()


def check_port(port_arg: str | None, timeout_s: float) -> list[Check]:
    import serial

    from rigd.link.ports import PortError, candidates, describe_open_error, group_hint, list_ports, open_exclusive
    fix_missing = "plug the board in (USB), check the cable; `rigd link list` shows the ports seen"
    if port_arg in (None, "auto"):
        found = candidates(list_ports())
        if not found and port_arg is None:
            return [Check("serial port", WARN, "no board plugged in and no --port given: port and firmware "
                          "not checked", "plug the board in, or give --port PATH")]
        try:
            from rigd.link.ports import resolve
            port = resolve("auto", timeout_s=timeout_s)
        except PortError as exc:
            return [Check("serial port", FAIL, str(exc), fix_missing)]
    else:
        port = port_arg
    out = []
    if "://" not in port:
        if not os.path.exists(port):
            return [Check("serial port", FAIL, f"{port}: no such port", fix_missing)]
        if not os.access(port, os.R_OK | os.W_OK):
            return [Check("serial port", FAIL, f"{port}: present, not permitted for this user", group_hint(port))]
    try:
        open_exclusive(port).close()
    except (OSError, serial.SerialException) as exc:
        return [Check("serial port", FAIL, describe_open_error(port, exc), "")]
    out.append(Check("serial port", PASS, f"{port}: present, permitted, free"))
    out.append(check_firmware(port, timeout_s))
    return out


def check_firmware(port: str, timeout_s: float) -> Check:
    from rigd.config import LinkConfig
    from rigd.link.link import FirmwareMismatch, LinkError, RigLink, version_text
    cfg = LinkConfig(port=port, heartbeat_timeout_s=timeout_s)
    link = RigLink(cfg)
    try:
        link.open()
    except FirmwareMismatch as exc:
        return Check("firmware", FAIL, str(exc), "rigd flash --port " + port)
    except (LinkError, OSError) as exc:
        return Check("firmware", FAIL, str(exc), "flash it: rigd flash --port " + port)
    cm = link.heartbeat.custom_mode
    link.close()
    version, dialect = version_text(cm), cm >> 24
    expected = _expected_version()
    if expected is not None:
        want = ".".join(str(v) for v in expected[0])
        if (version, dialect) != (want, expected[1]):
            return Check("firmware", FAIL, f"{port}: firmware {version} (dialect {dialect}); this rigd's firmware "
                         f"source is {want} (dialect {expected[1]})", "rigd flash --port " + port)
    return Check("firmware", PASS, f"{port}: firmware {version}, dialect {dialect} answers")


def check_avr() -> list[Check]:
    tools = {t: shutil.which(t) for t in ("avr-gcc", "avr-objcopy", "avr-size")}
    missing = [t for t, p in tools.items() if p is None]
    if not AVR_LIBC_HEADER.is_file():
        missing.append("avr-libc")
    out = [Check("avr toolchain", FAIL if missing else PASS,
                 f"missing: {', '.join(missing)}" if missing else "avr-gcc, avr-objcopy, avr-size, avr-libc",
                 "sudo apt-get install gcc-avr binutils-avr avr-libc" if missing else "")]
    avrdude = shutil.which("avrdude")
    out.append(Check("avrdude", PASS if avrdude else FAIL, avrdude or "not found (rigd flash needs it)",
                     "" if avrdude else "sudo apt-get install avrdude"))
    return out


def check_harness() -> Check:
    from rigd import build
    if build.source_tree() is None:
        return Check("simavr harness", WARN, "no source tree (an installed wheel): `--fil` is not available",
                     "run from a checkout (pip install -e .) for the firmware in the loop")
    lib = build.libfil()
    if lib.is_file():
        return Check("simavr harness", PASS, f"built ({lib})")
    if build.SIMAVR_HEADER.is_file():
        return Check("simavr harness", WARN, f"not built yet ({lib}); the first `rigd sim --fil` builds it",
                     "or now: make -C sim/fil")
    return Check("simavr harness", FAIL, f"simavr headers missing ({build.SIMAVR_HEADER})",
                 "sudo apt-get install simavr libsimavr-dev")


def check_disk(runs_dir: str | None) -> Check:
    from rigd.record.run_folder import DEFAULT_ROOT
    where = Path(runs_dir) if runs_dir else DEFAULT_ROOT
    probe = where
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError as exc:
        return Check("disk for runs", FAIL, f"{where}: {exc}", "give --runs-dir on a writable disk")
    text = f"{free / 1024 ** 3:.1f} GiB free for {where}"
    if free < MIN_FREE_BYTES:
        return Check("disk for runs", FAIL, text + f" (under {MIN_FREE_BYTES // 1024 ** 3} GiB)",
                     "free space there, or record elsewhere with --runs-dir")
    if not os.access(probe, os.W_OK):
        return Check("disk for runs", FAIL, f"{probe}: not writable", "give --runs-dir on a writable disk")
    return Check("disk for runs", PASS, text)


def check_viewer() -> Check:
    try:
        import rerun_cli
        viewer = Path(rerun_cli.__file__).parent / "rerun"
        if viewer.is_file():
            return Check("rerun viewer", PASS, str(viewer))
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found:
        return Check("rerun viewer", PASS, found)
    return Check("rerun viewer", FAIL, "no Rerun viewer (rigd view, serve --viewer)",
                 "pip install rerun-sdk (it brings the viewer), matching rigd's pin")


def check_clock() -> Check:
    path = Path("/sys/devices/system/clocksource/clocksource0/current_clocksource")
    try:
        source = path.read_text().strip()
    except OSError:
        source = None
    info = time.get_clock_info("perf_counter")
    text = f"clock source {source or 'unknown'}, perf_counter resolution {info.resolution * 1e9:.0f} ns"
    if info.resolution > 1e-6:
        return Check("clock", FAIL, text, "the 100 Hz loop needs a microsecond clock")
    if source is not None and source not in GOOD_CLOCKS:
        return Check("clock", WARN, text + " (slow to read: more timing jitter in the 100 Hz loop)",
                     "prefer tsc: check the kernel log (dmesg | grep -i clocksource)")
    return Check("clock", PASS, text)


def check_priority() -> Check:
    from rigd import realtime
    text = realtime.describe()
    if realtime.permitted():
        return Check("real-time priority", PASS, text)
    return Check("real-time priority", WARN, text,
                 "sudo rigd install service (its unit sets LimitRTPRIO), or run rigd where it may use "
                 "SCHED_FIFO (CAP_SYS_NICE)")


# ------------------------------------------------------------------ the installed setup

@dataclass
class Unit:
    """An installed rigd.service: where, whose manager, and what its ExecStart runs."""
    path: Path
    user: bool
    program: str | None
    model: str | None


def installed_units() -> list[Unit]:
    from rigd.install import SYSTEM_UNIT, user_unit_path
    return [read_unit(p, user) for p, user in ((user_unit_path(), True), (SYSTEM_UNIT, False)) if p.exists()]


def read_unit(path: Path, user: bool) -> Unit:
    """Its ExecStart's program and --model, with the specifiers `rigd install` writes
    (%E, %%) expanded as systemd would; None for what is not there or cannot be read."""
    from rigd.install import config_dir
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError):
        return Unit(path, user, None, None)
    start = next((line.split("=", 1)[1] for line in text.splitlines() if line.startswith("ExecStart=")), "")
    try:
        words = shlex.split(start.lstrip("-@:+!"))
    except ValueError:
        words = []
    words = [w.replace("%E", str(config_dir(user))).replace("%%", "%") for w in words]
    model = words[words.index("--model") + 1] if "--model" in words[:-1] else None
    return Unit(path, user, words[0] if words else None, model)


def check_model(path: str | None = None, units: list[Unit] | None = None) -> Check:
    """The motor model `rigd serve` will load: exists and parses, with its figures."""
    from rigd.config import ConfigError
    from rigd.install import default_model, read_model
    units = installed_units() if units is None else units
    named = path or next((u.model for u in units if u.model), None)
    if named is None:
        named = next((str(p) for p in (default_model(True), default_model(False)) if p.exists()), None)
    if named is None:
        return Check("motor model", WARN, f"none at {default_model(True)} or {default_model(False)} (rigd serve "
                     "and rigd run --port need one)", f"rigd identify --port auto -o {default_model(True)}")
    try:
        m = read_model(named)
    except ConfigError as exc:
        return Check("motor model", FAIL, str(exc), f"rigd identify --port auto -o {shlex.quote(named)}")
    return Check("motor model", PASS, f"{named}: a {m.a_duty_per_rad_s:.4g} duty per rad/s, b {m.b_duty:.4g} duty, "
                 f"tau {m.tau_s:.3g} s")


def _systemctl(user: bool, verb: str, systemctl: str | None) -> tuple[str | None, str]:
    """(systemctl's answer, or None when it could not be asked; why not)."""
    if systemctl is None:
        return None, "no systemctl here"
    try:
        r = subprocess.run([systemctl, *(["--user"] if user else []), verb, "rigd.service"], capture_output=True,
                           text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return None, f"systemctl: {exc}"
    if r.stdout.strip():
        return r.stdout.split()[0], ""
    why = (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1]
    return None, f"systemctl: {why}"


def check_unit(unit: Unit, systemctl: str | None = None) -> Check:
    """An installed unit: its program and model are there; enabled and active where systemd
    can be asked (else "not checked": a container or a chroot has no manager to ask)."""
    from rigd.config import ConfigError
    from rigd.install import read_model
    name = "service unit" if unit.user else "service unit (system)"
    ctl = "systemctl --user" if unit.user else "sudo systemctl"
    if unit.program is None:
        return Check(name, FAIL, f"{unit.path}: no ExecStart to read", "rigd install service" +
                     (" --user" if unit.user else ""))
    if not (os.path.isfile(unit.program) and os.access(unit.program, os.X_OK)):
        return Check(name, FAIL, f"{unit.path}: its program {unit.program} is not there (or not executable)",
                     "rigd install service" + (" --user" if unit.user else "") + f", then {ctl} daemon-reload")
    if unit.model:
        try:
            read_model(unit.model)
        except ConfigError as exc:
            return Check(name, FAIL, f"{unit.path}: its motor model {exc}: it restarts every 5 s",
                         f"rigd identify --port auto -o {shlex.quote(unit.model)}")
    text = f"{unit.path}: runs {unit.program}" + (f", model {unit.model}" if unit.model else "")
    enabled, why = _systemctl(unit.user, "is-enabled", systemctl)
    active, why_active = _systemctl(unit.user, "is-active", systemctl)
    text += (f"; {enabled or 'enabled not checked'}, {active or 'active not checked'}" +
             (f" ({why or why_active})" if enabled is None or active is None else ""))
    if active in ("failed", "activating"):        # activating: waiting out RestartSec after a crash
        return Check(name, FAIL, text, f"journalctl {'--user ' if unit.user else ''}-u rigd -n 20 says why")
    if enabled is None or active is None:
        return Check(name, WARN, text, f"where systemd runs: {ctl} enable --now rigd, then rigd doctor again")
    if enabled != "enabled" or active != "active":
        return Check(name, WARN, text, f"{ctl} daemon-reload && {ctl} enable --now rigd")
    return Check(name, PASS, text)


def check_units(systemctl: str | None = None, units: list[Unit] | None = None) -> list[Check]:
    units = installed_units() if units is None else units
    if not units:
        from rigd.install import SYSTEM_UNIT, user_unit_path
        return [Check("service unit", WARN, f"not installed (neither {user_unit_path()} nor {SYSTEM_UNIT})",
                      "rigd install service --user (once the motor model is made)")]
    return [check_unit(u, systemctl) for u in units]


def check_udev(rule: Path | None = None, dev: Path = Path("/dev")) -> Check:
    """The rule `rigd install udev` writes: there, and the name it gives is present."""
    import re

    from rigd.install import UDEV_RULE
    rule = rule or UDEV_RULE
    fix = "sudo rigd install udev (with the board plugged in)"
    try:
        text = rule.read_text()
    except FileNotFoundError:
        return Check("udev rule", WARN, f"not installed ({rule}): the board's name may change on a replug", fix)
    except (OSError, UnicodeDecodeError) as exc:
        return Check("udev rule", FAIL, f"{rule}: cannot read it ({exc})", fix)
    serial = re.search(r'ATTRS\{serial\}=="([^"]*)"', text)
    if serial and 'SYMLINK+="rigd"' in text:
        name, board = dev / "rigd", f"board {serial.group(1)}"
        present = [name] if name.exists() else []
    elif 'SYMLINK+="rigd-%s{serial}"' in text:
        name, board = dev / "rigd-SERIAL", "any Uno/Nano-like board"
        present = sorted(dev.glob("rigd-*"))
    else:
        return Check("udev rule", FAIL, f"{rule}: gives no /dev/rigd name (not rigd's rule?)", fix)
    if not present:
        return Check("udev rule", WARN, f"{rule}: {board} as {name}, which is absent (unplugged, or the rule "
                     "not loaded)", "plug it in, or: sudo udevadm control --reload && sudo udevadm trigger")
    return Check("udev rule", PASS, f"{rule}: {board} is " +
                 ", ".join(f"{p} ({os.path.realpath(p)})" for p in present))


def run_checks(port: str | None = None, runs_dir: str | None = None, timeout_s: float = 3.0,
               model: str | None = None) -> list[Check]:
    units = installed_units()
    checks = [check_python(), *check_packages(), check_drag(), *check_port(port, timeout_s), *check_avr(),
              check_harness(), check_disk(runs_dir), check_viewer(), check_clock(), check_priority(),
              check_udev(), check_model(model, units), *check_units(shutil.which("systemctl"), units)]
    return checks


def cmd_doctor(args) -> int:
    checks = run_checks(args.port, args.runs_dir, args.timeout, args.model)
    failed = [c for c in checks if c.status == FAIL]
    if args.json:
        print(json.dumps({"ok": not failed, "checks": [asdict(c) for c in checks]}, indent=2))
    else:
        width = max(len(c.name) for c in checks)
        for c in checks:
            print(f"{c.status:4}  {c.name:<{width}}  {c.detail}")
            if c.fix and c.status != PASS:
                print(f"{'':4}  {'':<{width}}  fix: {c.fix}")
        print(f"rigd doctor: {len(failed)} failed" if failed else "rigd doctor: all checks pass")
    return 1 if failed else 0
