"""Unit strings of DBC signals and their factors to the units the observer uses.

The observer works in m/s, rad/s, N m; brake pressure is converted to bar and
multiplied by a configured gain [N m/bar]. Unit strings are matched after
lower-casing and removing spaces, dots and middle dots, so "N m", "Nm",
"N.m" and "N·m" are the same unit.
"""

from __future__ import annotations

import enum
import math


class Quantity(enum.Enum):
    """What a mapped signal measures."""

    LINEAR_SPEED = "linear speed"
    ANGULAR_SPEED = "angular speed"
    TORQUE = "torque"
    PRESSURE = "pressure"
    ACCELERATION = "acceleration"
    DIMENSIONLESS = "dimensionless"


_FACTORS: dict[Quantity, dict[str, float]] = {
    Quantity.LINEAR_SPEED: {
        "m/s": 1.0,
        "mps": 1.0,
        "km/h": 1.0 / 3.6,
        "kph": 1.0 / 3.6,
        "kmh": 1.0 / 3.6,
        "mph": 0.44704,
    },
    Quantity.ANGULAR_SPEED: {
        "rad/s": 1.0,
        "1/s": 1.0,
        "rpm": 2.0 * math.pi / 60.0,
        "1/min": 2.0 * math.pi / 60.0,
        "u/min": 2.0 * math.pi / 60.0,
        "deg/s": math.pi / 180.0,
        "°/s": math.pi / 180.0,
    },
    Quantity.TORQUE: {"nm": 1.0, "knm": 1000.0},
    Quantity.PRESSURE: {
        "bar": 1.0,
        "mbar": 1e-3,
        "kpa": 0.01,
        "mpa": 10.0,
        "pa": 1e-5,
        "psi": 0.0689475729,
    },
    Quantity.ACCELERATION: {
        "m/s^2": 1.0,
        "m/s2": 1.0,
        "m/s²": 1.0,
        "mps2": 1.0,
        "m/s/s": 1.0,
        "g": 9.80665,
    },
    Quantity.DIMENSIONLESS: {"": 1.0, "-": 1.0, "1": 1.0, "%": 0.01},
}
"""Factor from each unit to the observer's unit of the quantity (pressure: to bar)."""

SI_UNIT = {
    Quantity.LINEAR_SPEED: "m/s",
    Quantity.ANGULAR_SPEED: "rad/s",
    Quantity.TORQUE: "N m",
    Quantity.PRESSURE: "bar",
    Quantity.ACCELERATION: "m/s^2",
    Quantity.DIMENSIONLESS: "1",
}


class UnitError(ValueError):
    """A unit string that is not known for the quantity."""


def normalise(unit: str | None) -> str:
    """The lookup key of a unit string."""
    text = (unit or "").strip().lower()
    for ch in (" ", ".", "·", "*", "_"):
        text = text.replace(ch, "")
    return text


def known_units(quantity: Quantity) -> tuple[str, ...]:
    """The unit strings accepted for a quantity (normalised spelling)."""
    return tuple(_FACTORS[quantity])


def factor(unit: str | None, quantity: Quantity) -> float:
    """Factor that converts a value in ``unit`` to the observer's unit of ``quantity``.

    Raises
    ------
    UnitError
        If the unit is not a known unit of the quantity.
    """
    key = normalise(unit)
    try:
        return _FACTORS[quantity][key]
    except KeyError:
        known = ", ".join(repr(u) for u in known_units(quantity))
        raise UnitError(
            f"unit {unit!r} is not a known {quantity.value} unit (known: {known})"
        ) from None


def classify_speed(unit: str | None) -> Quantity | None:
    """Whether a speed unit is linear or angular; None if it is neither."""
    key = normalise(unit)
    for q in (Quantity.ANGULAR_SPEED, Quantity.LINEAR_SPEED):
        if key in _FACTORS[q]:
            return q
    return None
