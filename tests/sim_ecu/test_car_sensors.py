"""A whole car's sensors: the ABS reference speed, the accelerometer, GNSS, rates,
quantisation at the DBC's resolutions, and seeded noise."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cantools
import numpy as np
import pytest

from sim_ecu.car import REAR_CORNERS
from sim_ecu.car_sensors import (
    ACCEL_BIAS_RANGE_MPS2,
    KMH_PER_MPS,
    AbsMode,
    CarSensorSpec,
    abs_modes,
    abs_reference_speed,
    default_car_sensors,
    measure_car,
)
from sim_ecu.scenarios import NoiseModel
from tests.conftest import car_test_drive

DBC = Path(__file__).resolve().parents[2] / "dbc" / "friction_estimator.dbc"
RATE_HZ = 1000.0
ROUNDING = 1e-9
"""Slack for floating-point rounding in comparisons of values on a grid."""


def _exact() -> CarSensorSpec:
    return default_car_sensors(NoiseModel.NONE, seed=1)


def test_abs_speed_is_the_chosen_wheel_combination() -> None:
    truth = car_test_drive()
    spec = default_car_sensors(NoiseModel.REALISTIC, seed=4)
    m = measure_car(truth, spec, RATE_HZ)
    r = truth.scenario.params.radius_m
    speeds = m.wheel_speed_radps * r
    expected = np.select(
        [m.abs_mode == AbsMode.BRAKING, m.abs_mode == AbsMode.TRACTION],
        [np.max(speeds, axis=1), np.mean(speeds[:, list(REAR_CORNERS)], axis=1)],
        np.mean(speeds, axis=1),
    )
    # Computed from the wheel speed signals the ECU sends, then rounded to 0.01 km/h.
    assert np.all(np.abs(m.vehicle_speed_mps - expected) <= spec.speed_lsb_mps / 2 + ROUNDING)
    assert set(np.unique(m.abs_mode)) == set(AbsMode)
    # The mode follows what the brake and engine controllers know.
    braked = np.sum(truth.brake_torque_nm, axis=1) > spec.abs_brake_threshold_nm
    np.testing.assert_array_equal(m.abs_mode == AbsMode.BRAKING, braked)
    driven = ~braked & (truth.drive_torque_total_nm > spec.abs_drive_threshold_nm)
    np.testing.assert_array_equal(m.abs_mode == AbsMode.TRACTION, driven)


def test_abs_speed_carries_the_slip_under_braking_and_ignores_a_spinning_wheel() -> None:
    truth = car_test_drive()
    m = measure_car(truth, _exact(), RATE_HZ)
    error = m.vehicle_speed_mps - truth.v_mps
    hard = (truth.t_s > 2.0) & (truth.t_s < 2.7)
    # Braking at 1.7 m/s^2: even the least braked wheel (dry, rear) slips about 0.15 m/s.
    assert np.all(error[hard] < -0.1)
    # Full throttle spins the front wheel on snow by several m/s; the rear wheels the ABS
    # uses in traction roll freely: within 5 mm/s of the ground speed.
    spin = (truth.t_s > 0.9) & (truth.t_s < 1.3)
    assert np.all(truth.slip_velocity_mps[spin, 1] < -3.0)
    assert np.max(np.abs(error[spin])) < 5e-3


def test_abs_reference_with_all_wheels_driven_takes_the_slowest() -> None:
    wheels = np.array([[60.0, 61.0, 62.0, 59.0]])
    r = np.full(4, 0.3)
    mode = np.array([AbsMode.TRACTION])
    v = abs_reference_speed(wheels, r, mode, np.ones(4, dtype=bool))
    assert v[0] == pytest.approx(59.0 * 0.3, rel=1e-12)
    modes = abs_modes(np.zeros((3, 4)), np.array([100.0, -100.0, 0.0]), 20.0, 20.0)
    assert modes.tolist() == [AbsMode.TRACTION, AbsMode.BRAKING, AbsMode.COASTING]


def test_accelerometer_reads_acceleration_plus_gravity_along_the_road_plus_bias() -> None:
    truth = car_test_drive()
    g = truth.scenario.params.gravity_mps2
    specific = truth.a_mps2 + g * np.sin(truth.grade_rad)
    spec = dataclasses.replace(_exact(), accel_bias_mps2=0.12)
    m = measure_car(truth, spec, RATE_HZ)
    fresh = m.fresh_accel
    np.testing.assert_allclose(m.long_accel_mps2[fresh], specific[fresh] + 0.12, atol=ROUNDING)
    noisy = default_car_sensors(NoiseModel.REALISTIC, seed=9)
    m = measure_car(truth, noisy, RATE_HZ)
    residual = m.long_accel_mps2[m.fresh_accel] - specific[m.fresh_accel]
    # 300 samples of 0.05 m/s^2 noise: the mean is the bias to within 4 standard errors
    # (0.0029 each), the sample standard deviation the noise's to within 20% (its relative
    # standard error is 1/sqrt(2N) = 4%).
    assert abs(np.mean(residual) - noisy.accel_bias_mps2) < 4 * 0.05 / np.sqrt(residual.size)
    assert np.std(residual) == pytest.approx(noisy.accel_sigma_mps2, rel=0.2)
    assert np.std(m.lat_accel_mps2[m.fresh_accel]) == pytest.approx(0.05, rel=0.2)


def test_gnss_reports_the_horizontal_speed_its_latency_ago_at_10_hz() -> None:
    truth = car_test_drive()
    spec = _exact()
    m = measure_car(truth, spec, RATE_HZ)
    k = np.flatnonzero(m.fresh_gnss)
    np.testing.assert_array_equal(k, np.arange(0, truth.t_s.size, 100))
    lag = 100  # 0.1 s at 1 kHz
    past = np.maximum(k - lag, 0)
    np.testing.assert_allclose(
        m.gnss_speed_mps[k], truth.v_mps[past] * np.cos(truth.grade_rad[past]), rtol=1e-12
    )
    # Held between samples.
    assert np.all(m.gnss_speed_mps[1:100] == m.gnss_speed_mps[0])


def test_signals_are_sampled_at_their_rates_and_held() -> None:
    truth = car_test_drive()
    m = measure_car(truth, default_car_sensors(NoiseModel.REALISTIC, seed=2), RATE_HZ)
    n = truth.t_s.size
    for fresh, every in (
        (m.fresh_wheel, 1),
        (m.fresh_speed, 1),
        (m.fresh_brake, 1),
        (m.fresh_accel, 10),
        (m.fresh_drive, 10),
        (m.fresh_gnss, 100),
    ):
        np.testing.assert_array_equal(np.flatnonzero(fresh), np.arange(0, n, every))
    assert np.all(m.drive_torque_nm[1:10] == m.drive_torque_nm[0])
    # An observer at 100 Hz takes every signal faster than it at each of its steps.
    slow = measure_car(truth.decimate(10), default_car_sensors(NoiseModel.NONE, 2), 100.0)
    assert slow.fresh_wheel.all() and slow.fresh_accel.all() and slow.fresh_gnss.sum() == 31
    with pytest.raises(ValueError, match="observer rate"):
        measure_car(truth.decimate(10), default_car_sensors(NoiseModel.NONE, 2), RATE_HZ)


def _signal(message: str, signal: str) -> cantools.database.can.Signal:
    db = cantools.database.load_file(str(DBC), strict=True)
    return db.get_message_by_name(message).get_signal_by_name(signal)


def test_sensors_quantise_at_the_dbc_resolutions() -> None:
    spec = default_car_sensors(NoiseModel.REALISTIC, seed=3)
    for (message, signal, unit), lsb, per_unit in (
        (("WheelSpeedsRear", "WheelSpeed_RL", "rad/s"), spec.wheel_lsb_radps, 1.0),
        (("VehicleSpeed", "VehicleSpeed", "km/h"), spec.speed_lsb_mps, KMH_PER_MPS),
        (("VehicleMotion", "LongAccel", "m/s^2"), spec.accel_lsb_mps2, 1.0),
        (("BrakeTorqueRear", "BrakeTorque_RR", "N m"), spec.brake_lsb_nm, 1.0),
        (("DriveTorque", "WheelTorqueDrive", "N m"), spec.drive_lsb_nm, 1.0),
        (("DriveTorque", "EngineTorque", "N m"), spec.engine_lsb_nm, 1.0),
        (("GnssSpeed", "GnssSpeed", "km/h"), spec.gnss_lsb_mps, KMH_PER_MPS),
    ):
        sig = _signal(message, signal)
        assert sig.unit == unit and lsb * per_unit == pytest.approx(sig.scale, rel=1e-12)
    m = measure_car(car_test_drive(), spec, RATE_HZ)
    for values, lsb in (
        (m.wheel_speed_radps, spec.wheel_lsb_radps),
        (m.vehicle_speed_mps, spec.speed_lsb_mps),
        (m.long_accel_mps2, spec.accel_lsb_mps2),
        (m.brake_torque_nm, spec.brake_lsb_nm),
        (m.drive_torque_nm, spec.drive_lsb_nm),
        (m.engine_torque_nm, spec.engine_lsb_nm),
        (m.gnss_speed_mps, spec.gnss_lsb_mps),
    ):
        np.testing.assert_allclose(np.round(values / lsb) * lsb, values, atol=ROUNDING)


def test_wheel_noise_statistics() -> None:
    truth = car_test_drive()
    spec = default_car_sensors(NoiseModel.REALISTIC, seed=6)
    m = measure_car(truth, spec, RATE_HZ)
    error = m.wheel_speed_radps - truth.wheel_speed_radps
    # 12004 samples: the standard deviation (noise and rounding, sqrt(0.02^2 + 0.005^2/12))
    # is within 3% with overwhelming probability (relative standard error 0.65%).
    expected = np.hypot(spec.wheel_sigma_radps, spec.wheel_lsb_radps / np.sqrt(12))
    assert np.std(error) == pytest.approx(expected, rel=0.03)
    assert abs(np.mean(error)) < 4 * expected / np.sqrt(error.size)


def test_noise_and_bias_are_deterministic_for_a_seed() -> None:
    truth = car_test_drive()
    a = measure_car(truth, default_car_sensors(NoiseModel.REALISTIC, seed=8), RATE_HZ)
    b = measure_car(truth, default_car_sensors(NoiseModel.REALISTIC, seed=8), RATE_HZ)
    for name in ("wheel_speed_radps", "vehicle_speed_mps", "long_accel_mps2", "gnss_speed_mps"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    c = measure_car(truth, default_car_sensors(NoiseModel.REALISTIC, seed=9), RATE_HZ)
    assert not np.array_equal(a.wheel_speed_radps, c.wheel_speed_radps)
    biases = [default_car_sensors(NoiseModel.REALISTIC, seed=s).accel_bias_mps2 for s in range(40)]
    lo, hi = ACCEL_BIAS_RANGE_MPS2
    assert all(lo <= abs(x) <= hi for x in biases)
    assert min(biases) < 0.0 < max(biases) and len(set(biases)) == len(biases)
    assert default_car_sensors(NoiseModel.NONE, seed=8).accel_bias_mps2 == 0.0


def test_paper_noise_is_not_defined_for_the_car() -> None:
    with pytest.raises(ValueError, match="paper"):
        default_car_sensors(NoiseModel.PAPER, seed=1)
    with pytest.raises(ValueError, match="wheel_rate_hz"):
        dataclasses.replace(default_car_sensors(NoiseModel.NONE, 1), wheel_rate_hz=0.0)
