"""The `rigd` command: each room registers its own subcommands."""
from __future__ import annotations

import argparse
import logging
import sys

from rigd.config import ConfigError
from rigd.twin.errors import TwinUnstable

# optional dependencies (pyproject extras) and the extra that brings each
EXTRAS = {"dask": "dask", "distributed": "dask", "matplotlib": "plots"}


def build_parser() -> argparse.ArgumentParser:
    from rigd import doctor, flash, install, sim_command
    from rigd.link import cli as link_cli
    from rigd.link import tlog_cli
    from rigd.service import cli as service_cli
    from rigd.service import serve_cli
    from rigd.twin import cli as twin_cli
    parser = argparse.ArgumentParser(prog="rigd", description="Bench-rig controller and tether twin")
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
    _add_verbosity(parser, 0)
    return parser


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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from rigd import logs
    logs.setup(getattr(args, "verbose", 0) - getattr(args, "quiet", 0))
    try:
        from rigd import _sim_import
        try:
            _sim_import.ensure()
        except ImportError as exc:
            raise ConfigError(str(exc)) from None
        _prepare(args)
        return args.func(args)
    except ConfigError as exc:
        print(f"rigd: error: {exc}", file=sys.stderr)
        return 2
    except TwinUnstable as exc:
        print(f"rigd: error: {exc}", file=sys.stderr)
        return 1
    except ModuleNotFoundError as exc:
        top = (exc.name or "").split(".")[0]
        if top not in EXTRAS:
            raise
        print(f"rigd: error: this needs the optional dependency {top}: pip install 'rigd[{EXTRAS[top]}]'",
              file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"rigd: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("rigd: interrupted", file=sys.stderr)
        return 130
    finally:
        logging.shutdown()


if __name__ == "__main__":
    sys.exit(main())
