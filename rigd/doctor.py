"""`rigd doctor`: check a lab PC's setup, each item pass/fail with what to do about it.

Exit status 1 when any check fails; warnings (what is optional, or cannot be checked
here, e.g. no board plugged in and none named) do not fail it."""
from __future__ import annotations

import json
import os
import shutil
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
    p = sub.add_parser("doctor", help="check the setup: packages, drag, port, firmware, tools, disk, viewer, clock, priority")
    p.add_argument("--port", help="the rig's port, or auto (default: auto when a board is plugged in; "
                                  "else the port checks are skipped)")
    p.add_argument("--runs-dir", help="where runs are recorded (default ~/.local/share/rigd/runs)")
    p.add_argument("--timeout", type=float, default=3.0, help="wait this long for the rig's HEARTBEAT, s")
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


def run_checks(port: str | None = None, runs_dir: str | None = None, timeout_s: float = 3.0) -> list[Check]:
    checks = [check_python(), *check_packages(), check_drag(), *check_port(port, timeout_s), *check_avr(),
              check_harness(), check_disk(runs_dir), check_viewer(), check_clock(), check_priority()]
    return checks


def cmd_doctor(args) -> int:
    checks = run_checks(args.port, args.runs_dir, args.timeout)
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
