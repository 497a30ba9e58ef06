"""`rigd install udev` and `rigd install service`: the files that make a lab PC run the rig
without anyone typing a device path or keeping a terminal open.

Both write only under --root (default /): a path P is written as ROOT/P, so `--root DIR`
shows exactly what would be installed."""
from __future__ import annotations

import getpass
import logging
import os
import shlex
import shutil
import sys
from pathlib import Path

from rigd.config import ConfigError
from rigd.realtime import DEVICE

log = logging.getLogger("rigd.install")

UDEV_RULE = Path("/etc/udev/rules.d/99-rigd.rules")
SYSTEM_UNIT = Path("/etc/systemd/system/rigd.service")
GROUP = "dialout"


def add_parser(sub) -> None:
    p = sub.add_parser("install", help="install the udev rule or the systemd service")
    isub = p.add_subparsers(dest="install_command", required=True)
    u = isub.add_parser("udev", help="a udev rule: the board as /dev/rigd (by USB serial number), group dialout")
    u.add_argument("--root", default="/", help="write under this folder instead of / (default /)")
    u.add_argument("--port", default="auto", help="the board whose serial number to use (default auto: "
                                                  "the one board plugged in)")
    u.add_argument("--serial", help="the board's USB serial number (instead of reading it from --port)")
    u.add_argument("--vid", help="its USB vendor id, hex (with --serial)")
    u.add_argument("--pid", help="its USB product id, hex (with --serial)")
    u.add_argument("--group", default=GROUP, help=f"the device's group (default {GROUP})")
    u.add_argument("--any-board", action="store_true",
                   help="no serial number: every Uno/Nano-like board gets /dev/rigd-SERIAL")
    u.set_defaults(func=cmd_udev, port_auto_self=True)
    s = isub.add_parser("service", help="a systemd unit running `rigd serve` (restart on failure, stop = motor stop)")
    s.add_argument("--user", action="store_true",
                   help="a user unit (~/.config/systemd/user; `systemctl --user`), else a system unit")
    s.add_argument("--root", default="/", help="write under this folder instead of / (default /)")
    s.add_argument("--port", default="auto", help="the port `rigd serve` opens (default auto; /dev/rigd after "
                                                  "`rigd install udev`)")
    s.add_argument("--model", help="the motor model (default: rigd/motor.toml in the config dir: "
                                   "~/.config for --user, /etc otherwise)")
    s.add_argument("--as-user", help="system unit: the account it runs as (default: the one running this)")
    s.add_argument("--group", default=GROUP, help=f"system unit: a supplementary group (default {GROUP})")
    s.add_argument("--rigd", help="the rigd program the unit runs (default: this one)")
    s.add_argument("--force", action="store_true",
                   help="install even when the unit's motor model or program is missing or unreadable "
                        "(it then restarts every 5 s until they are there)")
    s.set_defaults(func=cmd_service, port_auto_self=True)


def rooted(root: str | Path, path: Path) -> Path:
    """`path` (absolute) under `root`."""
    return Path(root) / Path(path).relative_to(Path(path).anchor)


def _write(root, path: Path, text: str, mode: int = 0o644) -> Path:
    target = rooted(root, path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".rigd-tmp")
        tmp.write_text(text)
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except PermissionError:
        raise ConfigError(f"{target}: permission denied: run it with sudo, or --root DIR to write elsewhere") from None
    print(f"rigd install: wrote {target}", file=sys.stderr)
    return target


# ------------------------------------------------------------------------------------ udev

def _hex4(text: str, what: str) -> str:
    try:
        v = int(text, 16)
        assert 0 <= v <= 0xFFFF
    except (ValueError, AssertionError):
        raise ConfigError(f"--{what} {text}: expected 4 hex digits") from None
    return f"{v:04x}"


def _quote(value: str, what: str) -> str:
    if not value or any(c in value for c in '"\\\n,*?[]') or not value.isprintable():
        raise ConfigError(f"{what} {value!r}: not usable in a udev rule")
    return value


def udev_rule(serial: str | None, vid: str | None = None, pid: str | None = None, group: str = GROUP) -> str:
    """The rule text: with a serial number the board becomes /dev/rigd (and /dev/rigd-SERIAL);
    without, every board of the known USB ids becomes /dev/rigd-SERIAL."""
    from rigd.link.ports import BOARD_USB_IDS
    group = _quote(group, "--group")
    head = ("# rigd: the rig's board gets a stable name and the group that may open it.\n"
            "# Written by `rigd install udev`. Load it: sudo udevadm control --reload && sudo udevadm trigger\n"
            "# (or unplug and replug the board); then `rigd serve --port /dev/rigd`.\n")
    tail = f'GROUP="{group}", MODE="0660", TAG+="systemd"'
    if serial:
        serial = _quote(serial, "--serial")
        match = 'SUBSYSTEM=="tty"'
        if vid:
            match += f', ATTRS{{idVendor}}=="{vid}"'
        if pid:
            match += f', ATTRS{{idProduct}}=="{pid}"'
        return head + f'{match}, ATTRS{{serial}}=="{serial}", SYMLINK+="rigd", SYMLINK+="rigd-{serial}", {tail}\n'
    lines = [head.rstrip("\n"), "# No serial number was given: every Uno/Nano-like board gets /dev/rigd-SERIAL."]
    for (v, p), name in BOARD_USB_IDS.items():
        match = f'SUBSYSTEM=="tty", ATTRS{{idVendor}}=="{v:04x}"'
        if p is not None:
            match += f', ATTRS{{idProduct}}=="{p:04x}"'
        lines.append(f"# {name}")
        lines.append(f'{match}, SYMLINK+="rigd-%s{{serial}}", {tail}')
    return "\n".join(lines) + "\n"


def cmd_udev(args) -> int:
    from rigd.link.ports import PortError, list_ports, resolve
    serial, vid, pid = args.serial, args.vid and _hex4(args.vid, "vid"), args.pid and _hex4(args.pid, "pid")
    if not serial and not args.any_board:
        try:
            device = resolve(args.port, purpose="board")
        except PortError as exc:
            raise ConfigError(f"{exc} (or give --serial SN, or --any-board)") from None
        real = os.path.realpath(device)
        info = next((p for p in list_ports() if os.path.realpath(p.device) == real), None)
        if info is None or not info.serial_number:
            raise ConfigError(f"{device}: no USB serial number known for it (a clone without one? use --any-board, "
                              "or --serial SN)")
        serial = info.serial_number
        vid = vid or (f"{info.vid:04x}" if info.vid is not None else None)
        pid = pid or (f"{info.pid:04x}" if info.pid is not None else None)
    _write(args.root, UDEV_RULE, udev_rule(serial, vid, pid, args.group))
    if Path(args.root) == Path("/"):
        print("rigd install: now: sudo udevadm control --reload && sudo udevadm trigger "
              "(or replug the board)", file=sys.stderr)
    return 0


# ------------------------------------------------------------------------------------ systemd

def rigd_command(explicit: str | None = None) -> list[str]:
    """The command that starts this rigd: its console script, else this Python with -P
    (no current folder on sys.path) -m rigd.cli."""
    if explicit:
        return [str(Path(explicit).absolute())]
    script = Path(sys.executable).parent / "rigd"
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    found = shutil.which("rigd")
    if found:
        return [str(Path(found).absolute())]
    return [sys.executable, "-P", "-m", "rigd.cli"]


def _systemd_quote(word: str) -> str:
    word = word.replace("%", "%%")             # a literal % (specifiers are added by us)
    return shlex.quote(word) if any(c.isspace() or c in "\"'\\;" for c in word) else word


def service_unit(user_unit: bool, port: str = "auto", model: str | None = None, as_user: str | None = None,
                 group: str = GROUP, rigd: list[str] | None = None) -> str:
    rigd = rigd or rigd_command()
    model = model or "%E/rigd/motor.toml"            # %E: ~/.config (user manager) or /etc (system)
    start = " ".join(_systemd_quote(w) for w in rigd) + f" serve --port {_systemd_quote(port)} --model " + \
        (model if model.startswith("%E/") else _systemd_quote(model))
    stop = " ".join(_systemd_quote(w) for w in rigd) + " stop"
    lines = [
        "# rigd: the bench rig's daemon. Written by `rigd install service`.",
        "# Settings: ~/.config/rigd/rigd.toml, else /etc/rigd/rigd.toml ([link], [control]).",
        "[Unit]",
        "Description=rigd bench-rig daemon (closed-loop control, control socket, recording)",
        "# keep retrying while the board is unplugged",
        "StartLimitIntervalSec=0",
        "",
        "[Service]",
        "Type=exec",
        f"ExecStart={start}",
        "# stop = motor stop: ask the daemon to stop the motor (confirmed by the rig), then SIGTERM,",
        "# on which it stops the motor again before it exits; the firmware's watchdog is the last resort",
        f"ExecStop=-{stop}",
        "TimeoutStopSec=15",
        "Restart=on-failure",
        "RestartSec=5",
        "Environment=PYTHONUNBUFFERED=1",
        "SyslogIdentifier=rigd",
    ]
    if not user_unit:
        account = as_user or os.environ.get("SUDO_USER") or getpass.getuser()
        lines += [
            f"User={_quote(account, '--as-user')}",
            f"SupplementaryGroups={_quote(group, '--group')}",
            "# the control socket: /run/rigd/rigd.sock (0700, the account's own)",
            "RuntimeDirectory=rigd",
            "# the control loop and the link reader may take real-time priority up to this",
            "# (rigd.realtime): a busy PC does not make the loop late",
            f"LimitRTPRIO={DEVICE}",
            "RuntimeDirectoryMode=0700",
            "Environment=XDG_RUNTIME_DIR=%t/rigd",
        ]
    lines += ["", "[Install]", f"WantedBy={'default.target' if user_unit else 'multi-user.target'}", ""]
    return "\n".join(lines)


def user_unit_path() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base).absolute() / "systemd" / "user" / "rigd.service"


def unit_path(user_unit: bool) -> Path:
    return user_unit_path() if user_unit else SYSTEM_UNIT


def config_dir(user_unit: bool) -> Path:
    """What the unit's %E stands for: the user manager's $XDG_CONFIG_HOME, or /etc."""
    if not user_unit:
        return Path("/etc")
    return Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config").absolute()


def default_model(user_unit: bool) -> Path:
    return config_dir(user_unit) / "rigd" / "motor.toml"


def read_model(path: str | Path):
    """The motor model at `path` (the loader `rigd serve --model` uses); ConfigError naming
    the file and what is wrong with it."""
    from pydantic import ValidationError

    from rigd.control.model import MotorModel
    try:
        return MotorModel.load(path)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: a folder, not a motor model") from None
    except PermissionError:
        raise ConfigError(f"{path}: not readable") from None
    except ValidationError as exc:               # before ValueError: it is one
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"]) or "(top level)"
        raise ConfigError(f"{path}: {where}: {err['msg']}") from None
    except (OSError, ValueError) as exc:          # not TOML, not UTF-8, an I/O error
        raise ConfigError(f"{path}: not a motor model ({exc})") from None


def _program_problem(root, rigd: str | None) -> str | None:
    """Why the unit's program cannot start, or None (the default is the rigd running this)."""
    if rigd:
        program = rooted(root, Path(rigd).absolute())
        if not (program.is_file() and os.access(program, os.X_OK)):
            return f"{program}: the unit's program is not there (or not executable)"
    return None


def _model_problem(root, model: Path) -> str | None:
    """Why `rigd serve --model` would exit at once on this file (read under `root`, where the
    unit is written), or None."""
    try:
        read_model(rooted(root, model))
    except ConfigError as exc:
        return f"motor model {exc}"
    return None


def next_steps(user_unit: bool, account: str | None, model: Path, model_missing: bool,
               port: str = "auto") -> list[str]:
    """The commands that start the installed unit and show that it runs; a missing motor model
    is identified on the unit's own port."""
    ctl = "systemctl --user" if user_unit else "sudo systemctl"
    steps = []
    if model_missing:
        steps.append((f"rigd identify --port {shlex.quote(port)} -o {shlex.quote(str(model))}",
                      "first the motor model the unit names"))
    steps += [(f"{ctl} daemon-reload", "systemd reads the new unit"),
              (f"{ctl} enable --now rigd", "start it now and at every " + ("login" if user_unit else "boot"))]
    if user_unit:
        steps += [("journalctl --user -u rigd -f", "its log (Ctrl-C leaves it running)"),
                  ("rigd status", "the daemon answers: state, link, speed"),
                  ("sudo loginctl enable-linger $USER", "optional: start at boot without a login")]
    else:
        steps += [("sudo journalctl -u rigd -f", "its log (Ctrl-C leaves it running)"),
                  ("rigd status --socket /run/rigd/rigd.sock",
                   f"as {account}: the daemon answers: state, link, speed")]
    width = max(len(c) for c, _ in steps)
    return [f"  {c:<{width}}  # {why}" for c, why in steps]


def cmd_service(args) -> int:
    account = None
    if not args.user:
        account = args.as_user or os.environ.get("SUDO_USER") or getpass.getuser()
        if account == "root" and not args.as_user:
            raise ConfigError("the system unit would run rigd as root: give --as-user NAME (the lab account), "
                              "or install a user unit with --user")
    # absolute: a unit's relative path would be read from the manager's folder, not this one
    model = Path(args.model).expanduser().absolute() if args.model else default_model(args.user)
    model_problem = _model_problem(args.root, model)
    program_problem = _program_problem(args.root, args.rigd)
    problem = program_problem or model_problem
    live = Path(args.root) == Path("/")
    if problem and live and not args.force:       # a unit that can only crash-loop: not installed
        fix = ("give --rigd the path of an installed rigd" if program_problem else
               f"make it with rigd identify --port {shlex.quote(args.port)} -o {shlex.quote(str(model))}")
        print(f"rigd install: refused: {problem}, so the unit would restart every 5 s; {fix} "
              "(or --force to install it anyway)", file=sys.stderr)
        return 1
    text = service_unit(args.user, args.port, str(model) if args.model else None, args.as_user, args.group,
                        rigd_command(args.rigd))
    path = _write(args.root, unit_path(args.user), text)
    if problem:
        print(f"rigd install: warning: {problem}: until that is fixed the unit restarts every 5 s",
              file=sys.stderr)
    if live:
        print("rigd install: next:")
    else:
        print(f"rigd install: written under {args.root} only, nothing is installed; installed, the next steps "
              "would be:")
    print("\n".join(next_steps(args.user, account, model, model_problem is not None, args.port)))
    log.info("unit %s", path)
    return 0
