"""What a whole car's sensors report: wheel speeds, an ABS reference speed, an accelerometer,
brake and drive torques and a GNSS speed.

Every signal is sampled on the observer's grid at its own rate (an integer divisor of the
observer rate) and held between its samples, with a flag saying whether a sample is fresh,
as `sim_ecu.sensors.measure` does for one corner. Noise is Gaussian and seeded; values are
then rounded to the DBC's resolution (a resolution of 0 leaves them exact).

* Wheel speeds: the ring speed of each corner plus noise.
* Vehicle speed, computed from the wheel speed signals the way an ABS computes its
  reference speed, so it carries the wheels' slip (`abs_reference_speed`).
* Longitudinal acceleration: what an accelerometer fixed to the body reads, the
  acceleration plus gravity's component along the road, a ``+ g sin(grade)``, plus a bias
  that is constant over a run and noise. The lateral acceleration is noise only (the car
  drives straight).
* Brake torque per wheel and drive torque at the driven wheels (total), after the
  actuator and drivetrain lags, with the engine torque and the engaged gear: rounded only.
* GNSS speed: the horizontal speed ``v cos(grade)`` some latency ago, plus noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from enum import IntEnum

import numpy as np

from .car_scenarios import CarTruth
from .scenarios import NoiseModel
from .sensors import _divisor, _hold

KMH_PER_MPS = 3.6

WHEEL_SIGMA_RADPS = 0.02
ACCEL_SIGMA_MPS2 = 0.05
GNSS_SIGMA_MPS = 0.05
"""Gaussian noise of the wheel speeds, the accelerometer and the GNSS speed."""

ACCEL_BIAS_RANGE_MPS2 = (0.05, 0.15)
"""The accelerometer's bias magnitude is drawn uniformly from this range, its sign at random."""

GNSS_LATENCY_S = 0.1
"""Age of a GNSS speed when it is reported: one period of a 10 Hz receiver [s]."""

ABS_BRAKE_THRESHOLD_NM = 20.0
ABS_DRIVE_THRESHOLD_NM = 20.0
"""Total brake torque, and drive torque, above which the ABS considers the car braked or
driven [N m]."""

_BIAS_STREAM = 1
"""Second entropy word of the accelerometer bias's generator, apart from the noise's."""


class AbsMode(IntEnum):
    """Which wheels the ABS reference speed is computed from."""

    COASTING = 0
    """Neither braked nor driven: the mean of the four wheels."""
    TRACTION = 1
    """Driven: the mean of the non-driven wheels (the slowest wheel with all-wheel drive)."""
    BRAKING = 2
    """Braked, or held back by the engine: the fastest wheel, the least slipping."""


@dataclass(frozen=True)
class CarSensorSpec:
    """Noise, resolutions and sample rates of a whole car's sensors.

    Parameters
    ----------
    seed : int
        Seed of the noise generator.
    wheel_sigma_radps, wheel_lsb_radps, wheel_rate_hz : float
        Wheel speed noise [rad/s], resolution [rad/s] and rate [Hz].
    speed_lsb_mps, speed_rate_hz : float
        ABS reference speed resolution [m/s] and rate [Hz].
    abs_brake_threshold_nm, abs_drive_threshold_nm : float
        Brake and drive torque above which the ABS is in its braking or traction mode [N m].
    accel_sigma_mps2, accel_bias_mps2, accel_lsb_mps2, accel_rate_hz : float
        Accelerometer noise [m/s^2], bias [m/s^2], resolution [m/s^2] and rate [Hz].
    brake_lsb_nm, brake_rate_hz : float
        Brake torque resolution [N m] and rate [Hz].
    drive_lsb_nm, engine_lsb_nm, drive_rate_hz : float
        Drive and engine torque resolutions [N m] and their rate [Hz].
    gnss_sigma_mps, gnss_lsb_mps, gnss_rate_hz, gnss_latency_s : float
        GNSS speed noise [m/s], resolution [m/s], rate [Hz] and latency [s].
    """

    seed: int
    wheel_sigma_radps: float
    wheel_lsb_radps: float
    wheel_rate_hz: float
    speed_lsb_mps: float
    speed_rate_hz: float
    abs_brake_threshold_nm: float
    abs_drive_threshold_nm: float
    accel_sigma_mps2: float
    accel_bias_mps2: float
    accel_lsb_mps2: float
    accel_rate_hz: float
    brake_lsb_nm: float
    brake_rate_hz: float
    drive_lsb_nm: float
    engine_lsb_nm: float
    drive_rate_hz: float
    gnss_sigma_mps: float
    gnss_lsb_mps: float
    gnss_rate_hz: float
    gnss_latency_s: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "seed":
                continue
            if not math.isfinite(value):
                raise ValueError(f"car sensor {f.name} must be finite, got {value!r}")
            if f.name.endswith("_rate_hz") and not value > 0.0:
                raise ValueError(f"car sensor {f.name} must be > 0, got {value!r}")
            if f.name != "accel_bias_mps2" and value < 0.0:
                raise ValueError(f"car sensor {f.name} must be >= 0, got {value!r}")


def default_car_sensors(model: NoiseModel, seed: int) -> CarSensorSpec:
    """A car's sensors at the DBC's resolutions and cycle times.

    Under `NoiseModel.REALISTIC`: Gaussian noise (wheel 0.02 rad/s, accelerometer
    0.05 m/s^2, GNSS 0.05 m/s), an accelerometer bias of 0.05 to 0.15 m/s^2 of either sign
    drawn from the seed, and rounding to the DBC's resolutions. Under `NoiseModel.NONE`:
    exact values, no bias. Wheel speeds, vehicle speed and brake torques at 1 kHz,
    acceleration and drive torque at 100 Hz, GNSS at 10 Hz, 100 ms old.

    Raises
    ------
    ValueError
        For `NoiseModel.PAPER`, which is defined for one corner's two outputs only.
    """
    if model is NoiseModel.PAPER:
        raise ValueError("whole-car sensors take noise 'none' or 'realistic', not 'paper'")
    noisy = model is NoiseModel.REALISTIC
    rng = np.random.default_rng((seed, _BIAS_STREAM))
    bias = float(rng.uniform(*ACCEL_BIAS_RANGE_MPS2) * rng.choice((-1.0, 1.0)))
    return CarSensorSpec(
        seed=seed,
        wheel_sigma_radps=WHEEL_SIGMA_RADPS if noisy else 0.0,
        wheel_lsb_radps=0.005 if noisy else 0.0,
        wheel_rate_hz=1000.0,
        speed_lsb_mps=0.01 / KMH_PER_MPS if noisy else 0.0,
        speed_rate_hz=1000.0,
        abs_brake_threshold_nm=ABS_BRAKE_THRESHOLD_NM,
        abs_drive_threshold_nm=ABS_DRIVE_THRESHOLD_NM,
        accel_sigma_mps2=ACCEL_SIGMA_MPS2 if noisy else 0.0,
        accel_bias_mps2=bias if noisy else 0.0,
        accel_lsb_mps2=0.001 if noisy else 0.0,
        accel_rate_hz=100.0,
        brake_lsb_nm=0.25 if noisy else 0.0,
        brake_rate_hz=1000.0,
        drive_lsb_nm=0.5 if noisy else 0.0,
        engine_lsb_nm=0.1 if noisy else 0.0,
        drive_rate_hz=100.0,
        gnss_sigma_mps=GNSS_SIGMA_MPS if noisy else 0.0,
        gnss_lsb_mps=0.01 / KMH_PER_MPS if noisy else 0.0,
        gnss_rate_hz=10.0,
        gnss_latency_s=GNSS_LATENCY_S,
    )


@dataclass(frozen=True)
class CarMeasurements:
    """A car's sensor signals on the observer's grid (held between their own samples).

    Per-corner arrays are (K, 4) in the order FL, FR, RL, RR.

    Attributes
    ----------
    t_s : ndarray (K,)
        Observer step times [s].
    wheel_speed_radps : ndarray (K, 4)
        Wheel speeds [rad/s].
    vehicle_speed_mps : ndarray (K,)
        ABS reference speed [m/s].
    abs_mode : ndarray of int (K,)
        The `AbsMode` the reference speed was computed in.
    long_accel_mps2, lat_accel_mps2 : ndarray (K,)
        Accelerometer readings [m/s^2].
    brake_torque_nm : ndarray (K, 4)
        Brake torque per wheel [N m].
    drive_torque_nm : ndarray (K,)
        Drive torque at the driven wheels, total [N m].
    engine_torque_nm : ndarray (K,)
        Engine torque [N m].
    gear : ndarray of int (K,)
        Engaged gear.
    gnss_speed_mps : ndarray (K,)
        GNSS ground speed [m/s].
    fresh_wheel, fresh_speed, fresh_accel, fresh_brake, fresh_drive, fresh_gnss : ndarray (K,)
        Whether each signal has a new sample at the step.
    """

    t_s: np.ndarray
    wheel_speed_radps: np.ndarray
    vehicle_speed_mps: np.ndarray
    abs_mode: np.ndarray
    long_accel_mps2: np.ndarray
    lat_accel_mps2: np.ndarray
    brake_torque_nm: np.ndarray
    drive_torque_nm: np.ndarray
    engine_torque_nm: np.ndarray
    gear: np.ndarray
    gnss_speed_mps: np.ndarray
    fresh_wheel: np.ndarray
    fresh_speed: np.ndarray
    fresh_accel: np.ndarray
    fresh_brake: np.ndarray
    fresh_drive: np.ndarray
    fresh_gnss: np.ndarray


def abs_modes(
    brake_torque_nm: np.ndarray,
    drive_torque_nm: np.ndarray,
    brake_threshold_nm: float,
    drive_threshold_nm: float,
) -> np.ndarray:
    """The ABS's mode at each sample from what its controller knows.

    Parameters
    ----------
    brake_torque_nm : ndarray (K, 4)
        Brake torque per wheel [N m].
    drive_torque_nm : ndarray (K,)
        Drive torque at the driven wheels, total [N m]; negative when the engine brakes.
    brake_threshold_nm, drive_threshold_nm : float
        Total brake torque and drive torque above which the car counts as braked or driven.
    """
    braking = (np.sum(brake_torque_nm, axis=1) > brake_threshold_nm) | (
        drive_torque_nm < -drive_threshold_nm
    )
    traction = ~braking & (drive_torque_nm > drive_threshold_nm)
    mode = np.full(drive_torque_nm.shape, AbsMode.COASTING, dtype=np.int64)
    mode[traction] = AbsMode.TRACTION
    mode[braking] = AbsMode.BRAKING
    return mode


def abs_reference_speed(
    wheel_speed_radps: np.ndarray, radius_m: np.ndarray, mode: np.ndarray, driven: np.ndarray
) -> np.ndarray:
    """Vehicle speed computed from the wheels, as an ABS computes its reference speed.

    A braked wheel turns slower than the ground and a driven one faster, so the ABS takes
    the wheels that slip least: under braking the fastest wheel; in traction the mean of
    the non-driven wheels (with all four driven, the slowest); otherwise the mean of all
    four. The result carries those wheels' slip: four braked wheels all slipping read low.

    Parameters
    ----------
    wheel_speed_radps : ndarray (K, 4)
        Wheel speed signals [rad/s].
    radius_m : ndarray (4,)
        Rolling radius of each wheel, as the ABS is calibrated [m].
    mode : ndarray of int (K,)
        `AbsMode` at each sample.
    driven : ndarray of bool (4,)
        Which wheels are driven.
    """
    speeds = wheel_speed_radps * radius_m[None, :]
    free = ~driven
    traction = np.mean(speeds[:, free], axis=1) if free.any() else np.min(speeds, axis=1)
    return np.where(
        mode == AbsMode.BRAKING,
        np.max(speeds, axis=1),
        np.where(mode == AbsMode.TRACTION, traction, np.mean(speeds, axis=1)),
    )


def _quantise(values: np.ndarray, lsb: float) -> np.ndarray:
    return values if lsb == 0.0 else np.round(values / lsb) * lsb


def measure_car(truth: CarTruth, spec: CarSensorSpec, observer_rate_hz: float) -> CarMeasurements:
    """Sample, hold, corrupt and quantise a car's signals for an observer at a given rate.

    Parameters
    ----------
    truth : CarTruth
        The car's trajectory sampled at the observer rate.
    spec : CarSensorSpec
        Noise, resolutions and rates.
    observer_rate_hz : float
        Observer rate [Hz]; must equal the rate at which ``truth`` was sampled.
    """
    dt = float(truth.t_s[1] - truth.t_s[0])
    if not math.isclose(dt * observer_rate_hz, 1.0, rel_tol=1e-6):
        raise ValueError("truth must be sampled at the observer rate")
    params = truth.scenario.params
    n = truth.t_s.size
    rng = np.random.default_rng(spec.seed)
    wheel_noise = rng.normal(0.0, 1.0, (n, 4)) * spec.wheel_sigma_radps
    accel_noise = rng.normal(0.0, 1.0, (n, 2)) * spec.accel_sigma_mps2
    gnss_noise = rng.normal(0.0, 1.0, n) * spec.gnss_sigma_mps

    def every(rate_hz: float, name: str) -> int:
        return _divisor(observer_rate_hz, rate_hz, name)

    wheel = _quantise(truth.wheel_speed_radps + wheel_noise, spec.wheel_lsb_radps)
    wheel, fresh_wheel = _hold(wheel, every(spec.wheel_rate_hz, "wheel speed"))

    drive_total = truth.drive_torque_total_nm
    mode = abs_modes(
        truth.brake_torque_nm, drive_total, spec.abs_brake_threshold_nm, spec.abs_drive_threshold_nm
    )
    speed = _quantise(
        abs_reference_speed(wheel, params.radius_m, mode, params.driven), spec.speed_lsb_mps
    )
    speed, fresh_speed = _hold(speed, every(spec.speed_rate_hz, "vehicle speed"))
    mode, _ = _hold(mode, every(spec.speed_rate_hz, "vehicle speed"))

    g = params.gravity_mps2
    specific = truth.a_mps2 + g * np.sin(truth.grade_rad) + spec.accel_bias_mps2
    accel_every = every(spec.accel_rate_hz, "acceleration")
    long_accel, fresh_accel = _hold(
        _quantise(specific + accel_noise[:, 0], spec.accel_lsb_mps2), accel_every
    )
    lat_accel, _ = _hold(_quantise(accel_noise[:, 1], spec.accel_lsb_mps2), accel_every)

    brake, fresh_brake = _hold(
        _quantise(truth.brake_torque_nm, spec.brake_lsb_nm), every(spec.brake_rate_hz, "brake")
    )
    drive_every = every(spec.drive_rate_hz, "drive torque")
    drive, fresh_drive = _hold(_quantise(drive_total, spec.drive_lsb_nm), drive_every)
    engine, _ = _hold(_quantise(truth.engine_torque_nm, spec.engine_lsb_nm), drive_every)
    gear, _ = _hold(truth.gear, drive_every)

    # A GNSS sample reports the horizontal speed the latency before it (the run's start
    # before that), rounded to the observer's grid.
    lag = int(round(spec.gnss_latency_s * observer_rate_hz))
    past = np.maximum(np.arange(n) - lag, 0)
    ground = truth.v_mps[past] * np.cos(truth.grade_rad[past])
    gnss, fresh_gnss = _hold(
        _quantise(ground + gnss_noise, spec.gnss_lsb_mps), every(spec.gnss_rate_hz, "GNSS speed")
    )
    return CarMeasurements(
        t_s=truth.t_s,
        wheel_speed_radps=wheel,
        vehicle_speed_mps=speed,
        abs_mode=mode,
        long_accel_mps2=long_accel,
        lat_accel_mps2=lat_accel,
        brake_torque_nm=brake,
        drive_torque_nm=drive,
        engine_torque_nm=engine,
        gear=gear,
        gnss_speed_mps=gnss,
        fresh_wheel=fresh_wheel,
        fresh_speed=fresh_speed,
        fresh_accel=fresh_accel,
        fresh_brake=fresh_brake,
        fresh_drive=fresh_drive,
        fresh_gnss=fresh_gnss,
    )
