"""Per message: the frame's length, checksum and rolling counter, and the frames lost.

A frame is dropped, and counted, if its length differs from the DBC's, its checksum
is wrong, its counter repeats the previous one or goes backwards (a gap of half the
counter's range or more), or it cannot be decoded. A counter that skips is accepted
and the frames lost on the way are counted; after a long silence the count comes
from the frames' receive times where the counter cannot tell (it wraps).
"""

from __future__ import annotations

import collections.abc
import math
from dataclasses import dataclass
from typing import cast

import can

from .. import e2e
from ..mapping import RxMessage
from .stats import RxStats

CAN_ERR_BUSOFF = 0x00000040
"""Bus-off bit in the ID of an error frame (linux/can/error.h)."""

NS_S = 1e-9
"""Seconds per nanosecond."""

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
class MessageState:
    """What is known of one mapped message between its frames."""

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


@dataclass(frozen=True)
class Accepted:
    """A frame that passed the framing checks."""

    raw: collections.abc.Mapping[str, float]
    """Raw signal values (no scaling, no value tables)."""
    advance: int
    """Frames of this message sent since the previous accepted one (lost ones included)."""
    fresh_link: bool
    """Whether the message was being received (not timed out) before this frame."""


def accept(ms: MessageState, msg: can.Message, now_ns: int, stats: RxStats) -> Accepted | None:
    """Check one frame of a mapped message; None (and a counter) if it is dropped."""
    spec = ms.spec
    data = msg.data
    if msg.dlc != spec.length or len(data) != spec.length:
        stats.bad_length += 1
        return None
    prot = spec.protection
    if prot.checksum_fn is not None and data[prot.checksum_byte] != prot.checksum_fn(
        data, spec.frame_id, prot.checksum_byte
    ):
        stats.bad_checksum += 1
        return None
    try:
        decoded = spec.db.decode(bytes(data), decode_choices=False, scaling=False)
    except Exception:  # cantools raises DecodeError and others on malformed data
        stats.decode_errors += 1
        return None
    # Raw decoding without choices gives a flat signal -> integer mapping.
    raw = cast(collections.abc.Mapping[str, float], decoded)
    if prot.protected:
        cs = prot.checksum
        whole = cs is not None and cs in raw and all(n in raw for n in prot.protected)
        if not whole or int(raw[cs]) != e2e.signal_sum(raw, prot.protected):  # type: ignore[index]
            stats.bad_checksum += 1
            return None
    advance = 1
    fresh_link = ms.last_ns is not None and not ms.timed_out
    if prot.counter is not None:
        if prot.counter not in raw:  # a multiplexed message without it in this frame
            stats.decode_errors += 1
            return None
        advance_or_none = _counter(ms, int(raw[prot.counter]), msg, now_ns, fresh_link, stats)
        if advance_or_none is None:
            return None
        advance = advance_or_none
    ms.last_ns = now_ns
    ms.timed_out = False
    stats.accepted += 1
    return Accepted(raw, advance, fresh_link)


def _counter(
    ms: MessageState, counter: int, msg: can.Message, now_ns: int, fresh_link: bool, st: RxStats
) -> int | None:
    """Judge a frame's counter: the frames it advances by, or None if it repeats or is stale."""
    prot = ms.spec.protection
    stamp = float(msg.timestamp)
    dt = stamp - ms.stamp
    lost_by_time = _lost_by_time(ms, dt, now_ns) if fresh_link else None
    # How long this frame waited for us: its receive time against its arrival, on
    # the offset of the least delayed frames (decaying, so a clock step is followed).
    offset = stamp - now_ns * NS_S
    if math.isfinite(offset):
        ms.offset = max(offset, ms.offset - OFFSET_DECAY_S)
        queued_s = ms.offset - offset
    else:
        queued_s = 0.0
    advance = 1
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
            return None
        if gap >= (1 << prot.counter_bits) // 2:
            # More than half the counter's range ahead is taken as behind.
            st.stale_counter += 1
            return None
        st.lost_frames += gap
        advance = gap + 1
        each = dt / advance  # the frames lost in between took their share
        if 0.0 < each < SPACING_OUTLIER * ms.spacing or (
            ms.spacing == 0.0 and 0.0 < each < ms.spec.timeout_s
        ):
            ms.spacing = each if ms.spacing == 0.0 else ms.spacing + 0.05 * (each - ms.spacing)
    ms.counter = counter
    ms.stamp = stamp
    ms.queued_s = queued_s
    return advance


def _lost_by_time(ms: MessageState, dt: float, now_ns: int) -> int | None:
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
