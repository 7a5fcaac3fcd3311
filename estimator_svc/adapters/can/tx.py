"""The transmit path: encode output frames with their counters and checksums."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import can

from . import e2e
from .mapping import INVALID_VALUE_ATTRIBUTE, TxMessage, attribute


def _clamp(value: float, lo: float | None, hi: float | None) -> float:
    if lo is not None and value < lo:
        return lo
    if hi is not None and value > hi:
        return hi
    return value


@dataclass
class FrameEncoder:
    """Encoder of one output message: field values in, protected CAN frame out.

    Unmapped signals are sent at their initial value; a mapped field left out of a call keeps
    its last value. Numeric fields are clamped to the signal's DBC range; a NaN field is sent
    as the signal's invalid value if the DBC has one, else as its minimum.
    """

    spec: TxMessage
    counter: int = 0
    _template: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Signals the configuration does not map are sent at their initial (or zero) value.
        self._template = {
            s.name: (s.initial if s.initial is not None else (s.minimum or 0))
            for s in self.spec.db.signals
        }
        self._data = dict(self._template)
        """Signal values of the next frame; every mapped field is rewritten by each encode."""
        self._limits = {
            name: (
                sig.minimum,
                sig.maximum,
                sig.scale,
                sig.offset,
                attribute(sig, INVALID_VALUE_ATTRIBUTE),
            )
            for name, sig in self.spec.signals.items()
        }

    def encode(self, values: dict[str, float], unclamped: frozenset[str] = frozenset()) -> bytes:
        """Payload for the given output fields (field names, not signal names).

        Fields named in ``unclamped`` are sent as given (the simulated ECU's corrupt values).
        """
        data = self._data
        fields = self.spec.fields
        limits = self._limits
        for name, value in values.items():
            sig = fields.get(name)
            if sig is None:
                continue
            lo, hi, scale, offset, invalid = limits[name]
            v = float(value)
            if name in unclamped:
                pass
            elif math.isnan(v):
                v = invalid * scale + offset if invalid is not None else (lo or 0.0)
            else:
                v = _clamp(v, lo, hi)
            data[sig] = v
        prot = self.spec.protection
        if prot.counter is not None:
            data[prot.counter] = self.counter
            self.counter = e2e.next_counter(self.counter, prot.counter_bits)
        if prot.checksum is not None:
            data[prot.checksum] = 0
        payload = bytearray(self.spec.db.encode(data, scaling=True, padding=False, strict=False))
        if prot.checksum_fn is not None:
            payload[prot.checksum_byte] = prot.checksum_fn(
                payload, self.spec.frame_id, prot.checksum_byte
            )
        return bytes(payload)

    def frame(
        self, values: dict[str, float], unclamped: frozenset[str] = frozenset()
    ) -> can.Message:
        """A python-can message for the given output fields."""
        return can.Message(
            arbitration_id=self.spec.frame_id,
            is_extended_id=self.spec.is_extended,
            data=self.encode(values, unclamped),
            is_fd=self.spec.length > 8,
        )
