"""The simulated ECU of a whole car: every corner's signals on the bus, in real time.

Like the one-corner ECU (`sim_ecu.ecu`), the car is open loop: its trajectory is
integrated before the frames start (at 0.1 ms, sampled at 1 kHz) and cached on
disk, and the frames leave at their cycle times on absolute monotonic deadlines,
each carrying the sensor sample of its send time, with counters and checksums.

It sends the ABS reference speed (VehicleSpeed), all four wheel speeds and brake
torques, the brake pressures (torque over a gain), the accelerometer
(VehicleMotion), the drive and engine torques with the gear (DriveTorque) and,
if asked, the GNSS speed. WheelSpeedsRear and BrakeTorqueRear follow the cycle
time of their front messages (unless overridden), so every wheel reaches the
observer at its rate: at the DBC's 1 ms that is five messages per millisecond,
about two thirds of a 1 Mbit/s bus.

Faults work as for one corner; a stuck or corrupt wheel-speed or brake-torque
fault hits the configured corner's signal, and the car adds the long-accel,
drive-torque and gnss-speed sensors.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import car as car_mod
from . import car_scenarios as car_sc_mod
from .car import CORNERS
from .car_scenarios import CAR_TRUTH_COLUMNS, CarScenario, CarTruth, car_truth_table, run_car
from .car_sensors import KMH_PER_MPS, CarMeasurements, CarSensorSpec, measure_car
from .ecu import DEFAULT_BRAKE_GAIN_NM_PER_BAR, SAMPLE_RATE_HZ, Faults, FrameSender, cache_dir
from .truth_log import CAR_TRUTH_SCHEMA, CAR_TRUTH_TOPIC

CAR_MESSAGES = (
    "VehicleSpeed",
    "WheelSpeedsFront",
    "WheelSpeedsRear",
    "BrakeTorqueFront",
    "BrakeTorqueRear",
    "BrakePressure",
    "VehicleMotion",
    "DriveTorque",
)
"""Messages the car's ECU always sends."""

GNSS_MESSAGE = "GnssSpeed"
"""Sent only when the configuration asks for GNSS."""

REAR_FOLLOWS_FRONT = {
    "WheelSpeedsRear": "WheelSpeedsFront",
    "BrakeTorqueRear": "BrakeTorqueFront",
}
"""Rear messages whose default cycle time is their front message's."""

CAR_SENSOR_SIGNALS: dict[str, tuple[tuple[str, str], ...]] = {
    "vehicle-speed": (("VehicleSpeed", "VehicleSpeed"),),
    "wheel-speed": (("WheelSpeedsFront", "WheelSpeed_{c}"), ("WheelSpeedsRear", "WheelSpeed_{c}")),
    "brake-torque": (
        ("BrakeTorqueFront", "BrakeTorque_{c}"),
        ("BrakeTorqueRear", "BrakeTorque_{c}"),
    ),
    "long-accel": (("VehicleMotion", "LongAccel"),),
    "drive-torque": (("DriveTorque", "WheelTorqueDrive"),),
    "gnss-speed": (("GnssSpeed", "GnssSpeed"),),
}
"""The signals that carry each sensor of the car; "{c}" is the faulted corner."""

CAR_TRUTH_FIELDS = ("t_s", "t_wall_s", *CAR_TRUTH_COLUMNS[1:], "accel_bias_mps2")
"""Columns of the truth of a real-time car run: the recorded car truth with the wall-clock
time, and the accelerometer's bias (constant over the run)."""


@dataclass(frozen=True)
class CarEcuConfig:
    """What the car's simulated ECU sends.

    Parameters
    ----------
    scenario : CarScenario
        The scenario.
    sensors : CarSensorSpec
        Noise, resolutions and rates.
    gnss : bool
        Whether the GNSS speed is sent.
    corner : str
        The corner a wheel-speed or brake-torque fault hits.
    duration_s : float, optional
        Run length [s]; the scenario's by default. Longer runs repeat the scenario.
    cycle_s : dict of str to float
        Cycle-time overrides by message name [s].
    brake_gain_nm_per_bar : float
        Brake torque per unit of brake pressure [N m/bar].
    faults : Faults
        Faults to inject.
    dbc : Path, optional
        The DBC (the project's by default).
    """

    scenario: CarScenario
    sensors: CarSensorSpec
    gnss: bool = False
    corner: str = "FL"
    duration_s: float | None = None
    cycle_s: dict[str, float] = field(default_factory=dict)
    brake_gain_nm_per_bar: float = DEFAULT_BRAKE_GAIN_NM_PER_BAR
    faults: Faults = Faults()
    dbc: Path | None = None

    def __post_init__(self) -> None:
        if self.corner not in CORNERS:
            raise ValueError(f"corner must be one of {', '.join(CORNERS)}, got {self.corner!r}")
        for name, cyc in self.cycle_s.items():
            if not cyc > 0.0:
                raise ValueError(f"cycle time of {name} must be > 0, got {cyc}")
        if not self.brake_gain_nm_per_bar > 0.0:
            raise ValueError("brake gain must be > 0")


def _code_hash() -> str:
    h = hashlib.sha256()
    for mod in (car_mod, car_sc_mod):
        h.update(inspect.getsource(mod).encode())
    return h.hexdigest()[:16]


def cached_car_truth(
    scenario: CarScenario, progress: Callable[[float], None] | None = None
) -> CarTruth:
    """The scenario's trajectory at 1 kHz, from the cache or integrated (and cached)."""
    key = hashlib.sha256(
        (repr(asdict(scenario)) + _code_hash() + repr(SAMPLE_RATE_HZ)).encode()
    ).hexdigest()[:20]
    path = cache_dir() / "car-truth" / f"{scenario.name}-{key}.npz"
    if path.is_file():
        try:
            with np.load(path) as z:
                return CarTruth.from_arrays({name: z[name] for name in z.files}, scenario)
        except (OSError, KeyError, ValueError):
            pass
    truth = run_car(scenario, SAMPLE_RATE_HZ, progress=progress)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
        arrays: dict[str, Any] = truth.arrays()
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only cache only costs the integration next time
    return truth


class CarEcu(FrameSender):
    """Sends a whole car's frames for one scenario.

    Parameters
    ----------
    cfg : CarEcuConfig
        Scenario, sensors, faults.
    truth : CarTruth, optional
        Precomputed trajectory at 1 kHz (`cached_car_truth` if omitted).
    """

    truth_topic = CAR_TRUTH_TOPIC
    truth_schema = CAR_TRUTH_SCHEMA

    def __init__(self, cfg: CarEcuConfig, truth: CarTruth | None = None) -> None:
        self.cfg = cfg
        self.truth = truth if truth is not None else cached_car_truth(cfg.scenario)
        self.meas: CarMeasurements = measure_car(self.truth, cfg.sensors, SAMPLE_RATE_HZ)
        names = CAR_MESSAGES + ((GNSS_MESSAGE,) if cfg.gnss else ())
        super().__init__(
            names,
            cfg.cycle_s,
            cfg.faults,
            cfg.corner,
            cfg.duration_s if cfg.duration_s is not None else cfg.scenario.duration_s,
            cfg.dbc,
            CAR_SENSOR_SIGNALS,
        )
        for rear, front in REAR_FOLLOWS_FRONT.items():
            if rear not in cfg.cycle_s:
                self.cycle_s[rear] = self.cycle_s[front]
        self._n = self.truth.t_s.shape[0]
        self._corner = CORNERS.index(cfg.corner)

    # -- values ---------------------------------------------------------------------------

    def _index(self, t_s: float) -> int:
        """Sample index at scenario time t (the latest sample at or before it; a longer run
        repeats the scenario)."""
        k = int(math.floor(t_s * SAMPLE_RATE_HZ + 1e-9))
        period = self._n - 1
        return k % period if k >= period else k

    def _sample(self, sensor: str, t_s: float) -> int:
        """Index of the sample a sensor shows at time t, with a stuck fault applied."""
        return self._index(self.stuck_time(sensor, t_s))

    def _per_corner(self, values: np.ndarray, sensor: str, t_s: float) -> np.ndarray:
        """A per-corner signal at time t, the faulted corner's with its stuck fault."""
        out = values[self._index(t_s)].copy()
        out[self._corner] = values[self._sample(sensor, t_s), self._corner]
        return out

    def sensor(self, name: str, t_s: float) -> float:
        """A sensor's reading at time t (a corner sensor's at the configured corner)."""
        m = self.meas
        k = self._sample(name, t_s)
        if name == "wheel-speed":
            return float(m.wheel_speed_radps[k, self._corner])
        if name == "brake-torque":
            return float(m.brake_torque_nm[k, self._corner])
        series = {
            "vehicle-speed": m.vehicle_speed_mps,
            "long-accel": m.long_accel_mps2,
            "drive-torque": m.drive_torque_nm,
            "gnss-speed": m.gnss_speed_mps,
        }
        return float(series[name][k])

    def values(self, message: str, t_s: float) -> dict[str, float]:
        """Signal values of a car message at time t (signal names of the project's DBC)."""
        m = self.meas
        k = self._index(t_s)
        if message == "VehicleSpeed":
            return {"VehicleSpeed": self.sensor("vehicle-speed", t_s) * KMH_PER_MPS}
        if message in ("WheelSpeedsFront", "WheelSpeedsRear"):
            wheel = self._per_corner(m.wheel_speed_radps, "wheel-speed", t_s)
            pair = CORNERS[:2] if message == "WheelSpeedsFront" else CORNERS[2:]
            return {f"WheelSpeed_{c}": float(wheel[CORNERS.index(c)]) for c in pair}
        torque = self._per_corner(m.brake_torque_nm, "brake-torque", t_s)
        if message in ("BrakeTorqueFront", "BrakeTorqueRear"):
            pair = CORNERS[:2] if message == "BrakeTorqueFront" else CORNERS[2:]
            return {f"BrakeTorque_{c}": float(torque[CORNERS.index(c)]) for c in pair}
        if message == "BrakePressure":
            gain = self.cfg.brake_gain_nm_per_bar
            return {f"BrakePressure_{c}": float(torque[i]) / gain for i, c in enumerate(CORNERS)}
        if message == "VehicleMotion":
            return {
                "LongAccel": self.sensor("long-accel", t_s),
                "LatAccel": float(m.lat_accel_mps2[k]),
            }
        if message == "DriveTorque":
            return {
                "WheelTorqueDrive": self.sensor("drive-torque", t_s),
                "EngineTorque": float(m.engine_torque_nm[k]),
                "Gear": float(m.gear[k]),
            }
        if message == GNSS_MESSAGE:
            return {
                "GnssSpeed": self.sensor("gnss-speed", t_s) * KMH_PER_MPS,
                "GnssSpeedAccuracy": self.cfg.sensors.gnss_sigma_mps,
            }
        raise ValueError(f"the car's ECU does not send {message}")

    # -- truth ----------------------------------------------------------------------------

    def truth_rows(self) -> np.ndarray:
        """The ground truth over the run as rows of `truth_fields`."""
        n = int(math.floor(self.duration_s * SAMPLE_RATE_HZ + 1e-9)) + 1
        t = np.arange(n) / SAMPLE_RATE_HZ
        k = np.array([self._index(x) for x in t])
        table = car_truth_table(self.truth, k)
        bias = np.full(n, self.cfg.sensors.accel_bias_mps2)
        return np.column_stack([t, self.t0_wall_ns * 1e-9 + t, table[:, 1:], bias])

    @property
    def truth_fields(self) -> tuple[str, ...]:
        """Columns of `truth_rows`."""
        return CAR_TRUTH_FIELDS

    def truth_metadata(self) -> dict[str, str]:
        """What a truth log records about the run."""
        return {
            "scenario": self.cfg.scenario.name,
            "corner": self.cfg.corner,
            "gnss": str(self.cfg.gnss).lower(),
            "seed": str(self.cfg.sensors.seed),
            "sensors": json.dumps(asdict(self.cfg.sensors)),
            "t0_wall_ns": str(self.t0_wall_ns),
            "t0_monotonic_ns": str(self.t0_mono_ns),
        }
