"""Units for people, at display only (SI inside: rigd.units turns what comes in into SI; this
turns SI into what a table or a picture shows).

One choice, `--units LIST` (comma-separated, either order, one of each kind or just one):
lengths m, cm or in; speeds rad/s or rpm. Default: cm,rad/s. `RIGD_UNITS` (same form) sets
the default, also for `rigd run`'s final table. CSV and JSON stay SI whatever is chosen."""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

from rigd.config import ConfigError

LENGTHS = {"m": 1.0, "cm": 100.0, "in": 1 / 0.0254}          # shown per metre
SPEEDS = {"rad/s": 1.0, "rpm": 60 / (2 * math.pi)}            # shown per rad/s
DIGITS = {"m": 4, "cm": 2, "in": 2, "rad/s": 4, "rpm": 2}     # decimals a table shows
ENV = "RIGD_UNITS"
HELP = ("units to show: lengths m, cm or in; speeds rad/s or rpm; comma-separated, e.g. cm,rpm "
        f"(default: cm,rad/s, or ${ENV}); CSV and JSON stay SI")


@dataclass(frozen=True)
class Units:
    length: str = "cm"
    speed: str = "rad/s"

    def length_of(self, metres):
        """A length in metres as shown (None stays None)."""
        return None if metres is None else metres * LENGTHS[self.length]

    def speed_of(self, rad_s):
        """A speed in rad/s as shown (None stays None)."""
        return None if rad_s is None else rad_s * SPEEDS[self.speed]

    @property
    def other_speed(self) -> str:
        """The speed unit not chosen (tables show a setpoint in both)."""
        return "rpm" if self.speed == "rad/s" else "rad/s"

    def other_speed_of(self, rad_s):
        return None if rad_s is None else rad_s * SPEEDS[self.other_speed]

    @property
    def text(self) -> str:
        return f"{self.length},{self.speed}"


def parse(text: str | None, flag: str = "--units") -> Units:
    """`text` ("cm", "rpm", "in,rpm", "rad/s,m") as Units; missing kinds keep the default.
    Bad input is one ConfigError line naming `flag`."""
    if text is None:
        return Units()
    length, speed = None, None
    for part in (p.strip() for p in str(text).split(",")):
        name = part.lower().replace("rad_s", "rad/s")
        if name in LENGTHS and length is None:
            length = name
        elif name in SPEEDS and speed is None:
            speed = name
        elif name in LENGTHS or name in SPEEDS:
            raise ConfigError(f"{flag} {text}: two {'lengths' if name in LENGTHS else 'speeds'}; give one of each")
        else:
            raise ConfigError(f"{flag} {text}: {part!r} is not a unit (lengths: {', '.join(LENGTHS)}; "
                              f"speeds: {', '.join(SPEEDS)})")
    return Units(length or Units.length, speed or Units.speed)


def default() -> Units:
    """The default, from $RIGD_UNITS where it is set."""
    return parse(os.environ.get(ENV) or None, ENV)


def add_option(p) -> None:
    """--units on a command's parser (its value: resolve with `chosen(args)`)."""
    p.add_argument("--units", metavar="LIST", help=HELP)


def chosen(args) -> Units:
    return parse(args.units) if args.units is not None else default()
