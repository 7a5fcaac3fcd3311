"""Recovery of the adhesion coefficient xi from the observer's injection (30)-(31).

In the sliding mode the injection equals the equivalent value, nu = E1 f3
(30), and with f3 = xi |vr| z / h(vr) the paper recovers (31)::

    xi_hat = f3_hat h(vr_hat) / (|vr_hat| z_hat)

pointwise. That division is singular at vr -> 0 or z -> 0 (Remark 5) and, with
noisy measurements, divides one noisy quantity by another. Two recoveries are
offered:

``POINTWISE`` (`pointwise`): (31) on the smoothed injection, held while not
observable; the paper's method, used by the SMO + Butterworth baseline.

``INTEGRAL_KF``: xi as a parameter of a linear regression, in three parts:

* `regressor`: the injection corrected for the model's feedback on the sliding
  output's noise, the regressor phi with its noise bias removed, both smoothed
  alike, and whether xi is observable;
* `block_kf`: a two-state Kalman filter [T, xi] on the integrals of f3 and phi,
  updated once per block;
* `step_detector`: surface changes (a step test on the block ratio and a CUSUM)
  restart the filter; while a test is half way to an alarm, nothing is valid.

The published band's variance is the posterior variance of xi, plus the effect of
the slow error of the reduced-order speed estimate (its current variance, passed in
by the estimator, through d xi / d v = xi (1 / (sigma0 f3) - 1 / vr): the slip is
read against that estimate) and a relative floor for model error. The same
slow-error term weighs the filter's measurement noise, so low-slip data, whose xi
is most sensitive to it, count for less. Three terms that the filter averages away
but which act as biases are added to the band only: the regressor's relative error
from the slip and z noise (the regressor is nonlinear in them), the relative lag of
a fast slip change, and the bias of a Stribeck velocity anywhere in the configured
range instead of the model's.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import _num
from . import block_kf, pointwise, regressor, step_detector
from .block_kf import BlockKfState
from .config import (
    SURFACE_BOUNDS,
    Z90,
    Recovery,
    RecoveryConfig,
    SurfaceClass,
    classify_surface,
    default_recovery_config,
)
from .context import NOISE_ESTIMATE_TIME_S, XI_MAX, RecoveryContext
from .pointwise import PointwiseState
from .regressor import ObserverSignals, RegressorState
from .step_detector import StepDetectorState

__all__ = [
    "NOISE_ESTIMATE_TIME_S",
    "SURFACE_BOUNDS",
    "Z90",
    "Estimate",
    "ObserverSignals",
    "Recovery",
    "RecoveryConfig",
    "RecoveryContext",
    "RecoveryState",
    "SurfaceClass",
    "classify_surface",
    "default_recovery_config",
    "initial_recovery_state",
    "step",
]


BOUND_MARGIN = 1e-3
"""An estimate within this fraction of either end of xi's range counts as pinned there."""


class RecoveryState(NamedTuple):
    """State of the recovery between steps: each part's own."""

    regressor: RegressorState
    kf: BlockKfState
    detector: StepDetectorState
    pointwise: PointwiseState

    @property
    def changes(self) -> _num.FloatOrArray:
        """Surface changes detected so far."""
        return self.detector.changes


class Estimate(NamedTuple):
    """Per-step output of the recovery (floats, or arrays (N,) for a batch).

    Attributes
    ----------
    xi : adhesion coefficient estimate [-]
    xi_lo, xi_hi : 90% band [-]
    mu : friction coefficient h(vr)/xi [-]
    f3 : smoothed unknown-input estimate [m/s]
    observable : whether |vr| and z make xi identifiable at this step
    valid : whether the estimate is published as valid
    rel_std : relative standard deviation of xi [-]
    """

    xi: _num.FloatOrArray
    xi_lo: _num.FloatOrArray
    xi_hi: _num.FloatOrArray
    mu: _num.FloatOrArray
    f3: _num.FloatOrArray
    observable: bool | np.ndarray
    valid: bool | np.ndarray
    rel_std: _num.FloatOrArray


def initial_recovery_state(
    cfg: RecoveryConfig, s_meas: _num.FloatOrArray, ctx: RecoveryContext
) -> RecoveryState:
    """Recovery state at start-up.

    Parameters
    ----------
    cfg : RecoveryConfig
        Recovery tuning.
    s_meas : float or ndarray
        First measured sliding output [m/s] (starts the noise estimator).
    ctx : RecoveryContext
        Design constants.
    """
    zero = 0.0 * s_meas
    return RecoveryState(
        regressor=regressor.initial_state(s_meas, ctx),
        kf=block_kf.initial_state(zero, cfg, ctx),
        detector=step_detector.initial_state(zero),
        pointwise=pointwise.initial_state(zero, cfg),
    )


def step(
    st: RecoveryState, sig: ObserverSignals, cfg: RecoveryConfig, ctx: RecoveryContext
) -> tuple[RecoveryState, Estimate]:
    """Advance the recovery by one observer step.

    Parameters
    ----------
    st : RecoveryState
        State before the step.
    sig : ObserverSignals
        The observer's injection, slip, bristle state and sliding output at this step.
    cfg : RecoveryConfig
        Recovery tuning.
    ctx : RecoveryContext
        Design constants.
    """
    reg = regressor.step(st.regressor, sig, cfg, ctx)
    settled = sig.settled
    if cfg.kind is Recovery.POINTWISE:
        use = reg.observable & settled
        pw = pointwise.step(st.pointwise, reg.f3_pub, reg.phi, use, ctx.period_s)
        pw = pw._replace(xi=block_kf.clip_xi(pw.xi, ctx))
        new = st._replace(regressor=reg.state, pointwise=pw)
        est = _publish(pw.xi, pw.xi_var, new.detector, reg, settled, cfg, ctx, 0.0 * pw.xi_var)
        return new, est
    kf = block_kf.accumulate(st.kf, reg.f3_now, reg.phi, reg.observable, ctx.period_s)
    rel_reg2 = regressor.regressor_relative_var(reg.state, reg.vr_abs, cfg, ctx)
    # The correction leaves a random walk from the smoothed part of the noise of s.
    g0, g1 = ctx.self_gain
    a11 = g0 + g1 * sig.wheel_abs_radps
    a_c = ctx.correction_gain
    rw_var = (a11 / ctx.e1) ** 2 * reg.state.s_noise_var * (a_c / (2.0 - a_c)) * ctx.period_s
    # Sensitivity of xi to the slow slip error: d xi / d v = xi (1 / (sigma0 f3) - 1 / vr),
    # with f3 from the model (xi_hat phi) rather than the noisy injection. Low-slip data
    # are the most sensitive: the filter weighs them down by this error too.
    p = ctx.params
    f3_model = _num.absolute(kf.xi * reg.phi)
    sens = 1.0 / _num.maximum(p.lugre_stiffness_per_m * f3_model, 1e-9) - 1.0 / _num.maximum(
        reg.vr_abs, cfg.min_slip_mps
    )
    slow_sd = ctx.vr_slow_sigma_mps if sig.slow_sigma_mps is None else sig.slow_sigma_mps
    slow_rel = sens * slow_sd
    det = st.detector
    if kf.blk_n >= ctx.block_steps:
        upd = block_kf.update(kf, settled, rel_reg2, slow_rel * slow_rel, rw_var, cfg, ctx)
        det, alarm = step_detector.update(det, upd, kf.xi, cfg)
        kf = block_kf.finish(kf, upd, alarm.alarm, alarm.start_at, alarm.ratio, cfg, ctx)
    # Errors that averaging over blocks does not remove widen the published band: the slow
    # speed error (correlated over seconds, on a plateau it acts as a bias), the
    # regressor's own relative error (its products and the Stribeck level are nonlinear in
    # the noisy slip, so part of it is a bias), the lag of a fast slip change, and the bias
    # of a Stribeck velocity other than the model's.
    lag2 = regressor.lag_relative_var(reg.state, reg.vr_abs, cfg, ctx)
    tyre2 = regressor.stribeck_relative_var(reg.vr_abs, reg.h_vr, cfg, ctx)
    extra = slow_rel * slow_rel + rel_reg2 + lag2 + tyre2
    new = RecoveryState(regressor=reg.state, kf=kf, detector=det, pointwise=st.pointwise)
    return new, _publish(kf.xi, kf.p_xx, det, reg, settled, cfg, ctx, extra)


def _publish(
    xi: _num.FloatOrArray,
    xi_var: _num.FloatOrArray,
    det: StepDetectorState,
    reg: regressor.Regression,
    settled: bool | np.ndarray,
    cfg: RecoveryConfig,
    ctx: RecoveryContext,
    extra_rel_var: _num.FloatOrArray,
) -> Estimate:
    """The estimate with its band and flags, from xi and its posterior variance.

    The band is clipped to xi's physical range, and an estimate pinned at either end of it
    (the data beyond what the model explains) is not valid.
    """
    xi_safe = _num.maximum(_num.absolute(xi), 1e-6)
    var = xi_var + (cfg.xi_relative_floor**2 + extra_rel_var) * xi * xi
    std = _num.sqrt(_num.maximum(var, 0.0))
    rel = std / xi_safe
    lo = _num.minimum(_num.maximum(xi - Z90 * std, ctx.xi_min), xi)
    hi = _num.maximum(_num.minimum(xi + Z90 * std, XI_MAX), xi)
    observable = reg.observable
    inside = (xi > ctx.xi_min * (1.0 + BOUND_MARGIN)) & (xi < XI_MAX * (1.0 - BOUND_MARGIN))
    valid = (
        observable
        & settled
        & (rel <= cfg.valid_relative_std)
        & inside
        & _num.logical_not(step_detector.suspect(det, cfg))
    )
    return Estimate(
        xi=xi,
        xi_lo=lo,
        xi_hi=hi,
        mu=reg.h_vr / xi_safe,
        f3=reg.f3_pub,
        observable=observable,
        valid=valid,
        rel_std=rel,
    )
