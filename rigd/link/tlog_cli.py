"""`rigd tlog`: read a run's MAVLink telemetry log (issue 13: dump, CSV, stats)."""
from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    p = sub.add_parser("tlog", help="read a run's link.tlog: dump, CSV, stats")
    p.set_defaults(func=lambda args: _not_yet())


def _not_yet() -> int:
    from rigd.config import ConfigError
    raise ConfigError("rigd tlog: not built yet")
