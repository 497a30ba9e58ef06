"""The one place where non-SI numbers become SI.

Presets are written in the units of the source they come from (the thesis uses inch,
pound-mass and second); they declare those units and are converted once, at loading.
Every config field carries its dimension as exponents of (length, mass, time, angle).
"""
from __future__ import annotations

import math

LENGTH = {"m": 1.0, "mm": 1e-3, "cm": 1e-2, "in": 0.0254, "ft": 0.3048}
MASS = {"kg": 1.0, "g": 1e-3, "lbm": 0.45359237}
TIME = {"s": 1.0, "ms": 1e-3}
ANGLE = {"rad": 1.0, "deg": math.pi / 180.0}

UNIT_TABLES = {"length": LENGTH, "mass": MASS, "time": TIME, "angle": ANGLE}
SI_UNITS = {"length": "m", "mass": "kg", "time": "s", "angle": "rad"}

# dimension name -> exponents of (length, mass, time, angle)
DIMENSIONS: dict[str, tuple[int, int, int, int]] = {
    "length": (1, 0, 0, 0),
    "mass": (0, 1, 0, 0),
    "time": (0, 0, 1, 0),
    "linear_mass": (-1, 1, 0, 0),
    "density": (-3, 1, 0, 0),
    "inertia": (2, 1, 0, 0),
    "acceleration": (1, 0, -2, 0),
    "velocity": (1, 0, -1, 0),
    # rotational spring and damper: torque per angle, torque*time per angle
    "rot_stiffness": (2, 1, -2, -1),
    "rot_damping": (2, 1, -1, -1),
    # a line's bending stiffness EI (N m^2) and internal bending viscosity (N m^2 s)
    "bending_stiffness": (3, 1, -2, 0),
    "bending_damping": (3, 1, -1, 0),
    "kinematic_viscosity": (2, 0, -1, 0),
}


def si_factor(dimension: str, units: dict[str, str]) -> float:
    """Factor that turns a value of `dimension` in `units` into SI."""
    exps = DIMENSIONS[dimension]
    factor = 1.0
    for (kind, table), exp in zip(UNIT_TABLES.items(), exps):
        if exp:
            factor *= table[units.get(kind, SI_UNITS[kind])] ** exp
    return factor


def check_units(units: dict[str, str]) -> None:
    for kind, name in units.items():
        if kind not in UNIT_TABLES:
            raise ValueError(f"unknown unit kind {kind!r} (known: {', '.join(UNIT_TABLES)})")
        if name not in UNIT_TABLES[kind]:
            raise ValueError(
                f"unknown {kind} unit {name!r} (known: {', '.join(UNIT_TABLES[kind])})")


# Thesis conveniences used at the edges only.
def rpm_to_rad_s(rpm: float) -> float:
    return rpm * 2.0 * math.pi / 60.0
