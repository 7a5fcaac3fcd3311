"""Surface changes: a step detector on the block ratio and a two-sided CUSUM.

* The step detector compares a 2-block mean of the block's own ratio r = dI / dPsi with
  a 10-block mean, in units of r's measured scatter. A slow bias (the slow speed error)
  shifts both means alike, so it neither hides a jump nor raises a false one.
* A two-sided CUSUM on the normalised innovations of the block filter catches slower
  changes.

An alarm restarts the block filter (`block_kf.finish`); while either test is half way to
an alarm the published estimate is not valid (`suspect`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import _num
from .block_kf import BlockUpdate
from .config import RecoveryConfig

RATIO_FAST = 0.5
RATIO_SLOW = 0.1
RATIO_VAR = 0.05
"""Gains per block of the ratio's 2-block mean, 10-block mean and 20-block variance."""
RATIO_DIFF_GAIN = RATIO_FAST / (2.0 - RATIO_FAST) + RATIO_SLOW / (2.0 - RATIO_SLOW)
"""Variance of (fast mean - slow mean) per unit variance of a white ratio series."""
RATIO_JUMP_SIGMAS = 7.0
RATIO_JUMP_MIN_REL = 0.1
RATIO_JUMP_BLOCKS = 1
RATIO_MIN_BLOCKS = 5
RATIO_FLOOR_REL = 0.01
"""A step counts when the two means differ by 10% of xi on a block and by 7 scatters on that
block or the one before, after five blocks of history; the scatter is at least 1% of xi.
With fewer scatters the detector restarts the filter on noise (6 and 5 restart hard braking
under realistic noise 4 and 8 times instead of once); with more, or with both tests required
on the same block, a switch whose first block of the new level is only partly in is missed
until the CUSUM catches it, seconds later."""

XI_PLAUSIBLE = (0.5, 16.0)
"""Range of xi a detected step may start at: half the dry reference (1) to twice the ice
reference (8) [-]."""

SUSPECT_FRACTION = 0.5
"""Fraction of the CUSUM threshold above which a published estimate is not valid."""


class StepDetectorState(NamedTuple):
    """State of the change tests (floats, or arrays (N,) for a batch)."""

    cusum_pos: _num.FloatOrArray
    cusum_neg: _num.FloatOrArray
    changes: _num.FloatOrArray
    """Surface changes detected so far."""
    r_fast: _num.FloatOrArray
    r_slow: _num.FloatOrArray
    """2-block and 10-block means of the block ratio [-]."""
    r_var: _num.FloatOrArray
    """Running variance of the ratio about its slow mean."""
    r_count: _num.FloatOrArray
    """Blocks of ratio history."""
    jump_run: _num.FloatOrArray
    """Blocks in a row that passed the step test."""
    ratio_wide_prev: _num.FloatOrArray
    """1 if the previous usable block's gap exceeded the scatter test (without an alarm)."""


def initial_state(zero: _num.FloatOrArray) -> StepDetectorState:
    """No history; ``zero`` is 0.0 or an array of zeros of the batch's shape."""
    return StepDetectorState(
        cusum_pos=zero,
        cusum_neg=zero,
        changes=zero,
        r_fast=zero,
        r_slow=zero,
        r_var=zero,
        r_count=zero,
        jump_run=zero,
        ratio_wide_prev=zero,
    )


class Alarm(NamedTuple):
    """A block's verdict."""

    alarm: bool | np.ndarray
    """A surface change was detected."""
    start_at: bool | np.ndarray
    """The change was seen by the step test on a block whose ratio is as precise as a
    published estimate and plausible: the new level starts at that ratio."""
    ratio: _num.FloatOrArray
    """The block's ratio dI / dPsi [-]."""


def update(
    det: StepDetectorState, upd: BlockUpdate, xi: _num.FloatOrArray, cfg: RecoveryConfig
) -> tuple[StepDetectorState, Alarm]:
    """Test one block for a surface change; ``xi`` is the filter's value before the block."""
    active = upd.active
    u = upd.u
    # Two-sided CUSUM on the normalised innovation (only while xi is learnt).
    cp = _num.where(active, _num.maximum(det.cusum_pos + u - cfg.cusum_drift, 0.0), det.cusum_pos)
    cn = _num.where(active, _num.maximum(det.cusum_neg - u - cfg.cusum_drift, 0.0), det.cusum_neg)
    dpsi = upd.dpsi
    nonzero = _num.absolute(dpsi) > 0.0
    usable = active & nonzero
    ratio = upd.i_mean / _num.where(nonzero, dpsi, 1.0 + 0.0 * dpsi)
    fresh_r = usable & (det.r_count <= 0.0)
    r_fast = _num.where(
        usable,
        _num.where(fresh_r, ratio, det.r_fast + RATIO_FAST * (ratio - det.r_fast)),
        det.r_fast,
    )
    r_slow0 = _num.where(fresh_r, ratio, det.r_slow)
    floor2 = (RATIO_FLOOR_REL * xi) ** 2
    spread = _num.sqrt((floor2 + _num.maximum(det.r_var - floor2, 0.0)) * RATIO_DIFF_GAIN)
    gap = _num.absolute(r_fast - r_slow0)
    # The scatter test may have held on the previous block: once a step begins, the 10-block
    # mean and the scatter take part of it in, and the gap in scatters can fall below the
    # threshold on the very block where it first exceeds 10% of xi.
    wide = gap > RATIO_JUMP_SIGMAS * spread
    jump = (
        usable
        & (det.r_count >= RATIO_MIN_BLOCKS)
        & (wide | (det.ratio_wide_prev > 0.0))
        & (gap > RATIO_JUMP_MIN_REL * _num.absolute(xi))
    )
    jump_run = _num.where(jump, det.jump_run + 1.0, 0.0 * det.jump_run)
    calm = usable & _num.logical_not(jump)
    resid = ratio - r_slow0
    r_slow = _num.where(calm, r_slow0 + RATIO_SLOW * resid, r_slow0)
    r_var = _num.where(
        calm & (det.r_count > 0.0), det.r_var + RATIO_VAR * (resid * resid - det.r_var), det.r_var
    )
    r_count = _num.where(usable, det.r_count + 1.0, det.r_count)
    step_alarm = jump_run >= RATIO_JUMP_BLOCKS
    alarm = (cp > cfg.cusum_threshold) | (cn > cfg.cusum_threshold) | step_alarm
    # After a change the ratio's history restarts at the new level.
    r_slow = _num.where(alarm, r_fast, r_slow)
    jump_run = _num.where(alarm, 0.0 * jump_run, jump_run)
    # A step seen on a block whose ratio is as precise as a published estimate (its measured
    # scatter within the validity limit of both the old and the new level) and physically
    # plausible starts the new level at that ratio, one block earlier than the re-opened
    # filter would reach it. Elsewhere (5% noise) the next blocks find the level: the filter
    # weighs its data by errors relative to xi, so a wild start would lock it out.
    limit = cfg.valid_relative_std * _num.minimum(_num.absolute(r_slow0), ratio)
    start_at = (
        step_alarm
        & (ratio >= XI_PLAUSIBLE[0])
        & (ratio <= XI_PLAUSIBLE[1])
        & (det.r_var <= limit**2)
    )
    new = StepDetectorState(
        cusum_pos=_num.where(alarm, 0.0 * cp, cp),
        cusum_neg=_num.where(alarm, 0.0 * cn, cn),
        changes=det.changes + _num.where(alarm, 1.0, 0.0),
        r_fast=r_fast,
        r_slow=r_slow,
        r_var=r_var,
        r_count=r_count,
        jump_run=jump_run,
        ratio_wide_prev=_num.where(
            usable, _num.where(wide & _num.logical_not(alarm), 1.0, 0.0), det.ratio_wide_prev
        ),
    )
    return new, Alarm(alarm, start_at, ratio)


def suspect(det: StepDetectorState, cfg: RecoveryConfig) -> bool | np.ndarray:
    """Whether a test is half way to an alarm (the road may have changed: do not vouch for
    xi then)."""
    return (
        (det.cusum_pos > SUSPECT_FRACTION * cfg.cusum_threshold)
        | (det.cusum_neg > SUSPECT_FRACTION * cfg.cusum_threshold)
        | (det.jump_run > 0.0)
    )
