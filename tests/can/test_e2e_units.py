"""Counters, checksums and unit conversions."""

from __future__ import annotations

import math

import pytest

from estimator_svc.adapters.can import e2e, units


def test_crc8_j1850_check_value() -> None:
    # The catalogued check value of CRC-8/SAE-J1850 over the ASCII digits 1-9.
    assert e2e.crc8_j1850(b"123456789") == 0x4B


def test_crc_with_id_covers_the_id_byte_and_skips_the_checksum_byte() -> None:
    data = bytearray(b"\x01\x02\x03\x04\x05\x06\x07\x00")
    fn = e2e.CHECKSUMS["crc8-j1850-id"]
    assert fn is not None
    c = fn(data, 0x101, 7)
    assert c == e2e.crc8_j1850(bytes(data[:7]) + b"\x01")
    data[7] = 0xAA  # the checksum byte itself is not covered
    assert fn(data, 0x101, 7) == c
    assert fn(data, 0x102, 7) != c


def test_counter_gap() -> None:
    assert e2e.counter_gap(3, 4, 4) == 0
    assert e2e.counter_gap(15, 0, 4) == 0
    assert e2e.counter_gap(3, 3, 4) == -1
    assert e2e.counter_gap(3, 6, 4) == 2
    assert e2e.counter_gap(14, 1, 4) == 2
    assert e2e.next_counter(15, 4) == 0


@pytest.mark.parametrize(
    ("unit", "quantity", "factor"),
    [
        ("km/h", units.Quantity.LINEAR_SPEED, 1 / 3.6),
        ("m/s", units.Quantity.LINEAR_SPEED, 1.0),
        ("rpm", units.Quantity.ANGULAR_SPEED, 2 * math.pi / 60),
        ("rad/s", units.Quantity.ANGULAR_SPEED, 1.0),
        ("N m", units.Quantity.TORQUE, 1.0),
        ("Nm", units.Quantity.TORQUE, 1.0),
        ("N·m", units.Quantity.TORQUE, 1.0),
        ("bar", units.Quantity.PRESSURE, 1.0),
        ("kPa", units.Quantity.PRESSURE, 0.01),
    ],
)
def test_unit_factors(unit: str, quantity: units.Quantity, factor: float) -> None:
    assert units.factor(unit, quantity) == pytest.approx(factor, rel=1e-12)


def test_unknown_unit_names_the_known_ones() -> None:
    with pytest.raises(units.UnitError, match="furlong.*known: 'm/s'"):
        units.factor("furlong/fortnight", units.Quantity.LINEAR_SPEED)
