"""The whole car's simulated ECU: what it sends and how often, faults, and the per-corner
truth it records."""

from __future__ import annotations

import json
from pathlib import Path

import can
import numpy as np
import pytest
from mcap.reader import make_reader

from estimator_svc.adapters.can.e2e import crc8_j1850
from sim_ecu.car import CORNERS
from sim_ecu.car_ecu import CAR_TRUTH_FIELDS, CarEcu, CarEcuConfig
from sim_ecu.car_sensors import KMH_PER_MPS, default_car_sensors
from sim_ecu.ecu import Faults, Window
from sim_ecu.scenarios import NoiseModel
from sim_ecu.truth_log import CAR_TRUTH_TOPIC, write_truth
from tests.conftest import CAR_TEST_DRIVE_S, car_test_drive

from .test_ecu import CaptureBus

ROUNDING = 1e-9
"""Slack for floating-point rounding of values already on the DBC's grid."""


def _ecu(**kw: object) -> CarEcu:
    truth = car_test_drive()
    sensors = kw.pop("sensors", default_car_sensors(NoiseModel.REALISTIC, seed=3))
    cfg = CarEcuConfig(truth.scenario, sensors, **kw)  # type: ignore[arg-type]
    return CarEcu(cfg, truth)


def _counts(ecu: CarEcu) -> dict[str, int]:
    counts: dict[str, int] = {}
    for _, _, name in ecu.schedule():
        counts[name] = counts.get(name, 0) + 1
    return counts


def test_every_wheel_at_the_front_cycle_and_gnss_only_when_asked() -> None:
    counts = _counts(_ecu(duration_s=1.0))
    for name in ("VehicleSpeed", "WheelSpeedsFront", "WheelSpeedsRear", "BrakeTorqueFront"):
        assert counts[name] == 1001
    assert counts["BrakeTorqueRear"] == 1001
    assert counts["VehicleMotion"] == counts["DriveTorque"] == counts["BrakePressure"] == 101
    assert "GnssSpeed" not in counts
    assert _counts(_ecu(duration_s=1.0, gnss=True))["GnssSpeed"] == 11
    # The rear follows the front, unless it has a cycle time of its own.
    slower = _counts(_ecu(duration_s=1.0, cycle_s={"WheelSpeedsFront": 0.002}))
    assert slower["WheelSpeedsRear"] == 501 and slower["BrakeTorqueRear"] == 1001
    own = _counts(_ecu(duration_s=1.0, cycle_s={"WheelSpeedsRear": 0.005}))
    assert own["WheelSpeedsRear"] == 201 and own["WheelSpeedsFront"] == 1001
    with pytest.raises(ValueError, match="GnssSpeed"):
        _ecu(cycle_s={"GnssSpeed": 0.1})


def test_frames_carry_the_measurements_at_the_dbc_resolution() -> None:
    ecu = _ecu(gnss=True)
    m = ecu.meas
    for t in (0.0, 1.0, 1.234, 2.2):
        k = int(round(t * 1000))

        def decode(message: str) -> dict[str, float]:
            return ecu.messages[message].db.decode(ecu.frame(message, t).data)  # noqa: B023

        wheels = decode("WheelSpeedsFront") | decode("WheelSpeedsRear")
        torques = decode("BrakeTorqueFront") | decode("BrakeTorqueRear")
        pressure = decode("BrakePressure")
        for i, c in enumerate(CORNERS):
            # Already rounded to the DBC's resolution: the frames carry them exactly.
            assert wheels[f"WheelSpeed_{c}"] == pytest.approx(m.wheel_speed_radps[k, i], abs=1e-9)
            assert torques[f"BrakeTorque_{c}"] == pytest.approx(m.brake_torque_nm[k, i], abs=1e-9)
            # Pressure is torque over 25 N m/bar, rounded to the DBC's 0.05 bar.
            assert pressure[f"BrakePressure_{c}"] == pytest.approx(
                m.brake_torque_nm[k, i] / 25.0, abs=0.025 + ROUNDING
            )
        speed = decode("VehicleSpeed")["VehicleSpeed"]
        assert speed == pytest.approx(m.vehicle_speed_mps[k] * KMH_PER_MPS, abs=ROUNDING)
        motion = decode("VehicleMotion")
        assert motion["LongAccel"] == pytest.approx(m.long_accel_mps2[k], abs=ROUNDING)
        drive = decode("DriveTorque")
        assert drive["WheelTorqueDrive"] == pytest.approx(m.drive_torque_nm[k], abs=ROUNDING)
        assert drive["EngineTorque"] == pytest.approx(m.engine_torque_nm[k], abs=ROUNDING)
        assert drive["Gear"] == m.gear[k]
        gnss = decode("GnssSpeed")
        assert gnss["GnssSpeed"] == pytest.approx(m.gnss_speed_mps[k] * KMH_PER_MPS, abs=ROUNDING)
        assert gnss["GnssSpeedAccuracy"] == pytest.approx(0.05, abs=ROUNDING)


def test_counters_roll_and_checksums_hold_on_every_message() -> None:
    ecu = _ecu(gnss=True, duration_s=0.5)
    last: dict[int, int] = {}
    for t, _, name in ecu.schedule():
        msg = ecu.frame(name, t)
        data = bytes(msg.data)
        # CRC-8 SAE J1850 of bytes 0-6 and the ID's low byte (the DBC's comment).
        assert data[7] == crc8_j1850(data[:7] + bytes((msg.arbitration_id & 0xFF,)))
        counter = data[6] & 0x0F
        if msg.arbitration_id in last:
            assert counter == (last[msg.arbitration_id] + 1) % 16
        last[msg.arbitration_id] = counter
    assert len(last) == 9


def test_stuck_and_corrupt_sensors() -> None:
    ecu = _ecu(
        corner="RR",
        gnss=True,
        faults=Faults(
            stuck=(("wheel-speed", Window(1.0, 0.5)), ("long-accel", Window(1.0, 0.5))),
            corrupt=(
                ("gnss-speed", "invalid", Window(2.0, 0.2)),
                ("brake-torque", "out-of-range", Window(2.0, 0.2)),
            ),
        ),
    )
    m = ecu.meas
    rear = ecu.messages["WheelSpeedsRear"].db
    for t in (1.0, 1.2, 1.49):
        d = rear.decode(ecu.frame("WheelSpeedsRear", t).data)
        assert d["WheelSpeed_RR"] == pytest.approx(m.wheel_speed_radps[1000, 3], abs=ROUNDING)
        assert d["WheelSpeed_RL"] == pytest.approx(
            m.wheel_speed_radps[int(round(t * 1000)), 2], abs=ROUNDING
        )
        assert ecu.sensor("long-accel", t) == m.long_accel_mps2[1000]
    assert ecu.sensor("wheel-speed", 1.6) == m.wheel_speed_radps[1600, 3]
    gnss = ecu.frame("GnssSpeed", 2.1)
    assert int.from_bytes(bytes(gnss.data[:2]), "little") == 65535  # GenSigInvalidValue
    torque = ecu.messages["BrakeTorqueRear"].db.decode(
        ecu.frame("BrakeTorqueRear", 2.1).data, decode_choices=False
    )
    assert torque["BrakeTorque_RR"] > 10000.0  # past the DBC's range
    assert torque["BrakeTorque_RL"] == pytest.approx(m.brake_torque_nm[2100, 2], abs=ROUNDING)


def test_real_time_run_with_drops_and_a_pause() -> None:
    ecu = _ecu(
        duration_s=0.3, faults=Faults(pauses=(Window(0.1, 0.05),), drop_probability=0.1, seed=4)
    )
    bus = CaptureBus()
    stats = ecu.run(bus)
    total = sum(1 for _ in ecu.schedule())
    assert stats.paused > 0 and stats.dropped > 0
    assert sum(stats.sent.values()) + stats.dropped + stats.paused == total
    assert len(bus.sent) == sum(stats.sent.values())
    assert all(isinstance(m, can.Message) for _, m in bus.sent)


def test_per_corner_truth_as_csv_and_mcap(tmp_path: Path) -> None:
    ecu = _ecu(duration_s=1.0)
    ecu.t0_wall_ns = 1_700_000_000_000_000_000
    write_truth(tmp_path / "t.csv", ecu)
    with (tmp_path / "t.csv").open() as f:
        header = f.readline().strip().split(",")
    rows = np.loadtxt(tmp_path / "t.csv", delimiter=",", skiprows=1)
    assert tuple(header) == CAR_TRUTH_FIELDS and rows.shape == (1001, len(CAR_TRUTH_FIELDS))
    truth = car_test_drive()
    col = {name: i for i, name in enumerate(header)}
    np.testing.assert_allclose(rows[:, col["xi_FR"]], 4.0)
    np.testing.assert_allclose(rows[:, col["xi_FL"]], 1.0)
    # Written with 9 significant digits.
    np.testing.assert_allclose(rows[:, col["fz_RL_n"]], truth.normal_load_n[:1001, 2], rtol=1e-8)
    np.testing.assert_allclose(rows[:, col["accel_bias_mps2"]], ecu.cfg.sensors.accel_bias_mps2)
    write_truth(tmp_path / "t.mcap", ecu)
    with (tmp_path / "t.mcap").open("rb") as f:
        reader = make_reader(f)
        msgs = list(reader.iter_messages(topics=[CAR_TRUTH_TOPIC]))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len(msgs) == 1001 and meta["sim_ecu"]["scenario"] == "test-drive"
    assert json.loads(meta["sim_ecu"]["sensors"])["seed"] == 3
    first = json.loads(msgs[0][2].data)
    assert first["xi_RR"] == 4.0 and msgs[0][2].log_time == ecu.t0_wall_ns
    assert first["v_mps"] == truth.v_mps[0]


def test_a_longer_run_repeats_the_scenario() -> None:
    ecu = _ecu(duration_s=2 * CAR_TEST_DRIVE_S)
    rows = ecu.truth_rows()
    n = int(CAR_TEST_DRIVE_S * 1000)
    np.testing.assert_array_equal(rows[n + 5, 2:], rows[5, 2:])
