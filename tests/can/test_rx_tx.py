"""The receive checks (opendbc CANParser semantics) and the transmit encoding, frame by frame."""

from __future__ import annotations

import math
from pathlib import Path

import can
import pytest

from estimator_svc.adapters.can.e2e import crc8_j1850
from estimator_svc.adapters.can.mapping import Mapping, resolve
from estimator_svc.adapters.can.rx import CAN_ERR_BUSOFF, InputParser
from estimator_svc.adapters.can.tx import FrameEncoder
from estimator_svc.runtime import config as cfg_mod

from .conftest import InputFrames
from .test_config_mapping import OTHER_CONFIG, OTHER_DBC

MS = 1_000_000


def _fed(mapping: Mapping, frames: InputFrames, now: int = 0) -> InputParser:
    p = InputParser(mapping)
    for msg in frames.all(36.0, 33.0, 150.0):
        assert p.feed(msg, now)
    p.update(now)
    return p


def test_good_frames_give_values_in_observer_units(mapping: Mapping, frames: InputFrames) -> None:
    p = _fed(mapping, frames)
    assert p.valid("vehicle_speed") and p.valid("wheel_speed") and p.valid("brake")
    assert p.value("vehicle_speed") == pytest.approx(10.0, abs=1e-9)  # 36 km/h
    assert p.value("wheel_speed") == pytest.approx(33.0, abs=1e-9)
    assert p.value("brake") == pytest.approx(150.0)
    assert p.stats.accepted == 3 and p.stats.bad_frames == 0


def test_timeout_clears_validity_and_the_next_frame_restores_it(
    mapping: Mapping, frames: InputFrames
) -> None:
    p = _fed(mapping, frames)
    p.update(10 * MS)  # exactly the timeout: still valid
    assert p.valid("wheel_speed")
    p.update(10 * MS + 1)
    assert not p.valid("wheel_speed") and not p.valid("vehicle_speed")
    assert p.stats.timeouts == 3
    p.update(20 * MS)
    assert p.stats.timeouts == 3  # counted once per outage
    p.feed(frames.frame("WheelSpeedsFront", WheelSpeed_FL=30.0), 20 * MS)
    p.update(20 * MS)
    assert p.valid("wheel_speed") and not p.valid("vehicle_speed")
    assert p.value("wheel_speed") == pytest.approx(30.0)
    # The counter jumped over the outage: a resync, not lost frames.
    assert p.stats.lost_frames == 0


def _mutated(msg: can.Message, **changes: object) -> can.Message:
    data = bytearray(msg.data)
    if "byte" in changes:
        idx, val = changes.pop("byte")  # type: ignore[misc]
        data[idx] = val
    out = can.Message(
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        data=changes.pop("data", data),  # type: ignore[arg-type]
        **changes,  # type: ignore[arg-type]
    )
    return out


def test_bad_frames_are_dropped_and_counted(mapping: Mapping, frames: InputFrames) -> None:
    p = _fed(mapping, frames)
    # Values within a wheel's reach in a millisecond or two (plausibility.max_wheel_accel).
    good = frames.frame("WheelSpeedsFront", WheelSpeed_FL=36.0)
    assert not p.feed(_mutated(good, data=bytes(good.data[:6])), MS)
    assert not p.feed(_mutated(good, byte=(0, good.data[0] ^ 0x01)), MS)  # checksum breaks
    assert not p.feed(_mutated(good, is_remote_frame=True, data=b""), MS)
    assert p.stats.bad_length == 1 and p.stats.bad_checksum == 1 and p.stats.remote_frames == 1
    assert p.value("wheel_speed") == pytest.approx(33.0)  # none of them changed the value
    assert p.feed(good, MS)
    assert not p.feed(good, 2 * MS)  # the same counter again
    assert p.stats.repeated_counter == 1
    assert p.value("wheel_speed") == pytest.approx(36.0)
    newer = frames.frame("WheelSpeedsFront", WheelSpeed_FL=37.0)
    assert p.feed(newer, 3 * MS)
    assert not p.feed(good, 4 * MS)  # replayed later: its counter is behind
    assert p.stats.stale_counter == 1 and p.value("wheel_speed") == pytest.approx(37.0)


def test_counter_gaps_count_lost_frames(mapping: Mapping, frames: InputFrames) -> None:
    p = _fed(mapping, frames)
    for _ in range(3):
        frames.frame("WheelSpeedsFront", WheelSpeed_FL=1.0)  # sent but never received
    assert p.feed(frames.frame("WheelSpeedsFront", WheelSpeed_FL=40.0), MS)
    assert p.stats.lost_frames == 3
    assert p.value("wheel_speed") == pytest.approx(40.0)


def test_invalid_and_out_of_range_values_clear_validity_at_once(
    mapping: Mapping, frames: InputFrames
) -> None:
    p = _fed(mapping, frames)
    # GenSigInvalidValue of VehicleSpeed is the raw 65535.
    assert p.feed(frames.raw_frame("VehicleSpeed", VehicleSpeed=65535), MS)
    p.update(MS)
    assert not p.valid("vehicle_speed") and p.stats.invalid_values == 1
    assert p.value("vehicle_speed") == pytest.approx(10.0)  # the last good value is kept
    assert p.feed(frames.frame("VehicleSpeed", VehicleSpeed=40.0), 2 * MS)
    p.update(2 * MS)
    assert p.valid("vehicle_speed")


def test_out_of_range_values_clear_validity_at_once(tmp_path: Path) -> None:
    # The project's DBC ranges span every raw value but the invalid one, so use a DBC whose
    # vehicle speed range [0, 100] m/s is narrower than its 16-bit raw range.
    (tmp_path / "other.dbc").write_text(OTHER_DBC)
    (tmp_path / "svc.toml").write_text(OTHER_CONFIG)
    m = resolve(cfg_mod.load(tmp_path / "svc.toml").can_spec())
    spec = m.input_message["vehicle_speed"]
    p = InputParser(m)

    def frame(veh_raw: int, counter: int) -> can.Message:
        data = bytearray(
            spec.db.encode(
                {"WhlSpd_FL": 3000, "VehSpd": veh_raw, "ESP_Alive": counter, "ESP_CRC": 0},
                scaling=False,
                strict=False,
            )
        )
        fn = spec.protection.checksum_fn
        assert fn is not None
        data[7] = fn(data, spec.frame_id, 7)
        return can.Message(arbitration_id=spec.frame_id, is_extended_id=False, data=data)

    brake = m.input_message["brake"]
    p.feed(can.Message(arbitration_id=brake.frame_id, is_extended_id=False, data=bytes(8)), 0)
    assert p.feed(frame(2000, 0), 0)
    p.update(0)
    assert p.valid("vehicle_speed") and p.value("vehicle_speed") == pytest.approx(20.0)
    assert p.feed(frame(10001, 1), MS)  # 100.01 m/s: half a step beyond the range
    p.update(MS)
    assert not p.valid("vehicle_speed") and p.stats.out_of_range == 1
    assert p.valid("wheel_speed")  # the other signal of the same frame is fine
    assert p.value("wheel_speed") == pytest.approx(300 * 2 * math.pi / 60)


def test_error_frames_and_unknown_ids_are_counted_and_ignored(
    mapping: Mapping, frames: InputFrames
) -> None:
    p = _fed(mapping, frames)
    assert not p.feed(can.Message(is_error_frame=True, arbitration_id=CAN_ERR_BUSOFF), MS)
    assert not p.feed(can.Message(is_error_frame=True, arbitration_id=0x004), MS)
    assert not p.feed(can.Message(arbitration_id=0x7AB, data=b"\x00" * 8), MS)
    assert not p.feed(can.Message(arbitration_id=0x101, is_extended_id=True, data=b"\x00" * 8), MS)
    assert p.stats.error_frames == 2 and p.stats.bus_off == 1 and p.stats.unknown_ids == 2
    p.update(MS)
    # A bus-off holds every input invalid until its next good sample.
    assert not any(p.valid(n) for n in ("vehicle_speed", "wheel_speed", "brake"))
    for msg in frames.all(36.0, 33.0, 150.0):
        assert p.feed(msg, 2 * MS)
    p.update(2 * MS)
    assert all(p.valid(n) for n in ("vehicle_speed", "wheel_speed", "brake"))


def test_estimate_frame_bytes(mapping: Mapping) -> None:
    assert mapping.estimate is not None
    enc = FrameEncoder(mapping.estimate)
    fields = {
        "xi": 2.5,
        "mu": 0.35,
        "confidence": 93.0,
        "observable": 1,
        "valid": 1,
        "surface": 2,
        "corner": 0,
        "xi_band": 0.12,
    }
    first = enc.encode(fields)
    # Xi 2500 = 0x09C4 (bytes 0-1); Mu 350 in bits 16-25; Confidence 93 in bits 26-32;
    # Observable bit 33, Valid bit 34, Surface 2 in bits 35-37, Corner 0, XiBand 12 in
    # byte 5, counter 0 in byte 6, CRC-8 J1850 over bytes 0-6 and 0x00 (ID 0x300) in byte 7.
    assert first[:7].hex() == "c4095e7517" + "0c" + "00"
    assert first[7] == crc8_j1850(first[:7] + b"\x00")
    second = enc.encode(fields)
    assert second[6] == 1  # the counter advanced
    decoded = mapping.estimate.db.decode(first, decode_choices=False)
    for name, sig in mapping.estimate.fields.items():
        assert decoded[sig] == pytest.approx(fields[name], abs=1e-9)


def test_nan_is_sent_as_the_invalid_value_and_values_are_clamped(mapping: Mapping) -> None:
    assert mapping.estimate is not None
    enc = FrameEncoder(mapping.estimate)
    data = enc.encode({"xi": math.nan, "mu": 5.0})
    assert data[0:2] == b"\xff\xff"  # GenSigInvalidValue 65535 of FrictionXi
    decoded = mapping.estimate.db.decode(data, decode_choices=False)
    assert decoded["FrictionMu"] == pytest.approx(1.022)  # the DBC maximum
