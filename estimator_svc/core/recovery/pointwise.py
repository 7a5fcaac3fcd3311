"""The paper's recovery (31): xi = f3_hat h(vr_hat) / (|vr_hat| z_hat), pointwise.

Applied to the smoothed injection and held while not observable; its band comes from a
running variance of the recovered xi. The SMO + Butterworth baseline uses it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import _num
from .config import RecoveryConfig

POINTWISE_VARIANCE_TIME_S = 0.2
"""Time constant of the running variance behind the pointwise recovery's band [s]."""


class PointwiseState(NamedTuple):
    """The held estimate and the running moments of the recovered xi."""

    xi: _num.FloatOrArray
    xi_mean: _num.FloatOrArray
    xi_var: _num.FloatOrArray


def initial_state(zero: _num.FloatOrArray, cfg: RecoveryConfig) -> PointwiseState:
    return PointwiseState(xi=zero + cfg.xi_prior, xi_mean=zero, xi_var=zero + cfg.xi_prior_std**2)


def step(
    st: PointwiseState,
    f3: _num.FloatOrArray,
    phi: _num.FloatOrArray,
    use: bool | np.ndarray,
    period_s: float,
) -> PointwiseState:
    """(31) where the step is observable and the observer settled (``use``), else held."""
    phi_safe = _num.where(_num.absolute(phi) > 0.0, phi, 1.0 + 0.0 * phi)
    xi_raw = f3 / phi_safe
    xi = _num.where(use, xi_raw, st.xi)
    c = period_s / (POINTWISE_VARIANCE_TIME_S + period_s)
    mean = _num.where(use, st.xi_mean + c * (xi - st.xi_mean), st.xi_mean)
    var = _num.where(use, st.xi_var + c * ((xi - mean) ** 2 - st.xi_var), st.xi_var)
    return PointwiseState(xi, mean, var)
