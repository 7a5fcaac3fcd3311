"""Per speed input: checks beyond the DBC, each with its own counter.

* gradient: a wheel speed sample that differs from the last accepted one by
  more than ``max_wheel_accel_radps2`` times the time between them (plus the
  noise and quantisation allowance) is dropped and counted
  (``implausible_gradient``). The time between them is the larger of the
  arrival times' difference, the frames sent meanwhile (counter gaps
  included) times the DBC cycle time, and the frames' own receive times, so
  frames drained together after a stall are not judged as simultaneous. If
  samples keep being dropped for longer than the message's timeout, the input
  becomes unavailable. After a timeout the next sample is accepted as it is
  (a resynchronisation);
* speed mismatch: whenever a new vehicle or wheel speed sample arrives, a
  wheel surface speed r |w| above |v| + max(margin, fraction |v|) makes that
  wheel speed invalid until a sample brings it back within (episodes counted,
  ``speed_mismatch``). A braked or locked wheel is slower than the vehicle,
  which is never flagged;
* stuck: the same raw vehicle or wheel speed in ``stuck_frames`` accepted
  frames in a row, at a surface speed of at least ``standstill_mps``, makes
  that input invalid until the raw value changes (episodes counted,
  ``stuck``). A standstill reads a constant zero legitimately, and torques are
  not checked (a steady brake is steady).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..mapping import Binding
from ..spec import PlausibilityConfig as Plausibility
from .stats import RxStats

NS_S = 1e-9


@dataclass
class SpeedChecks:
    """The plausibility state of one speed input."""

    binding: Binding
    cycle_s: float
    """The message's DBC cycle time [s]."""
    timeout_s: float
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
    """Only a wheel speed: its surface speed exceeds the vehicle speed beyond the margin."""

    @property
    def holds(self) -> bool:
        """Whether a check holds the input invalid now."""
        return self.stuck or self.mismatch


def plausible_step(
    chk: SpeedChecks,
    value: float,
    last: float,
    now_ns: int,
    stamp: float,
    lim: Plausibility,
    st: RxStats,
) -> tuple[bool, bool]:
    """Whether a wheel speed sample ``value`` is reachable from the input's value ``last``.

    Returns (accepted, expired): a dropped sample is counted, and ``expired`` tells that
    samples have been dropped for longer than the timeout (the held value is then as old as
    a timed-out one).
    """
    if chk.good_ns is None:
        return True, False
    # The frames' own receive times too (the kernel's, for socketcan): a sender slower
    # than the DBC's cycle, drained in a burst after a stall, is judged on its real
    # spacing. Clocks that step only make this larger, never the check stricter.
    gap = stamp - chk.good_stamp
    elapsed_s = max(
        (now_ns - chk.good_ns) * NS_S,
        chk.frames_since_good * chk.cycle_s,
        gap if math.isfinite(gap) else 0.0,
    )
    allowed = lim.max_wheel_accel_radps2 * elapsed_s + chk.binding.step_tolerance
    if abs(value - last) <= allowed:
        return True, False
    st.implausible_gradient += 1
    return False, elapsed_s > chk.timeout_s


def judge_stuck(chk: SpeedChecks, raw: float, value: float, lim: Plausibility, st: RxStats) -> bool:
    """Track runs of one raw value; False while the input is stuck."""
    if raw == chk.last_raw:
        chk.repeats += 1
    else:
        chk.last_raw = raw
        chk.repeats = 1
    stuck = (
        lim.stuck_frames > 0
        and chk.repeats >= lim.stuck_frames
        and abs(value) * chk.binding.radius_m >= lim.standstill_mps
    )
    if stuck and not chk.stuck:
        st.stuck += 1
    chk.stuck = stuck
    return not stuck


def judge_mismatch(
    wheel: SpeedChecks, wheel_value: float, speed_mps: float, lim: Plausibility, st: RxStats
) -> None:
    """Compare a wheel's surface speed with the vehicle speed (latest good values)."""
    speed = abs(speed_mps)
    limit = speed + max(lim.speed_margin_mps, lim.speed_margin_fraction * speed)
    mismatch = abs(wheel_value) * wheel.binding.radius_m > limit
    if mismatch and not wheel.mismatch:
        st.speed_mismatch += 1
    wheel.mismatch = mismatch
