"""`InputParser`: routes each received frame through the checks and keeps every input's state.

For each mapped message the parser keeps the time of the last accepted frame
(monotonic, stamped on arrival) and its rolling counter (`framing`); for each mapped
signal the last good value (`values`) and, for speeds, the plausibility state
(`plausibility`). An input is valid while its message is not timed out, its signal is
available, no plausibility check holds it, and (after a bus-off) it has had a fresh
sample since. Error frames and frames of unmapped IDs are counted and ignored. No value
is ever extrapolated: the caller sees the last good value, whether it is fresh and
whether it is valid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import can

from ..mapping import Binding, Mapping
from ..spec import Measured
from . import framing, plausibility, values
from .framing import CAN_ERR_BUSOFF, MessageState
from .plausibility import SpeedChecks
from .stats import RxStats


@dataclass
class _InputState:
    binding: Binding
    message: MessageState
    value: float = math.nan
    available: bool = False
    seq: int = 0
    """Number of good samples so far (tells a fresh sample from a held one)."""
    source_ts: float = math.nan
    """The frame's own timestamp of the last good sample (python-can's, wall clock)."""
    checks: SpeedChecks | None = None
    """Plausibility state of a speed input (None: no such checks)."""
    awaiting_fresh: bool = False
    """After a bus-off: not valid until a fresh sample arrives."""


@dataclass
class InputParser:
    """Decoder and validator of the mapped input frames."""

    mapping: Mapping
    stats: RxStats = field(default_factory=RxStats)

    def __post_init__(self) -> None:
        self._messages = {
            key: MessageState(spec, int(round(spec.timeout_s * 1e9)))
            for key, spec in self.mapping.rx.items()
        }
        self._limits = self.mapping.plausibility
        self._inputs: dict[str, _InputState] = {}
        self._by_message: dict[tuple[int, bool], list[_InputState]] = {}
        for name, binding in self.mapping.inputs.items():
            spec = self.mapping.input_message[name]
            key = (spec.frame_id, spec.is_extended)
            st = _InputState(binding, self._messages[key])
            if binding.radius_m > 0.0:
                st.checks = SpeedChecks(binding, spec.cycle_s, spec.timeout_s)
            self._inputs[name] = st
            self._by_message.setdefault(key, []).append(st)
        speed = self.mapping.vehicle_speed
        self._vehicle = self._inputs.get(speed) if speed is not None else None
        self._wheels = [
            s for s in self._inputs.values() if s.binding.measured is Measured.WHEEL_SPEED
        ]

    def feed(self, msg: can.Message, now_ns: int) -> bool:
        """Process one received frame; True if it was accepted."""
        st = self.stats
        st.frames += 1
        if msg.is_error_frame:
            st.error_frames += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                st.bus_off += 1
                for inp in self._inputs.values():
                    inp.awaiting_fresh = True
            return False
        key = (msg.arbitration_id, bool(msg.is_extended_id))
        ms = self._messages.get(key)
        if ms is None:
            st.unknown_ids += 1
            return False
        if msg.is_remote_frame:
            st.remote_frames += 1
            return False
        frame = framing.accept(ms, msg, now_ns, st)
        if frame is None:
            return False
        speeds = False
        stamp = float(msg.timestamp)
        for inp in self._by_message[key]:
            chk = inp.checks
            if chk is not None:
                chk.frames_since_good += frame.advance
            r = frame.raw.get(inp.binding.signal.name)
            if r is None:  # a multiplexed signal not carried by this frame
                continue
            value = values.physical(inp.binding, r, st)
            if value is None:
                inp.available = False
                continue
            if chk is not None:
                if not self._plausible(inp, chk, value, frame.fresh_link, now_ns, stamp):
                    continue
                speeds = True
                if not plausibility.judge_stuck(chk, r, value, self._limits, st):
                    continue
            inp.value = value
            inp.available = True
            inp.awaiting_fresh = False
            inp.seq += 1
            inp.source_ts = stamp
        if speeds:
            self._judge_mismatch()
        return True

    def _plausible(
        self,
        inp: _InputState,
        chk: SpeedChecks,
        value: float,
        fresh_link: bool,
        now_ns: int,
        stamp: float,
    ) -> bool:
        """The gradient check of a wheel speed (after a timeout the next sample resyncs);
        records the sample as the last accepted one if it passes."""
        if inp.binding.measured is Measured.WHEEL_SPEED and fresh_link:
            ok, expired = plausibility.plausible_step(
                chk, value, inp.value, now_ns, stamp, self._limits, self.stats
            )
            if not ok:
                if expired:
                    inp.available = False  # the held value is as old as a timed-out one
                return False
        chk.good_ns = now_ns
        chk.good_stamp = stamp
        chk.frames_since_good = 0
        return True

    def _judge_mismatch(self) -> None:
        v = self._vehicle
        if v is None or v.seq == 0:
            return
        for w in self._wheels:
            if w.seq and w.checks is not None:
                plausibility.judge_mismatch(w.checks, w.value, v.value, self._limits, self.stats)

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
        held = inp.checks is not None and inp.checks.holds
        return inp.available and not inp.message.timed_out and not held and not inp.awaiting_fresh

    def value(self, name: str) -> float:
        """Last good value of an input in the observer's unit (NaN before the first)."""
        return self._inputs[name].value

    def seq(self, name: str) -> int:
        """Count of good samples of an input."""
        return self._inputs[name].seq

    def source_timestamp(self, name: str) -> float:
        """python-can timestamp of the frame that carried the last good sample [s]."""
        return self._inputs[name].source_ts
