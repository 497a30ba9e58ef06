"""The `rigd` command: each room registers its own subcommands."""
from __future__ import annotations

import argparse
import sys

from rigd.config import ConfigError


def build_parser() -> argparse.ArgumentParser:
    from rigd import sim_command
    from rigd.link import cli as link_cli
    from rigd.service import cli as service_cli
    from rigd.service import serve_cli
    from rigd.twin import cli as twin_cli
    parser = argparse.ArgumentParser(prog="rigd", description="Bench-rig controller and tether twin")
    parser.add_argument("--version", action="version", version=f"rigd {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    twin_cli.add_parser(sub)
    sim_command.add_parser(sub)
    link_cli.add_parser(sub)
    service_cli.add_parser(sub)
    serve_cli.add_daemon_parsers(sub)
    return parser


def _version() -> str:
    from rigd import __version__
    return __version__


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"rigd: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"rigd: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("rigd: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
