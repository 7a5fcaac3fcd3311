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


def _every_message() -> list[str]:
    return [m.name for m in cantools.database.load_file(str(DBC), strict=True).messages]


@pytest.mark.parametrize("name", _every_message())
def test_round_trip_to_exact_bytes(name: str) -> None:
    """Raw values decode to what was encoded and re-encode to the same bytes, for values at
    both ends of each signal's raw range and in between."""
    db = cantools.database.load_file(str(DBC), strict=True)
    msg = db.get_message_by_name(name)
    for pattern in (0, 1, 2):
        raw = {}
        for sig in msg.signals:
            if sig.is_signed:
                lo, top = -(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1
            else:
                lo, top = 0, (1 << sig.length) - 1
            raw[sig.name] = (lo, top, lo + ((top - lo) * 5) // 11)[pattern]
        data = msg.encode(raw, scaling=False, strict=False)
        assert len(data) == msg.length
        assert msg.decode(data, scaling=False, decode_choices=False) == raw
        assert (
            msg.encode(
                msg.decode(data, scaling=False, decode_choices=False), scaling=False, strict=False
            )
            == data
        )


def test_cycle_times_and_invalid_values() -> None:
    db = cantools.database.load_file(str(DBC), strict=True)
    cycles = {m.name: m.cycle_time for m in db.messages}
    assert cycles["WheelSpeedsFront"] == 1 and cycles["FrictionEstimatorStatus"] == 100
    wheel = db.get_message_by_name("WheelSpeedsFront").get_signal_by_name("WheelSpeed_FL")
    assert wheel.dbc is not None and wheel.dbc.attributes["GenSigInvalidValue"].value == 65535
