"""The shapes a schedule may ask for, and the field of the twin's (and cameras') figures that
holds each: one place, so the planner, the outer loop and the results agree."""

QUANTITIES = {"verticality": "verticality_m", "tip_radius": "tip_radius_m"}   # and "speed": a speed on a branch


def field_of(quantity: str) -> str:
    """The figure's field name of a shape quantity ("tip_radius" -> "tip_radius_m")."""
    return QUANTITIES[quantity]


def asked_text(quantity: str, target: float) -> str:
    """What a shape segment asks, in words: "verticality 0.6 m", "speed 7 rad/s"."""
    return f"{quantity.replace('_', ' ')} {target:.4g} {'rad/s' if quantity == 'speed' else 'm'}"


def apart(a: float, b: float, digits: int = 3) -> tuple[str, str]:
    """`a` with the fewest decimals (at least `digits`) that tell it from `b`, and `b` as it
    was given (:g where that is exact), so a refusal never reads "needs 14.124 rad/s, above
    the limit 14.1242 rad/s"."""
    for d in range(digits, 12):
        if f"{a:.{d}f}" != f"{b:.{d}f}":
            break
    b_txt = f"{b:g}" if float(f"{b:g}") == b else f"{b:.{d}f}"
    return f"{a:.{d}f}", b_txt
