"""The receive path: decode mapped frames and validate them the way opendbc's CANParser does.

For each mapped message the parser keeps the time of the last accepted
frame (monotonic, stamped on arrival), its rolling counter, and for each
mapped signal the last good value. A frame is

* dropped, and counted, if its length differs from the DBC's, its checksum
  is wrong, its counter repeats the previous one or goes backwards (a gap of
  half the counter's range or more), or it cannot be decoded;
* accepted with its counter gap counted (frames lost on the way);
* accepted, with the signal marked unavailable until a good value comes,
  if a mapped signal carries the DBC's invalid value (``GenSigInvalidValue``)
  or lies outside the DBC's range.

An input is valid while its message is not timed out and its signal is
available. Error frames and frames of unmapped IDs are counted and ignored.
No value is ever extrapolated: the caller sees the last good value, its
age and whether it is valid.
"""

from __future__ import annotations

import collections.abc
import math
from dataclasses import dataclass, field, fields
from typing import cast

import can

from . import e2e
from .mapping import Binding, Mapping, RxMessage

CAN_ERR_BUSOFF = 0x00000040
"""Bus-off bit in the ID of an error frame (linux/can/error.h)."""

MS_NS = 1_000_000


@dataclass
class RxStats:
    """Counters of the receive path (monotonically increasing)."""

    frames: int = 0
    accepted: int = 0
    bad_length: int = 0
    bad_checksum: int = 0
    repeated_counter: int = 0
    stale_counter: int = 0
    """Frames whose counter went backwards (a replayed or reordered frame)."""
    lost_frames: int = 0
    """Frames missing according to counter gaps."""
    decode_errors: int = 0
    invalid_values: int = 0
    out_of_range: int = 0
    remote_frames: int = 0
    unknown_ids: int = 0
    error_frames: int = 0
    bus_off: int = 0
    timeouts: int = 0
    """Transitions of a message from received to timed out."""
    non_finite: int = 0

    @property
    def bad_frames(self) -> int:
        """Frames of mapped messages that were dropped or carried an unusable value."""
        return (
            self.bad_length
            + self.bad_checksum
            + self.repeated_counter
            + self.stale_counter
            + self.decode_errors
            + self.invalid_values
            + self.out_of_range
            + self.remote_frames
            + self.non_finite
        )

    def as_dict(self) -> dict[str, int]:
        out = {f.name: int(getattr(self, f.name)) for f in fields(self)}
        out["bad_frames"] = self.bad_frames
        return out


@dataclass
class _MessageState:
    spec: RxMessage
    timeout_ns: int
    last_ns: int | None = None
    counter: int | None = None
    timed_out: bool = True


@dataclass
class _InputState:
    binding: Binding
    message: _MessageState
    value: float = math.nan
    available: bool = False
    seq: int = 0
    """Number of good samples so far (tells a fresh sample from a held one)."""
    source_ts: float = math.nan
    """The frame's own timestamp of the last good sample (python-can's, wall clock)."""


@dataclass
class InputParser:
    """Decoder and validator of the mapped input frames."""

    mapping: Mapping
    stats: RxStats = field(default_factory=RxStats)

    def __post_init__(self) -> None:
        self._messages = {
            key: _MessageState(spec, int(round(spec.timeout_s * 1e9)))
            for key, spec in self.mapping.rx.items()
        }
        self._inputs: dict[str, _InputState] = {}
        self._by_message: dict[tuple[int, bool], list[_InputState]] = {}
        for name, binding in self.mapping.inputs.items():
            spec = self.mapping.input_message[name]
            key = (spec.frame_id, spec.is_extended)
            st = _InputState(binding, self._messages[key])
            self._inputs[name] = st
            self._by_message.setdefault(key, []).append(st)

    def feed(self, msg: can.Message, now_ns: int) -> bool:
        """Process one received frame; True if it was accepted."""
        st = self.stats
        st.frames += 1
        if msg.is_error_frame:
            st.error_frames += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                st.bus_off += 1
            return False
        key = (msg.arbitration_id, bool(msg.is_extended_id))
        ms = self._messages.get(key)
        if ms is None:
            st.unknown_ids += 1
            return False
        if msg.is_remote_frame:
            st.remote_frames += 1
            return False
        spec = ms.spec
        data = msg.data
        if msg.dlc != spec.length or len(data) != spec.length:
            st.bad_length += 1
            return False
        prot = spec.protection
        if prot.checksum_fn is not None and data[prot.checksum_byte] != prot.checksum_fn(
            data, spec.frame_id, prot.checksum_byte
        ):
            st.bad_checksum += 1
            return False
        try:
            decoded = spec.db.decode(bytes(data), decode_choices=False, scaling=False)
        except Exception:  # cantools raises DecodeError and others on malformed data
            st.decode_errors += 1
            return False
        # Raw decoding without choices gives a flat signal -> integer mapping.
        raw = cast(collections.abc.Mapping[str, int], decoded)
        if prot.counter is not None:
            counter = int(raw[prot.counter])
            fresh_link = ms.last_ns is not None and not ms.timed_out
            if fresh_link and ms.counter is not None:
                gap = e2e.counter_gap(ms.counter, counter, prot.counter_bits)
                if gap < 0:
                    st.repeated_counter += 1
                    return False
                if gap >= (1 << prot.counter_bits) // 2:
                    # More than half the counter's range ahead is taken as behind.
                    st.stale_counter += 1
                    return False
                st.lost_frames += gap
            ms.counter = counter
        ms.last_ns = now_ns
        ms.timed_out = False
        st.accepted += 1
        for inp in self._by_message[key]:
            check = inp.binding.signal
            r = raw[check.name]
            if check.invalid_raw is not None and r == check.invalid_raw:
                st.invalid_values += 1
                inp.available = False
                continue
            phys = check.physical(float(r))
            if not check.in_range(phys):
                st.out_of_range += 1
                inp.available = False
                continue
            value = phys * inp.binding.factor
            if not math.isfinite(value):
                st.non_finite += 1
                inp.available = False
                continue
            inp.value = value
            inp.available = True
            inp.seq += 1
            inp.source_ts = float(msg.timestamp)
        return True

    def update(self, now_ns: int) -> None:
        """Mark messages whose last frame is older than their timeout (counted once each)."""
        for ms in self._messages.values():
            if ms.timed_out or ms.last_ns is None:
                continue
            if now_ns - ms.last_ns > ms.timeout_ns:
                ms.timed_out = True
                self.stats.timeouts += 1

    def valid(self, name: str) -> bool:
        """Whether an input is usable now (call `update` first)."""
        inp = self._inputs[name]
        return inp.available and not inp.message.timed_out

    def value(self, name: str) -> float:
        """Last good value of an input in the observer's unit (NaN before the first)."""
        return self._inputs[name].value

    def seq(self, name: str) -> int:
        """Count of good samples of an input."""
        return self._inputs[name].seq

    def source_timestamp(self, name: str) -> float:
        """python-can timestamp of the frame that carried the last good sample [s]."""
        return self._inputs[name].source_ts
