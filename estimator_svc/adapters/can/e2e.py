"""End-to-end protection of CAN frames: rolling counters and checksums.

A DBC says where a counter and a checksum live but not how the checksum is
computed, so the algorithms are a small table of our own, selected by name
in the configuration (the way opendbc keeps one function per vehicle make):

``crc8-j1850-id``
    CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR 0xFF)
    over the payload bytes that do not hold the checksum, in order, followed
    by the low byte of the frame ID. The project's DBC uses it on every frame.
``crc8-j1850``
    The same CRC without the frame ID byte.
``xor8``
    XOR of the payload bytes that do not hold the checksum.
``signal-sum``
    0xFF minus the sum of the low and high bytes of the raw values of the
    protected signals (named per message), modulo 256: what Ford's chassis
    messages carry (opendbc's ``ford_compute_checksum``).
``none``
    No checksum.

Checksums must be 8-bit signals on a byte boundary; the byte algorithms work
on bytes and a frame's other bits are not reordered.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

CRC8_J1850_POLY = 0x1D
CRC8_J1850_INIT = 0xFF
CRC8_J1850_XOROUT = 0xFF


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_J1850_TABLE = _crc8_table(CRC8_J1850_POLY)


def crc8_j1850(data: bytes | bytearray | Sequence[int]) -> int:
    """CRC-8 SAE J1850 of a byte sequence (check value of b"123456789" is 0x4B)."""
    crc = CRC8_J1850_INIT
    table = _J1850_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ CRC8_J1850_XOROUT


ChecksumFn = Callable[[bytes | bytearray, int, int], int]
"""(payload, frame id, index of the checksum byte) -> checksum value."""


def _covered(data: bytes | bytearray, skip: int) -> bytes:
    return bytes(data[:skip]) + bytes(data[skip + 1 :])


def _crc8_j1850_id(data: bytes | bytearray, frame_id: int, skip: int) -> int:
    return crc8_j1850(_covered(data, skip) + bytes((frame_id & 0xFF,)))


def _crc8_j1850_plain(data: bytes | bytearray, frame_id: int, skip: int) -> int:
    return crc8_j1850(_covered(data, skip))


def _xor8(data: bytes | bytearray, frame_id: int, skip: int) -> int:
    acc = 0
    for b in _covered(data, skip):
        acc ^= b
    return acc


SIGNAL_SUM = "signal-sum"

CHECKSUMS: dict[str, ChecksumFn | None] = {
    "crc8-j1850-id": _crc8_j1850_id,
    "crc8-j1850": _crc8_j1850_plain,
    "xor8": _xor8,
    SIGNAL_SUM: None,
    "none": None,
}
"""Checksum algorithms by their configuration names (the byte ones with their function; the
signal sum works on decoded signals, `signal_sum`)."""


def signal_sum(raw: Mapping[str, float], names: Sequence[str]) -> int:
    """The signal-sum checksum of the raw values of ``names`` in a decoded frame."""
    acc = 0
    for name in names:
        r = int(raw[name])
        acc += (r & 0xFF) + ((r >> 8) & 0xFF)
    return (0xFF - acc) & 0xFF


def next_counter(counter: int, bits: int) -> int:
    """The rolling counter after ``counter`` for a ``bits``-bit counter."""
    return (counter + 1) & ((1 << bits) - 1)


def counter_gap(previous: int, current: int, bits: int) -> int:
    """Frames missed between two counter values: 0 in sequence, -1 for a repeat."""
    if current == previous:
        return -1
    return (current - previous - 1) & ((1 << bits) - 1)
