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

Then the speed inputs are checked for plausibility (`Plausibility`, from
``[plausibility]``), each check with its own counter:

* gradient: a wheel speed sample that differs from the last accepted one by
  more than ``max_wheel_accel_radps2`` times the time between them (plus the
  noise and quantisation allowance) is dropped and counted
  (``implausible_gradient``). The time between them is the larger of the
  arrival times' difference and the frames sent meanwhile (counter gaps
  included) times the DBC cycle time, so frames drained together after a
  stall are not judged as simultaneous. If samples keep being dropped for
  longer than the message's timeout, the input becomes unavailable. After a
  timeout the next sample is accepted as it is (a resynchronisation);
* speed mismatch: whenever a new vehicle or wheel speed sample arrives, a
  wheel surface speed r |w| above |v| + max(margin, fraction |v|) makes the
  wheel speed invalid until a sample brings it back within (episodes counted,
  ``speed_mismatch``). A braked or locked wheel is slower than the vehicle,
  which is never flagged;
* stuck: the same raw vehicle or wheel speed in ``stuck_frames`` accepted
  frames in a row, at a surface speed of at least ``standstill_mps``, makes
  that input invalid until the raw value changes (episodes counted,
  ``stuck``). A standstill reads a constant zero legitimately, and the brake
  input is not checked (a steady brake is steady).

An input is valid while its message is not timed out, its signal is
available and no plausibility check holds it. Error frames and frames of
unmapped IDs are counted and ignored. No value is ever extrapolated: the
caller sees the last good value, its age and whether it is valid.
"""

from __future__ import annotations

import collections.abc
import math
from dataclasses import dataclass, field, fields
from typing import cast

import can

from . import e2e
from .mapping import Binding, Mapping, Plausibility, RxMessage

CAN_ERR_BUSOFF = 0x00000040
"""Bus-off bit in the ID of an error frame (linux/can/error.h)."""

MS_NS = 1_000_000
NS_S = 1e-9
"""Seconds per nanosecond."""

VEHICLE_SPEED = "vehicle_speed"
WHEEL_SPEED = "wheel_speed"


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
    implausible_gradient: int = 0
    """Wheel speed samples dropped for implying an impossible angular acceleration."""
    speed_mismatch: int = 0
    """Episodes of the wheel's surface speed exceeding the vehicle speed beyond the margin."""
    stuck: int = 0
    """Episodes of a moving speed signal repeating one raw value ``stuck_frames`` times."""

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
            + self.implausible_gradient
        )

    def as_dict(self) -> dict[str, int]:
        out = {f.name: int(getattr(self, f.name)) for f in fields(self)}
        out["bad_frames"] = self.bad_frames
        return out


MAX_QUEUE_DELAY_S = 2.0
"""Longer than frames wait in a receive queue (a socket's holds well under a second of a
busy bus): a larger gap between receive and arrival times is a wall-clock step."""
OFFSET_DECAY_S = 1e-5
"""Per frame, how fast the least-delay offset follows a backward clock step (10 ms/s at
1 kHz)."""
SPACING_OUTLIER = 3.5
"""A gap between frames beyond this many typical spacings means frames were lost in numbers
the counter cannot tell apart (a 4-bit counter wraps every 16)."""


@dataclass
class _MessageState:
    spec: RxMessage
    timeout_ns: int
    last_ns: int | None = None
    counter: int | None = None
    timed_out: bool = True
    stamp: float = math.inf
    """Receive timestamp of the last accepted frame [s] (inf: none yet)."""
    spacing: float = 0.0
    """Typical time between its frames, from their receive times [s] (0: not known yet)."""
    offset: float = -math.inf
    """Receive time minus arrival time of its least delayed recent frames [s]."""
    queued_s: float = 0.0
    """How long the last accepted frame waited between its receive time and our reading it."""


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
    surface_m: float = 0.0
    """Rolling radius turning the value into a surface speed [m]; 0: not a speed (no stuck
    check)."""
    gradient: bool = False
    """Whether the wheel-speed gradient check applies."""
    good_ns: int | None = None
    """Arrival time of the last accepted sample [ns, monotonic]."""
    good_stamp: float = math.inf
    """Receive timestamp of the last accepted sample [s] (inf: none yet)."""
    frames_since_good: int = 0
    """Frames of the message sent since the last accepted sample (lost ones included)."""
    last_raw: float | None = None
    repeats: int = 0
    """Accepted samples in a row with the raw value ``last_raw``."""
    stuck: bool = False
    mismatch: bool = False
    """Only the wheel speed: its surface speed exceeds the vehicle speed beyond the margin."""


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
        self._limits: Plausibility = self.mapping.plausibility
        self._inputs: dict[str, _InputState] = {}
        self._by_message: dict[tuple[int, bool], list[_InputState]] = {}
        radius = self._limits.wheel_radius_m
        for name, binding in self.mapping.inputs.items():
            spec = self.mapping.input_message[name]
            key = (spec.frame_id, spec.is_extended)
            st = _InputState(binding, self._messages[key])
            if name == VEHICLE_SPEED:
                st.surface_m = 1.0
            elif name == WHEEL_SPEED:
                st.surface_m = radius
                st.gradient = True
            self._inputs[name] = st
            self._by_message.setdefault(key, []).append(st)
        self._vehicle = self._inputs.get(VEHICLE_SPEED)
        self._wheel = self._inputs.get(WHEEL_SPEED)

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
        raw = cast(collections.abc.Mapping[str, float], decoded)
        advance = 1  # frames of this message sent since the previous accepted one
        fresh_link = ms.last_ns is not None and not ms.timed_out
        if prot.counter is not None:
            if prot.counter not in raw:  # a multiplexed message without it in this frame
                st.decode_errors += 1
                return False
            counter = int(raw[prot.counter])
            stamp = float(msg.timestamp)
            dt = stamp - ms.stamp
            lost_by_time = self._lost_by_time(ms, dt, now_ns) if fresh_link else None
            # How long this frame waited for us: its receive time against its arrival, on
            # the offset of the least delayed frames (decaying, so a clock step is followed).
            offset = stamp - now_ns * NS_S
            if math.isfinite(offset):
                ms.offset = max(offset, ms.offset - OFFSET_DECAY_S)
                queued_s = ms.offset - offset
            else:
                queued_s = 0.0
            if lost_by_time is not None and ms.counter is not None:
                # More frames went missing than the counter can tell (a burst dropped by a
                # full socket queue): count them by time, consistent with the counter.
                m = 1 << prot.counter_bits
                residue = (counter - ms.counter - 1) & (m - 1)
                # A counter in sequence after a long gap is a sender that paused with us (a
                # stalled machine), not exactly 16k frames lost: only a counter that moved
                # on is read with the time.
                wraps = round((lost_by_time - residue) / m) if residue else 0
                lost = residue + m * max(0, wraps)
                st.lost_frames += lost
                advance = lost + 1
            elif fresh_link and ms.counter is not None:
                gap = e2e.counter_gap(ms.counter, counter, prot.counter_bits)
                if gap < 0:
                    st.repeated_counter += 1
                    return False
                if gap >= (1 << prot.counter_bits) // 2:
                    # More than half the counter's range ahead is taken as behind.
                    st.stale_counter += 1
                    return False
                st.lost_frames += gap
                advance = gap + 1
                each = dt / advance  # the frames lost in between took their share
                if 0.0 < each < SPACING_OUTLIER * ms.spacing or (
                    ms.spacing == 0.0 and 0.0 < each < spec.timeout_s
                ):
                    ms.spacing = (
                        each if ms.spacing == 0.0 else ms.spacing + 0.05 * (each - ms.spacing)
                    )
            ms.counter = counter
            ms.stamp = stamp
            ms.queued_s = queued_s
        ms.last_ns = now_ns
        ms.timed_out = False
        st.accepted += 1
        speeds = False
        for inp in self._by_message[key]:
            inp.frames_since_good += advance
            check = inp.binding.signal
            r = raw.get(check.name)
            if r is None:  # a multiplexed signal not carried by this frame
                continue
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
            stamp = float(msg.timestamp)
            if inp.gradient and fresh_link and not self._plausible_step(inp, value, now_ns, stamp):
                continue
            inp.good_ns = now_ns
            inp.good_stamp = stamp
            inp.frames_since_good = 0
            if inp.surface_m > 0.0:
                speeds = True
                if not self._judge_stuck(inp, r, value):
                    continue
            inp.value = value
            inp.available = True
            inp.seq += 1
            inp.source_ts = float(msg.timestamp)
        if speeds:
            self._judge_mismatch()
        return True

    @staticmethod
    def _lost_by_time(ms: _MessageState, dt: float, now_ns: int) -> int | None:
        """Frames missed since the last accepted one by the receive times, when that is more
        than a few (None otherwise, or before the spacing is known).

        Only after the frame before the gap waited in our receive queue (we were stalled, so
        the queue could overflow and drop the newest frames). Receive times are wall-clock
        times: a gap that the arrival (monotonic) times do not show, beyond what a socket's
        queue can hold back, is the wall clock stepping, not frames lost.
        """
        if ms.spacing <= 0.0 or not dt > SPACING_OUTLIER * ms.spacing or not math.isfinite(dt):
            return None
        if ms.queued_s < SPACING_OUTLIER * ms.spacing:
            # The frame before the gap did not wait in a backed-up queue: nothing of ours could
            # overflow, so the sender paused (a late sender keeps its counter in sequence).
            return None
        assert ms.last_ns is not None
        if dt - (now_ns - ms.last_ns) * 1e-9 > MAX_QUEUE_DELAY_S:
            return None
        return max(0, round(dt / ms.spacing) - 1)

    def _plausible_step(self, inp: _InputState, value: float, now_ns: int, stamp: float) -> bool:
        """Whether a wheel speed sample is reachable from the last accepted one (counts and,
        after a timeout's worth of dropped samples, clears availability if not)."""
        if inp.good_ns is None:
            return True
        spec = inp.message.spec
        # The frames' own receive times too (the kernel's, for socketcan): a sender slower
        # than the DBC's cycle, drained in a burst after a stall, is judged on its real
        # spacing. Clocks that step only make this larger, never the check stricter.
        elapsed_s = max(
            (now_ns - inp.good_ns) * NS_S,
            inp.frames_since_good * spec.cycle_s,
            stamp - inp.good_stamp if math.isfinite(stamp - inp.good_stamp) else 0.0,
        )
        lim = self._limits
        allowed = lim.max_wheel_accel_radps2 * elapsed_s + lim.wheel_step_tolerance_radps
        if abs(value - inp.value) <= allowed:
            return True
        self.stats.implausible_gradient += 1
        if elapsed_s > spec.timeout_s:
            inp.available = False  # the held value is as old as a timed-out one
        return False

    def _judge_stuck(self, inp: _InputState, raw: float, value: float) -> bool:
        """Track runs of one raw value; False while the input is stuck."""
        if raw == inp.last_raw:
            inp.repeats += 1
        else:
            inp.last_raw = raw
            inp.repeats = 1
        lim = self._limits
        stuck = (
            lim.stuck_frames > 0
            and inp.repeats >= lim.stuck_frames
            and abs(value) * inp.surface_m >= lim.standstill_mps
        )
        if stuck and not inp.stuck:
            self.stats.stuck += 1
        inp.stuck = stuck
        return not stuck

    def _judge_mismatch(self) -> None:
        """Compare the wheel's surface speed with the vehicle speed (latest good values)."""
        w, v = self._wheel, self._vehicle
        if w is None or v is None or w.seq == 0 or v.seq == 0:
            return
        lim = self._limits
        speed = abs(v.value)
        limit = speed + max(lim.speed_margin_mps, lim.speed_margin_fraction * speed)
        mismatch = abs(w.value) * w.surface_m > limit
        if mismatch and not w.mismatch:
            self.stats.speed_mismatch += 1
        w.mismatch = mismatch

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
        return inp.available and not inp.message.timed_out and not inp.stuck and not inp.mismatch

    def value(self, name: str) -> float:
        """Last good value of an input in the observer's unit (NaN before the first)."""
        return self._inputs[name].value

    def seq(self, name: str) -> int:
        """Count of good samples of an input."""
        return self._inputs[name].seq

    def source_timestamp(self, name: str) -> float:
        """python-can timestamp of the frame that carried the last good sample [s]."""
        return self._inputs[name].source_ts
