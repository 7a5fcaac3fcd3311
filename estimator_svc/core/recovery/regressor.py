"""Smoothing of the observer's signals and the regressor of the xi regression.

In the sliding mode the injection equals E1 f3 (30), and f3 = xi phi with
phi = |vr| z / h(vr). Per observer step this module forms:

* the injection, corrected for the model's own feedback on the noise of the sliding
  output s (``nu + A_bar_11 (s_hat - s_smooth)``, with s_smooth a triple exponential
  smoother of s_hat, which has no lag on a quadratic trend), then smoothed;
* the regressor phi per step, linear in the noisy vr and z (sign and Stribeck level from
  the smoothed slip), with the bias cov(vr, z) removed by a running estimate of the
  covariance of their high-passed parts, smoothed by the same filter as the injection so
  that F(xi phi) = xi F(phi) on any slip profile;
* the white-noise variance of the sliding output, from its second differences;
* whether xi is observable: slip and bristle state large enough, and the slip not
  changing faster than the smoothing follows.

The smoothers start at the first sample of a settled observer (and follow the estimate
without memory until then), so they carry no start-up transient.

The smoothers and the regressor are computed by `_observer_kernel.recovery_step`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import _num


class ObserverSignals(NamedTuple):
    """What the observer hands the recovery at each of its steps (floats, or arrays (N,)).

    Attributes
    ----------
    nu : injection applied over the step (filtered, for the SMO baseline) [m/s^2]
    vr : slip speed of the observer at the step's end [m/s]
    z : bristle state of the observer at the step's end [m]
    s_meas : measured sliding output [m/s] (for the noise estimate)
    s_hat : the observer's sliding coordinate c x_hat [m/s]
    wheel_abs_radps : |w| at the step [rad/s] (A_bar_11 depends on it)
    fresh : whether s_meas is a new sample (the noise estimate uses new samples only)
    settled : whether the observer is in its sliding mode and converged
    slow_sigma_mps : current standard deviation of the slow slip error [m/s] (large while
        the reduced-order observer converges); None: the design's steady value
    """

    nu: _num.FloatOrArray
    vr: _num.FloatOrArray
    z: _num.FloatOrArray
    s_meas: _num.FloatOrArray
    s_hat: _num.FloatOrArray
    wheel_abs_radps: _num.FloatOrArray
    fresh: bool | np.ndarray
    settled: bool | np.ndarray
    slow_sigma_mps: _num.FloatOrArray | None = None
