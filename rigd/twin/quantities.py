"""The shapes a schedule may ask for, and the field of the twin's (and cameras') figures that
holds each: one place, so the planner, the outer loop and the results agree."""

QUANTITIES = {"verticality": "verticality_m", "tip_radius": "tip_radius_m"}   # and "speed": a speed on a branch


def field_of(quantity: str) -> str:
    """The figure's field name of a shape quantity ("tip_radius" -> "tip_radius_m")."""
    return QUANTITIES[quantity]
