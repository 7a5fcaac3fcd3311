"""From the receive path's state to the pipeline's `Inputs` of a period."""

from __future__ import annotations

import math

import numpy as np

from estimator_svc.adapters.can.rx import InputParser
from estimator_svc.core.vehicle import CORNERS

from .car_pipeline import CarInputs
from .config import ServiceConfig
from .pipeline import Inputs

VEHICLE_SPEED = "vehicle_speed"
WHEEL_SPEED = "wheel_speed"
BRAKE = "brake"
INPUT_NAMES = (VEHICLE_SPEED, WHEEL_SPEED, BRAKE)


class InputReader:
    """Reads one period's inputs from an `InputParser`.

    The wheel speed counts as fresh when the parser holds a sample the pipeline has not been
    handed as valid yet (a sample that arrived while another input was invalid is still new
    when the inputs become valid).
    """

    def __init__(self, parser: InputParser) -> None:
        self.parser = parser
        self.wheels = [WHEEL_SPEED]
        self._seen_seq = 0

    def read(self) -> Inputs:
        p = self.parser
        valid = p.valid(VEHICLE_SPEED) and p.valid(WHEEL_SPEED) and p.valid(BRAKE)
        seq = p.seq(WHEEL_SPEED)
        fresh = seq != self._seen_seq
        if valid:
            self._seen_seq = seq
        return Inputs(p.value(VEHICLE_SPEED), p.value(WHEEL_SPEED), p.value(BRAKE), valid, fresh)

    def invalid_names(self) -> list[str]:
        """The inputs that are not valid now."""
        return [n for n in INPUT_NAMES if not self.parser.valid(n)]


class CarInputReader:
    """Reads one period's inputs of a car from an `InputParser`.

    Each wheel speed counts as fresh as in `InputReader`. The brake torque of each corner is
    its own input, its axle's half or its share of the car's total (``car.brake_front_share``),
    times its ``brake_gain``; the drive torque is the input times ``car.drive_ratio``.

    Parameters
    ----------
    parser : InputParser
        The receive path.
    cfg : ServiceConfig
        A configuration with ``estimator.corners``.
    """

    def __init__(self, parser: InputParser, cfg: ServiceConfig) -> None:
        self.parser = parser
        self.corners = cfg.estimator.corners
        self.wheels = [f"wheel_speed_{c.lower()}" for c in self.corners]
        mapped = set(cfg.inputs)
        car = cfg.car
        gains = car.params.brake_gain[[CORNERS.index(c) for c in self.corners]]
        front = np.array([c.startswith("F") for c in self.corners])
        if "brake_total" in mapped:
            share = np.where(front, car.brake_front_share, 1.0 - car.brake_front_share)
            self.brakes = ["brake_total"] * len(self.corners)
            self.brake_factor = 0.5 * share * gains
        elif {"brake_front", "brake_rear"} & mapped:
            self.brakes = ["brake_front" if f else "brake_rear" for f in front]
            self.brake_factor = 0.5 * gains
        else:
            self.brakes = [f"brake_{c.lower()}" for c in self.corners]
            self.brake_factor = gains
        self.drive = "drive_torque" if "drive_torque" in mapped else None
        self.drive_ratio = car.drive_ratio
        self.speed = VEHICLE_SPEED if VEHICLE_SPEED in mapped else None
        self.needed = [*self.wheels, *dict.fromkeys(self.brakes), "long_accel"]
        if self.drive is not None:
            self.needed.append(self.drive)
        if self.speed is not None and cfg.reference.vehicle_speed == "independent":
            self.needed.append(self.speed)
        self._seen_seq = np.zeros(len(self.corners), dtype=int)
        self._speed_seq = 0

    def read(self) -> CarInputs:
        p = self.parser
        valid = all(p.valid(n) for n in self.needed)
        seq = np.array([p.seq(n) for n in self.wheels])
        fresh = seq != self._seen_seq
        speed = math.nan
        speed_fresh = False
        if self.speed is not None:
            speed = p.value(self.speed)
            s = p.seq(self.speed)
            speed_fresh = s != self._speed_seq
            if valid:
                self._speed_seq = s
        if valid:
            self._seen_seq = seq
        brakes = np.array([p.value(n) for n in self.brakes]) * self.brake_factor
        drive = p.value(self.drive) * self.drive_ratio if self.drive is not None else math.nan
        return CarInputs(
            wheel_radps=np.array([p.value(n) for n in self.wheels]),
            fresh=fresh,
            brake_nm=brakes,
            drive_nm=drive,
            accel_mps2=p.value("long_accel"),
            speed_mps=speed,
            speed_fresh=speed_fresh,
            valid=valid,
        )

    def invalid_names(self) -> list[str]:
        """The inputs that are not valid now."""
        return [n for n in self.needed if not self.parser.valid(n)]
