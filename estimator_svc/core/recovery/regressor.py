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
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import _num
from ..model import stribeck
from .config import Z90, RecoveryConfig
from .context import RecoveryContext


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


class RegressorState(NamedTuple):
    """State of the smoothers and the noise moments (floats, or arrays (N,) for a batch)."""

    nu_f: _num.FloatOrArray
    """Injection, first-order smoothed [m/s^2]."""
    nu_cf: _num.FloatOrArray
    """Corrected injection, smoothed like the regressor [m/s^2]."""
    vr_f: _num.FloatOrArray
    vr_ff: _num.FloatOrArray
    """Slip speed, once and twice smoothed [m/s]."""
    z_f: _num.FloatOrArray
    z_ff: _num.FloatOrArray
    """Bristle state, once and twice smoothed [m]."""
    phi_f: _num.FloatOrArray
    """Smoothed regressor [m/s]."""
    phi_prev: _num.FloatOrArray
    """Regressor at the previous step's end (for the step's trapezoid mean) [m/s]."""
    var_vr: _num.FloatOrArray
    var_z: _num.FloatOrArray
    cov_vz: _num.FloatOrArray
    """Running moments of the high-passed slip and bristle state."""
    s_f: _num.FloatOrArray
    s_ff: _num.FloatOrArray
    s_fff: _num.FloatOrArray
    """The triple smoother of the sliding coordinate [m/s]."""
    s_prev1: _num.FloatOrArray
    s_prev2: _num.FloatOrArray
    """The two previous new samples of the sliding output [m/s]."""
    s_noise_var: _num.FloatOrArray
    """White-noise variance of the sliding output [m^2/s^2]."""
    primed: _num.FloatOrArray
    """1 once the smoothers have started, else 0."""


def initial_state(s_meas: _num.FloatOrArray, ctx: RecoveryContext) -> RegressorState:
    """Smoothers at rest, the noise estimate at its design value."""
    zero = 0.0 * s_meas
    s0 = s_meas + zero
    return RegressorState(
        nu_f=zero,
        nu_cf=zero,
        vr_f=zero,
        vr_ff=zero,
        z_f=zero,
        z_ff=zero,
        phi_f=zero,
        phi_prev=zero,
        var_vr=zero,
        var_z=zero,
        cov_vz=zero,
        s_f=s0,
        s_ff=s0,
        s_fff=s0,
        s_prev1=s0,
        s_prev2=s0,
        s_noise_var=zero + ctx.sliding_sigma_mps**2,
        primed=zero,
    )


class Regression(NamedTuple):
    """One step's regression inputs, with the updated state."""

    state: RegressorState
    f3_now: _num.FloatOrArray
    """f3 from the corrected, smoothed injection [m/s] (what the filter integrates)."""
    f3_pub: _num.FloatOrArray
    """f3 from the smoothed injection [m/s] (what is published)."""
    phi: _num.FloatOrArray
    """The smoothed regressor [m/s]."""
    h_vr: _num.FloatOrArray
    """Stribeck level at the smoothed slip [-]."""
    vr_abs: _num.FloatOrArray
    """|smoothed slip| [m/s]."""
    observable: bool | np.ndarray


def step(
    st: RegressorState, sig: ObserverSignals, cfg: RecoveryConfig, ctx: RecoveryContext
) -> Regression:
    """Advance the smoothers and form the step's regressor."""
    p = ctx.params
    h = ctx.period_s
    a = ctx.smooth_gain
    vr, z = sig.vr, sig.z
    first = (st.primed <= 0.0) | _num.logical_not(sig.settled)
    if first is True or first is False:
        # One trace: branch once instead of selecting element by element.
        if first:
            vr0, vr00, z0, z00 = vr, vr, z, z
        else:
            vr0, vr00, z0, z00 = st.vr_f, st.vr_ff, st.z_f, st.z_ff
    else:
        vr0, vr00 = _num.where(first, vr, st.vr_f), _num.where(first, vr, st.vr_ff)
        z0, z00 = _num.where(first, z, st.z_f), _num.where(first, z, st.z_ff)
    vr_f = vr0 + a * (vr - vr0)
    vr_ff = vr00 + a * (vr_f - vr00)
    z_f = z0 + a * (z - z0)
    z_ff = z00 + a * (z_f - z00)
    a_c = ctx.correction_gain
    s_f = st.s_f + a_c * (sig.s_hat - st.s_f)
    s_ff = st.s_ff + a_c * (s_f - st.s_ff)
    s_fff = st.s_fff + a_c * (s_ff - st.s_fff)
    s_smooth = 3.0 * s_f - 3.0 * s_ff + s_fff
    nu_f = st.nu_f + (h / (cfg.smoothing_s + h)) * (sig.nu - st.nu_f)

    # White-noise variance from second differences: var(s_k - 2 s_k-1 + s_k-2) = 6 var(n).
    fresh = sig.fresh
    d2 = sig.s_meas - 2.0 * st.s_prev1 + st.s_prev2
    b = ctx.noise_gain
    s_noise_var = _num.where(
        fresh, st.s_noise_var + b * (d2 * d2 / 6.0 - st.s_noise_var), st.s_noise_var
    )
    s_prev1 = _num.where(fresh, sig.s_meas, st.s_prev1)
    s_prev2 = _num.where(fresh, st.s_prev1, st.s_prev2)
    # Noise that vr_hat and z_hat share (both follow s in the sliding mode), measured as
    # running moments of their high-passed parts x - (2 F - F^2)(x), which carry no ramp;
    # `_hp_gain` restores white noise's variance from the residual's.
    hp_gain = ctx.hp_gain
    dvr = vr - (2.0 * vr_f - vr_ff)
    dzz = z - (2.0 * z_f - z_ff)
    var_vr = st.var_vr + b * (dvr * dvr * hp_gain - st.var_vr)
    var_z = st.var_z + b * (dzz * dzz * hp_gain - st.var_z)
    cov_vz = st.cov_vz + b * (dvr * dzz * hp_gain - st.cov_vz)
    # The regressor per step, linear in the noisy vr and z: the sign and the Stribeck
    # level come from the smoothed slip, and E[vr z] = vr0 z0 + cov(vr, z) is corrected
    # with the measured covariance. It is then smoothed like the injection, so that
    # F(xi phi) = xi F(phi) holds on any slip profile.
    vr_abs = _num.absolute(vr_f)
    sgn = _num.sign(vr_f)
    h_vr = stribeck(vr_f, p)
    phi_end = sgn * (vr * z - cov_vz) / h_vr
    # The injection over a step is its mean over the step: pair it with the regressor's
    # mean over the step (trapezoid), not its value at the step's end.
    phi_raw = 0.5 * (phi_end + _num.where(first, phi_end, st.phi_prev))
    phi0 = _num.where(first, phi_raw, st.phi_f)
    phi = phi0 + a * (phi_raw - phi0)
    # While the slip changes faster than the smoothing follows (the smoothed value and its
    # lag-free estimate 2 F - F(F) disagree), the regressor is not trusted. The difference
    # also carries noise (about a / 2 of the slip noise's variance): allow three deviations.
    lag_noise = 3.0 * _num.sqrt(var_vr * a * 0.5)
    steady = _num.absolute(vr_f - vr_ff) <= cfg.max_lag_fraction * vr_abs + lag_noise
    observable = (vr_abs >= cfg.min_slip_mps) & (_num.absolute(z_f) >= cfg.min_bristle_m) & steady
    g0, g1 = ctx.self_gain
    # The injection, corrected for the model's self-feedback on the noise of s, smoothed
    # like the regressor so that both carry the same lag.
    nu_c = sig.nu + (g0 + g1 * sig.wheel_abs_radps) * (sig.s_hat - s_smooth)
    nu_cf0 = _num.where(first, nu_c, st.nu_cf)
    nu_cf = nu_cf0 + a * (nu_c - nu_cf0)
    new = RegressorState(
        nu_f=nu_f,
        nu_cf=nu_cf,
        vr_f=vr_f,
        vr_ff=vr_ff,
        z_f=z_f,
        z_ff=z_ff,
        phi_f=phi,
        phi_prev=phi_end,
        var_vr=var_vr,
        var_z=var_z,
        cov_vz=cov_vz,
        s_f=s_f,
        s_ff=s_ff,
        s_fff=s_fff,
        s_prev1=s_prev1,
        s_prev2=s_prev2,
        s_noise_var=s_noise_var,
        primed=0.0 * st.primed + 1.0,
    )
    return Regression(
        state=new,
        f3_now=nu_cf / ctx.e1,
        f3_pub=nu_f / ctx.e1,
        phi=phi,
        h_vr=h_vr,
        vr_abs=vr_abs,
        observable=observable,
    )


def regressor_relative_var(
    st: RegressorState, vr_abs: _num.FloatOrArray, cfg: RecoveryConfig, ctx: RecoveryContext
) -> _num.FloatOrArray:
    """Squared relative error of the smoothed regressor, from the measured noise of vr and z."""
    smooth_factor = ctx.smooth_gain / (2.0 - ctx.smooth_gain)
    return st.var_vr * smooth_factor / _num.maximum(vr_abs, cfg.min_slip_mps) ** 2 + (
        st.var_z * smooth_factor / _num.maximum(_num.absolute(st.z_f), cfg.min_bristle_m) ** 2
    )


def lag_relative_var(
    st: RegressorState, vr_abs: _num.FloatOrArray, cfg: RecoveryConfig, ctx: RecoveryContext
) -> _num.FloatOrArray:
    """Squared relative lag of a fast slip change: the gap between the once- and the twice-
    smoothed slip, less the share of it that is noise, relative to the slip."""
    a = ctx.smooth_gain
    return (
        _num.maximum((st.vr_f - st.vr_ff) ** 2 - st.var_vr * a * 0.5, 0.0)
        / _num.maximum(vr_abs, cfg.min_slip_mps) ** 2
    )


def stribeck_relative_var(
    vr_abs: _num.FloatOrArray, h_vr: _num.FloatOrArray, cfg: RecoveryConfig, ctx: RecoveryContext
) -> _num.FloatOrArray:
    """Squared relative bias of xi, as a 90% band's share, from a Stribeck velocity anywhere in
    ``cfg.stribeck_range_mps`` instead of the model's.

    xi is read through f3 = xi |vr| z / h(vr): a tyre whose h differs from the model's at this
    slip biases xi by the ratio of the two. h falls monotonically as the Stribeck velocity
    falls, so the range's two ends bound the bias.
    """
    p = ctx.params
    lo, hi = cfg.stribeck_range_mps
    drop = p.static_friction - p.coulomb_friction
    h_lo = p.coulomb_friction + drop * _num.exp(-_num.sqrt(vr_abs / lo))
    h_hi = p.coulomb_friction + drop * _num.exp(-_num.sqrt(vr_abs / hi))
    bias = _num.maximum(h_vr - h_lo, h_hi - h_vr) / _num.minimum(h_lo, h_vr)
    return (bias / Z90) ** 2
