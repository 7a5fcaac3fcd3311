"""The estimate in the terms of COVESA's Vehicle Signal Specification (VSS).

VSS has the car's road friction as ``Vehicle.ADAS.ESC.RoadFriction`` with three sensors,
``MostProbable``, ``LowerBound`` and ``UpperBound``: floats in percent, 0 for no friction and
100 for the most, the lower bound with a 5% chance that the friction is below it and the upper
bound with a 95% chance. The project's 90% band of xi has exactly those quantiles. VSS lacks
a per-wheel friction; ``vss/friction-estimator.vspec`` adds one, ``RoadFriction`` with the same
three sensors under each wheel, ``Vehicle.Chassis.Axle.Row1.Wheel.Left`` for the front left
corner and so on (`CORNER_BRANCHES`).

**The conversion.** In the model the tyre's peak adhesion is the Stribeck curve's maximum
divided by xi, so the friction a road offers, relative to dry asphalt (xi = 1 on the paper's
scale), is 1 / xi. RoadFriction in percent is

    100 * min(1, 1 / xi)

(grippier than dry asphalt reads 100, the most). Friction falls as xi rises, so the lower bound
comes from the band's upper end: ``LowerBound = 100 / xi_hi``, ``UpperBound = 100 / xi_lo``.

**On Zenoh** the three values go on the key expressions that Eclipse KUKSA's Zenoh provider
(``kuksa-incubation/zenoh-kuksa-provider``) maps onto the databroker: the VSS path with its
dots as slashes (``Vehicle/ADAS/ESC/RoadFriction/MostProbable``), the value as UTF-8 text,
encoding ``text/plain``, and the attachment ``currentValue`` (a sensor's current value). Only
valid estimates are published: VSS has no validity flag, and a value that is not trustworthy
is left out rather than sent (the databroker's timestamp then tells a reader its age).
"""

from __future__ import annotations

import math

ESC_BRANCH = "Vehicle.ADAS.ESC.RoadFriction"
CORNER_BRANCHES = {
    "FL": "Vehicle.Chassis.Axle.Row1.Wheel.Left.RoadFriction",
    "FR": "Vehicle.Chassis.Axle.Row1.Wheel.Right.RoadFriction",
    "RL": "Vehicle.Chassis.Axle.Row2.Wheel.Left.RoadFriction",
    "RR": "Vehicle.Chassis.Axle.Row2.Wheel.Right.RoadFriction",
}
"""Each corner's branch in the overlay (VSS numbers axles from the front, Row1)."""
LEAVES = ("MostProbable", "LowerBound", "UpperBound")
ATTACHMENT = b"currentValue"
"""What KUKSA's Zenoh provider reads as a sensor's current value."""
DRY_XI = 1.0
"""xi of dry asphalt on the paper's scale: 100% friction."""


def percent(xi: float) -> float:
    """RoadFriction [%] of an adhesion xi: 100 min(1, 1 / xi); NaN for no finite, positive xi."""
    if not (math.isfinite(xi) and xi > 0.0):
        return math.nan
    return 100.0 * min(1.0, DRY_XI / xi)


def road_friction(xi: float, xi_lo: float, xi_hi: float) -> tuple[float, float, float]:
    """(MostProbable, LowerBound, UpperBound) [%] of xi and its 90% band."""
    return percent(xi), percent(xi_hi), percent(xi_lo)


def key(path: str, prefix: str = "") -> str:
    """The Zenoh key of a VSS path: its dots as slashes, under ``prefix`` if one is given."""
    k = path.replace(".", "/")
    return f"{prefix}/{k}" if prefix else k
