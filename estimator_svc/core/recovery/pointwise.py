"""The paper's recovery (31): xi = f3_hat h(vr_hat) / (|vr_hat| z_hat), pointwise.

Applied to the smoothed injection and held while not observable; its band comes from a
running variance of the recovered xi. The SMO + Butterworth baseline uses it.

The recovery is computed by `_observer_kernel.recovery_step`.
"""

from __future__ import annotations

POINTWISE_VARIANCE_TIME_S = 0.2
"""Time constant of the running variance behind the pointwise recovery's band [s]."""
