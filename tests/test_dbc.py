"""The DBC loads strictly and the sensor model quantises at its resolutions."""

from pathlib import Path

import cantools
import pytest

from sim_ecu.scenarios import default_sensors

DBC = Path(__file__).resolve().parents[1] / "dbc" / "friction_estimator.dbc"
KMH_PER_MPS = 3.6


def test_dbc_loads_with_strict_checks() -> None:
    db = cantools.database.load_file(str(DBC), strict=True)
    names = {m.name for m in db.messages}
    assert {"VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront", "FrictionEstimate"} <= names
    for m in db.messages:
        assert m.cycle_time is not None and m.cycle_time > 0
        assert any(s.name.endswith("_Counter") for s in m.signals)
        assert any(s.name.endswith("_Checksum") for s in m.signals)


def test_sensor_quantisation_matches_the_dbc() -> None:
    db = cantools.database.load_file(str(DBC), strict=True)
    spec = default_sensors()
    speed = db.get_message_by_name("VehicleSpeed").get_signal_by_name("VehicleSpeed")
    wheel = db.get_message_by_name("WheelSpeedsFront").get_signal_by_name("WheelSpeed_FL")
    torque = db.get_message_by_name("BrakeTorqueFront").get_signal_by_name("BrakeTorque_FL")
    assert speed.unit == "km/h" and spec.speed_lsb_mps == pytest.approx(
        speed.scale / KMH_PER_MPS, rel=1e-12
    )
    assert wheel.unit == "rad/s" and spec.wheel_lsb_radps == pytest.approx(wheel.scale, rel=1e-12)
    assert torque.unit == "N m" and spec.brake_lsb_nm == pytest.approx(torque.scale, rel=1e-12)
