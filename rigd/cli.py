"""The `rigd` command: each room registers its own subcommands."""
from __future__ import annotations

import argparse
import logging
import sys
import traceback

from rigd.camera.frames import CameraError
from rigd.config import ConfigError
from rigd.twin.errors import SolverFailed, TwinUnstable

# optional dependencies (pyproject extras) and the extra that brings each
EXTRAS = {"dask": "dask", "distributed": "dask"}


def build_parser() -> argparse.ArgumentParser:
    from rigd import doctor, flash, install, sim_command
    from rigd.link import cli as link_cli
    from rigd.link import tlog_cli
    from rigd.service import cli as service_cli
    from rigd.service import serve_cli
    from rigd.twin import cli as twin_cli
    from rigd.service import runs_cli
    from rigd.plots import cli as plots_cli
    from rigd.report import cli as report_cli
    from rigd.camera import cli as camera_cli
    parser = argparse.ArgumentParser(prog="rigd", description="Bench-rig controller and tether twin",
                                     formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"rigd {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    twin_cli.add_parser(sub)
    sim_command.add_parser(sub)
    link_cli.add_parser(sub)
    tlog_cli.add_parser(sub)
    service_cli.add_parser(sub)
    serve_cli.add_daemon_parsers(sub)
    flash.add_parser(sub)
    install.add_parser(sub)
    doctor.add_parser(sub)
    runs_cli.add_parser(sub)
    plots_cli.add_parser(sub)
    report_cli.add_parser(sub)
    camera_cli.add_parser(sub)
    _add_verbosity(parser, 0)
    _finish_help(parser, ["rigd"])
    return parser


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """--help with each option's default (where it has a real one and the help does not
    already say it) and descriptions kept as written."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if ("%(default)" in text or "default" in text.lower() or d is None or d is False or d == []
                or d is argparse.SUPPRESS or isinstance(action, argparse._CountAction)):
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            return f"{text} (default: %(default)s)" if text else "default: %(default)s"
        return text


# help for options whose own parser gives none (owners' texts win as soon as they write one)
_FILL_HELP = {
    "json": "machine-readable output: one JSON document on stdout",
    "run_dir": "a run folder (`rigd runs` lists them)",
    "web_port": "the web viewer's port on 127.0.0.1 (its gRPC stream is the next port)",
    "csv": "the CSV file to write; - writes to stdout",
}
_OWN_HELP = {("rigd", "twin")}        # rigd/twin/cli.py formats its own help


def _finish_help(parser: argparse.ArgumentParser, path: list[str]) -> None:
    """Every parser but the twin's: defaults shown, and no option without help text."""
    parser.formatter_class = HelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                if (*path, name) not in _OWN_HELP:
                    _finish_help(child, [*path, name])
        elif action.help is None and action.dest in _FILL_HELP:
            action.help = _FILL_HELP[action.dest]


def _add_verbosity(parser: argparse.ArgumentParser, default) -> None:
    """-v/-q on the top level and on every (sub)command, wherever they are written."""
    names = {s for a in parser._actions for s in a.option_strings}
    if "-v" not in names and "--verbose" not in names:
        parser.add_argument("-v", "--verbose", action="count", default=default,
                            help="more log output (-vv: debug)")
    if "-q" not in names and "--quiet" not in names:
        parser.add_argument("-q", "--quiet", action="count", default=default, help="errors only")
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in set(action.choices.values()):
                _add_verbosity(child, argparse.SUPPRESS)


def _version() -> str:
    from rigd import __version__
    return __version__


def _prepare(args) -> None:
    """What several commands share, before they run: `--port auto`, and a --fil build."""
    if getattr(args, "port", None) == "auto" and not getattr(args, "port_auto_self", False):
        from rigd.link.ports import resolve
        args.port = resolve("auto")
    fil = getattr(args, "fil", False) and (args.command == "sim" or getattr(args, "sim", False))
    if fil:
        from rigd.build import prepare_fil
        prepare_fil(elf_given=bool(getattr(args, "elf", None)))
    if getattr(args, "serve_port", None) is not None and not getattr(args, "no_record", False) \
            and args.command in ("run", "serve") and (args.sim or args.port):
        check_port_free(args.serve_port, "--serve-port")


def check_port_free(port: int, flag: str) -> None:
    """A TCP port we are about to listen on is free, else one line saying what to do (the
    Rerun server would otherwise fail deep inside with a traceback)."""
    import errno
    import socket
    if not 0 < port < 65536:
        raise ConfigError(f"{flag} {port}: not a TCP port (1..65535)")
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("0.0.0.0", port))
    except OSError as exc:
        if exc.errno in (errno.EADDRINUSE, errno.EACCES):
            why = "in use (another `rigd serve`, `rigd run` or viewer?)" if exc.errno == errno.EADDRINUSE \
                else "not permitted (ports below 1024 need root)"
            raise ConfigError(f"{flag} {port}: port {why}; give another {flag} PORT, or --no-record") from None
        raise
    finally:
        s.close()


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGHUP before a command took the signals over (StopOnSignals): as Ctrl-C,
    it ends the command in one line, with the signal's exit code."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def _interrupt(signum, frame):
    raise Interrupted(signum)


def _interrupt_code(exc: BaseException) -> int:
    from rigd.service.ending import EXIT_SIGNAL
    return EXIT_SIGNAL.get(getattr(exc, "signum", None), 130)


def main(argv: list[str] | None = None) -> int:
    import signal
    # until a command installs its own handlers (a run stops the motor on them), SIGTERM and a
    # closed terminal end rigd as Ctrl-C does: one line, the folder it opened closed truthfully
    if argv is None:                               # the process's own command line only
        for sig in (signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, _interrupt)
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt as exc:
        print("rigd: interrupted before it started", file=sys.stderr)
        return _interrupt_code(exc)
    from rigd import logs
    logs.setup(getattr(args, "verbose", 0) - getattr(args, "quiet", 0))
    try:
        from rigd import _sim_import
        try:
            _sim_import.ensure()
        except ImportError as exc:
            raise ConfigError(str(exc)) from None
        from rigd.record.run_names import resolve_args
        resolve_args(args)                    # RUN_DIR given as a name or `latest`: its folder
        _prepare(args)
        return args.func(args)
    except ConfigError as exc:
        print(f"rigd: error: {exc}", file=sys.stderr)
        return 2
    except (TwinUnstable, SolverFailed) as exc:
        print(f"rigd: error: {exc}", file=sys.stderr)
        return 1
    except CameraError as exc:              # a camera missing, busy or unreadable: one line
        print(f"rigd: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        top = (exc.name or "").split(".")[0]
        if top not in EXTRAS:
            logging.getLogger("rigd").debug("".join(traceback.format_exception(exc)))
            print(f"rigd: error: {exc}: this installation is incomplete; reinstall rigd "
                  "(pip install -e . in the checkout)", file=sys.stderr)
            return 1
        print(f"rigd: error: this needs the optional dependency {top}: pip install 'rigd[{EXTRAS[top]}]'",
              file=sys.stderr)
        return 2
    except BrokenPipeError:                       # `rigd status | head`: the reader left
        sys.stderr.close()
        return 1
    except OSError as exc:
        print(f"rigd: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        print("rigd: interrupted", file=sys.stderr)
        return _interrupt_code(exc)
    except Exception as exc:                      # never a traceback: one line, the rest at -vv
        logging.getLogger("rigd").debug("".join(traceback.format_exception(exc)))
        print(f"rigd: internal error: {type(exc).__name__}: {exc} (run again with -vv for the traceback; "
              "please report it)", file=sys.stderr)
        return 1
    finally:
        logging.shutdown()


if __name__ == "__main__":
    sys.exit(main())
