"""Surface changes: a step detector on the block ratio and a two-sided CUSUM.

* The step detector compares a 2-block mean of the block's own ratio r = dI / dPsi with
  a 10-block mean, in units of r's measured scatter. A slow bias (the slow speed error)
  shifts both means alike, so it neither hides a jump nor raises a false one.
* A two-sided CUSUM on the normalised innovations of the block filter catches slower
  changes.

An alarm restarts the block filter (`block_kf.finish`); while either test is half way to
an alarm the published estimate is not valid (`suspect`).

The tests are computed by `_observer_kernel.detect` (once per block).
"""

from __future__ import annotations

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
