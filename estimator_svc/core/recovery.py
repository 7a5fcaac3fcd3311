"""Recovery of the adhesion coefficient xi from the observer's injection (30)-(31).

In the sliding mode the injection equals the equivalent value, nu = E1 f3
(30), and with f3 = xi |vr| z / h(vr) the paper recovers (31)::

    xi_hat = f3_hat h(vr_hat) / (|vr_hat| z_hat)

pointwise. That division is singular at vr -> 0 or z -> 0 (Remark 5) and, with
noisy measurements, divides one noisy quantity by another. Two recoveries are
offered:

``POINTWISE``: (31) on the (filtered) injection, held while not observable;
the paper's method, used by the SMO + Butterworth baseline.

``INTEGRAL_KF``: xi as a parameter of a linear regression solved by a
two-state Kalman filter over blocks of ``block_steps`` observer steps.

* The injection acts like a differentiator of the sliding output's noise, so
  its time integral I(t) = int f3_hat dt carries white noise instead of
  differentiated noise. With Psi(t) = int phi dt, phi = |vr| z / h(vr):
  ``I = T + noise``, ``T_j = T_{j-1} + xi (Psi_j - Psi_{j-1})``: state [T, xi].
* In the sliding mode the estimate follows the measured sliding output s,
  so the model's own feedback on s (A_bar_11 s in the coordinates of (11))
  carries s's noise, and its integral would add a random walk to I. The
  integral is therefore taken as ``I = int (nu + A_bar_11 (s_hat - s_smooth)) / E1 dt``:
  the model term evaluated on the smoothed s, which leaves white noise only.
  s_smooth is a triple exponential smoother (3 F - 3 F^2 + F^3 for a
  first-order filter F), which has no lag on a quadratic trend, so a wheel
  whose deceleration changes adds little bias.
* In the sliding mode the estimated slip and z follow the measured sliding
  output s and carry its noise n: vr ~ a n, z ~ b n. The regressor is formed
  per step linear in vr and z (sign and Stribeck level from the smoothed
  slip), its bias cov(vr, z) removed with a running estimate of the
  covariance of their high-passed parts, and then smoothed (first order, time constant set
  by the declared noise) by the same filter as the injection, so that
  F(xi phi) = xi F(phi) holds on any slip profile.
* The band's variance is the posterior variance of xi, plus the effect of
  the slow error of the reduced-order speed estimate (its current variance,
  passed in by the estimator, through d xi / d v = xi (1 / (sigma0 f3) - 1 / vr):
  the slip is read against that estimate) and a relative floor for model
  error. The same slow-error term weighs the filter's process noise, so
  low-slip data, whose xi is most sensitive to it, count for less. Two
  terms that the filter averages away but which act as biases are added
  to the band only: the regressor's relative error from the slip and z
  noise (the regressor is nonlinear in them), and the relative lag of a
  fast slip change (the once- minus the twice-smoothed slip, its noise share
  removed). Without them, right after a brake release under 5% noise (where
  the smoothing is 0.1 s) the published relative standard deviation was
  6-9% against errors of 8-15%; on noise-free data with the same design the
  lag alone biased xi by 6-15%.
* Surface changes restart the filter (T at the measurement, the xi covariance
  re-opened; after a step seen on a block whose ratio is precise and plausible, xi
  at that ratio). A step detector compares a 2-block mean of the block ratio
  dI / dPsi with a 10-block mean in units of its measured scatter (a slow bias
  moves both alike); a two-sided CUSUM on the normalised innovations catches
  slower changes. While either is half way to an alarm the estimate is not
  published as valid.
* When |vr| or z is too small (not observable), the filter still tracks T
  but its gain on xi is zero: xi is held, and its variance grows at
  `xi_unobserved_walk_per_sqrt_s` because the road may change unseen.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from . import _num
from .model import stribeck
from .params import QuarterVehicleParams

Z90 = 1.6448536269514722
"""Two-sided 90% quantile of the standard normal: the band is xi +/- Z90 std."""


class Recovery(enum.Enum):
    """How xi is recovered from the injection."""

    POINTWISE = "pointwise"
    INTEGRAL_KF = "integral-kf"


class SurfaceClass(enum.IntEnum):
    """Road surface classes published with the estimate (values are the DBC codes)."""

    UNKNOWN = 0
    DRY = 1
    WET = 2
    SNOW = 3
    ICE = 4


# Class boundaries are the geometric means of neighbouring reference xi values
# (dry 1, wet 2.5, snow 4, ice 8).
SURFACE_BOUNDS = (
    (math.sqrt(1.0 * 2.5), SurfaceClass.DRY),
    (math.sqrt(2.5 * 4.0), SurfaceClass.WET),
    (math.sqrt(4.0 * 8.0), SurfaceClass.SNOW),
)


def classify_surface(xi: float, valid: bool) -> SurfaceClass:
    """Surface class of a published estimate (UNKNOWN unless valid)."""
    if not valid or not math.isfinite(xi):
        return SurfaceClass.UNKNOWN
    for bound, cls in SURFACE_BOUNDS:
        if xi < bound:
            return cls
    return SurfaceClass.ICE


@dataclass(frozen=True)
class RecoveryConfig:
    """Tuning of the xi recovery; every threshold carries its unit.

    Parameters
    ----------
    kind : Recovery
        Pointwise (31) or the integral Kalman filter.
    smoothing_s : float
        Time constant of the first-order smoothing of nu, vr and z [s].
    block_s : float
        Time between Kalman updates [s] (rounded to whole observer steps, at least one).
    min_slip_mps : float
        |vr| below which xi is not observable [m/s].
    min_bristle_m : float
        |z| below which xi is not observable [m].
    xi_prior : float
        Prior mean of xi [-].
    xi_prior_std : float
        Prior standard deviation of xi [-].
    xi_random_walk_per_sqrt_s : float
        Random-walk intensity of xi while observable [1/sqrt(s)].
    xi_unobserved_walk_per_sqrt_s : float
        Random-walk intensity of xi while not observable (the road may change
        unseen) [1/sqrt(s)].
    max_lag_fraction : float
        Largest difference between the smoothed slip and its lag-free estimate,
        as a fraction of the slip, for xi to count as observable [-].
    f3_relative_noise : float
        Relative error of one block's f3 increment beyond the measurement noise [-].
    xi_relative_floor : float
        Relative standard deviation added to the published band for model error [-].
    valid_relative_std : float
        Largest relative standard deviation of a published (valid) estimate [-].
    cusum_drift : float
        CUSUM reference value k, in standard deviations of the innovation.
    cusum_threshold : float
        CUSUM alarm threshold H, in standard deviations.
    xi_jump_std : float
        Standard deviation added to xi when a surface change is detected [-].
    min_noise_fraction : float
        Floor of the adaptive measurement noise as a fraction of its design value [-].
    """

    kind: Recovery
    smoothing_s: float
    block_s: float
    min_slip_mps: float
    min_bristle_m: float
    xi_prior: float
    xi_prior_std: float
    xi_random_walk_per_sqrt_s: float
    xi_unobserved_walk_per_sqrt_s: float
    max_lag_fraction: float
    f3_relative_noise: float
    xi_relative_floor: float
    valid_relative_std: float
    cusum_drift: float
    cusum_threshold: float
    xi_jump_std: float
    min_noise_fraction: float

    def __post_init__(self) -> None:
        positive = (
            "smoothing_s",
            "min_slip_mps",
            "min_bristle_m",
            "xi_prior",
            "xi_prior_std",
            "valid_relative_std",
            "cusum_threshold",
            "xi_jump_std",
            "min_noise_fraction",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"recovery {name} must be finite and > 0, got {value!r}")
        for name in (
            "xi_random_walk_per_sqrt_s",
            "xi_unobserved_walk_per_sqrt_s",
            "max_lag_fraction",
            "f3_relative_noise",
            "xi_relative_floor",
            "cusum_drift",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"recovery {name} must be finite and >= 0, got {value!r}")
        if not (math.isfinite(self.block_s) and self.block_s > 0.0):
            raise ValueError(f"recovery block_s must be finite and > 0, got {self.block_s!r}")


def default_recovery_config(kind: Recovery = Recovery.INTEGRAL_KF) -> RecoveryConfig:
    """Defaults used by the service and the benchmark."""
    return RecoveryConfig(
        kind=kind,
        smoothing_s=0.01,
        block_s=0.01,
        min_slip_mps=0.03,
        min_bristle_m=5e-5,
        xi_prior=2.5,
        xi_prior_std=2.0,
        xi_random_walk_per_sqrt_s=0.02,
        xi_unobserved_walk_per_sqrt_s=0.5,
        max_lag_fraction=0.25,
        f3_relative_noise=0.02,
        # Model error: a Stribeck velocity of 6.57 instead of 12.5 m/s biases xi by 1.4-2%.
        xi_relative_floor=0.02,
        valid_relative_std=0.1,
        cusum_drift=1.0,
        cusum_threshold=12.0,
        xi_jump_std=2.0,
        min_noise_fraction=0.05,
    )


class RecoveryState(NamedTuple):
    """State of the recovery between steps (floats, or arrays (N,) for a batch)."""

    nu_f: _num.FloatOrArray
    nu_cf: _num.FloatOrArray
    vr_f: _num.FloatOrArray
    vr_ff: _num.FloatOrArray
    z_f: _num.FloatOrArray
    z_ff: _num.FloatOrArray
    phi_f: _num.FloatOrArray
    phi_prev: _num.FloatOrArray
    var_vr: _num.FloatOrArray
    var_z: _num.FloatOrArray
    cov_vz: _num.FloatOrArray
    s_f: _num.FloatOrArray
    s_ff: _num.FloatOrArray
    s_fff: _num.FloatOrArray
    s_prev1: _num.FloatOrArray
    s_prev2: _num.FloatOrArray
    s_noise_var: _num.FloatOrArray
    cum_i: _num.FloatOrArray
    cum_psi: _num.FloatOrArray
    blk_i: _num.FloatOrArray
    blk_psi: _num.FloatOrArray
    blk_obs: _num.FloatOrArray
    blk_n: int
    psi_prev: _num.FloatOrArray
    started: _num.FloatOrArray
    t_est: _num.FloatOrArray
    xi: _num.FloatOrArray
    p_tt: _num.FloatOrArray
    p_tx: _num.FloatOrArray
    p_xx: _num.FloatOrArray
    r_meas: _num.FloatOrArray
    cusum_pos: _num.FloatOrArray
    cusum_neg: _num.FloatOrArray
    changes: _num.FloatOrArray
    primed: _num.FloatOrArray
    r_fast: _num.FloatOrArray
    r_slow: _num.FloatOrArray
    r_var: _num.FloatOrArray
    r_count: _num.FloatOrArray
    jump_run: _num.FloatOrArray
    ratio_wide_prev: _num.FloatOrArray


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
    r_design = ctx.r_design
    s0 = s_meas + zero
    return RecoveryState(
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
        cum_i=zero,
        cum_psi=zero,
        blk_i=zero,
        blk_psi=zero,
        blk_obs=zero,
        blk_n=0,
        psi_prev=zero,
        started=zero,
        t_est=zero,
        xi=zero + cfg.xi_prior,
        p_tt=zero + 1.0,
        p_tx=zero,
        p_xx=zero + cfg.xi_prior_std**2,
        r_meas=zero + r_design,
        cusum_pos=zero,
        cusum_neg=zero,
        changes=zero,
        primed=zero,
        r_fast=zero,
        r_slow=zero,
        r_var=zero,
        r_count=zero,
        jump_run=zero,
        ratio_wide_prev=zero,
    )


@dataclass(frozen=True)
class RecoveryContext:
    """Constants the recovery takes from the observer design (see `estimator.build_estimator`)."""

    params: QuarterVehicleParams
    period_s: float
    e1: float
    smoothing_s: float
    """Effective smoothing time constant of vr and z [s]."""
    dvr_ds: float
    """a: how a sliding-output error moves vr_hat in the sliding mode [-]."""
    dz_ds: float
    """b: how a sliding-output error moves z_hat in the sliding mode [s]."""
    sliding_sigma_mps: float
    """Declared noise of the sliding output [m/s]."""
    vr_slow_sigma_mps: float
    """Steady standard deviation of the slow (reduced-order) part of the slip error [m/s]."""
    vr_slow_time_s: float
    """Correlation time of that error [s]."""
    self_gain: tuple[float, float]
    """(g0, g1): A_bar_11(w) = g0 + g1 |w| [1/s]."""
    correction_smoothing_s: float
    """Time constant of the smoother of s in the integral's correction term [s]."""
    r_design: float
    """Design variance of one block mean of the integrated injection [m^2]."""
    block_steps: int
    """Observer steps per Kalman update."""
    smooth_gain: float = field(init=False)
    """Gain per step of the first-order smoothing of vr, z and the regressor [-]."""
    correction_gain: float = field(init=False)
    """Gain per step of the smoother of s in the correction term [-]."""
    noise_gain: float = field(init=False)
    """Gain per step of the running noise moments [-]."""
    hp_gain: float = field(init=False)
    """`_hp_gain` of ``smooth_gain``: white noise's variance per unit of its high-passed part."""

    def __post_init__(self) -> None:
        # Constants of every step, computed once (the single-corner step is timed in us).
        h = self.period_s
        a = h / (self.smoothing_s + h)
        object.__setattr__(self, "smooth_gain", a)
        object.__setattr__(self, "correction_gain", h / (self.correction_smoothing_s + h))
        object.__setattr__(self, "noise_gain", h / (NOISE_ESTIMATE_TIME_S + h))
        object.__setattr__(self, "hp_gain", _hp_gain(a))


def _hp_gain(a: float) -> float:
    """1 / var(x - (2 F - F^2) x) for unit white noise x and F a first-order filter of gain a.

    The residual's impulse response is delta - (2 F - F^2); its energy is computed from
    the filters' geometric series: F has energy a^2 / (1 - r^2) with r = 1 - a.
    """
    r = 1.0 - a
    f1 = a * a / (1.0 - r * r)  # sum f_k^2
    # F^2 has impulse response a^2 (k + 1) r^k; its energy and cross terms in closed form.
    f2 = a**4 * (1.0 + r * r) / (1.0 - r * r) ** 3
    c01 = a  # <delta, F> = f_0 = a
    c02 = a * a  # <delta, F^2> = a^2
    c12 = a**3 / (1.0 - r * r) ** 2  # <F, F^2> = sum a r^k a^2 (k + 1) r^k
    energy = 1.0 - 4.0 * c01 + 2.0 * c02 + 4.0 * f1 - 4.0 * c12 + f2
    return 1.0 / energy


NOISE_ESTIMATE_TIME_S = 0.5
"""Time constant of the online wheel-speed noise variance estimate [s]."""

R_ADAPT_TIME_S = 1.0
"""Time constant of the adaptive measurement-noise estimate [s]."""

INNOVATION_GATE = 3.0
"""Normalised innovations above this do not adapt the noise estimate [std]."""


def step(
    st: RecoveryState,
    nu: _num.FloatOrArray,
    vr: _num.FloatOrArray,
    z: _num.FloatOrArray,
    s_meas: _num.FloatOrArray,
    s_hat: _num.FloatOrArray,
    wheel_abs_radps: _num.FloatOrArray,
    fresh: bool | np.ndarray,
    settled: bool | np.ndarray,
    cfg: RecoveryConfig,
    ctx: RecoveryContext,
    vr_slow_sigma_mps: _num.FloatOrArray | None = None,
) -> tuple[RecoveryState, Estimate]:
    """Advance the recovery by one observer step.

    Parameters
    ----------
    st : RecoveryState
        State before the step.
    nu : float or ndarray
        Injection applied over the step (filtered, for the SMO baseline) [m/s^2].
    vr, z : float or ndarray
        Slip speed [m/s] and bristle state [m] of the observer at the step's end.
    s_meas : float or ndarray
        Measured sliding output [m/s] (for the noise estimate).
    s_hat : float or ndarray
        The observer's sliding coordinate c x_hat [m/s].
    wheel_abs_radps : float or ndarray
        |w| at the step [rad/s] (A_bar_11 depends on it).
    fresh : bool or ndarray
        Whether s_meas is a new sample (the noise estimate uses new samples only).
    settled : bool or ndarray
        Whether the observer is in its sliding mode and converged.
    cfg : RecoveryConfig
        Recovery tuning.
    ctx : RecoveryContext
        Design constants.
    vr_slow_sigma_mps : float or ndarray, optional
        Current standard deviation of the slow slip error [m/s] (large while the
        reduced-order observer converges); the design's steady value if omitted.
    """
    p = ctx.params
    h = ctx.period_s
    a = ctx.smooth_gain
    # The smoothers start at the first sample of a settled observer (and follow the
    # estimate without memory until then), so they carry no start-up transient.
    first = (st.primed <= 0.0) | _num.logical_not(settled)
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
    s_f = st.s_f + a_c * (s_hat - st.s_f)
    s_ff = st.s_ff + a_c * (s_f - st.s_ff)
    s_fff = st.s_fff + a_c * (s_ff - st.s_fff)
    s_smooth = 3.0 * s_f - 3.0 * s_ff + s_fff
    nu_f = st.nu_f + (h / (cfg.smoothing_s + h)) * (nu - st.nu_f)

    # White-noise variance from second differences: var(s_k - 2 s_k-1 + s_k-2) = 6 var(n).
    d2 = s_meas - 2.0 * st.s_prev1 + st.s_prev2
    b = ctx.noise_gain
    s_noise_var = _num.where(
        fresh, st.s_noise_var + b * (d2 * d2 / 6.0 - st.s_noise_var), st.s_noise_var
    )
    s_prev1 = _num.where(fresh, s_meas, st.s_prev1)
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
    smooth_factor = a / (2.0 - a)
    # While the slip changes faster than the smoothing follows (the smoothed value and its
    # lag-free estimate 2 F - F(F) disagree), the regressor is not trusted. The difference
    # also carries noise (about a / 2 of the slip noise's variance): allow three deviations.
    lag_noise = 3.0 * _num.sqrt(var_vr * a * 0.5)
    steady = _num.absolute(vr_f - vr_ff) <= cfg.max_lag_fraction * vr_abs + lag_noise
    observable = (vr_abs >= cfg.min_slip_mps) & (_num.absolute(z_f) >= cfg.min_bristle_m) & steady
    g0, g1 = ctx.self_gain
    # The injection, corrected for the model's self-feedback on the noise of s, smoothed
    # like the regressor so that both carry the same lag.
    nu_c = nu + (g0 + g1 * wheel_abs_radps) * (s_hat - s_smooth)
    nu_cf0 = _num.where(first, nu_c, st.nu_cf)
    nu_cf = nu_cf0 + a * (nu_c - nu_cf0)
    f3_now = nu_cf / ctx.e1

    if cfg.kind is Recovery.POINTWISE:
        return _pointwise(
            st,
            nu_f,
            vr_f,
            vr_ff,
            z_f,
            s_noise_var,
            s_prev1,
            s_prev2,
            nu_f / ctx.e1,
            phi,
            phi_end,
            h_vr,
            observable,
            settled,
            cfg,
            h,
        )

    cum_i = st.cum_i + h * f3_now
    cum_psi = st.cum_psi + h * phi
    blk_i = st.blk_i + cum_i
    blk_psi = st.blk_psi + cum_psi
    blk_obs = st.blk_obs + _num.where(observable, 1.0, 0.0)
    blk_n = st.blk_n + 1
    new = RecoveryState(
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
        cum_i=cum_i,
        cum_psi=cum_psi,
        blk_i=blk_i,
        blk_psi=blk_psi,
        blk_obs=blk_obs,
        blk_n=blk_n,
        psi_prev=st.psi_prev,
        started=st.started,
        t_est=st.t_est,
        xi=st.xi,
        p_tt=st.p_tt,
        p_tx=st.p_tx,
        p_xx=st.p_xx,
        r_meas=st.r_meas,
        cusum_pos=st.cusum_pos,
        cusum_neg=st.cusum_neg,
        changes=st.changes,
        r_fast=st.r_fast,
        r_slow=st.r_slow,
        r_var=st.r_var,
        r_count=st.r_count,
        jump_run=st.jump_run,
        ratio_wide_prev=st.ratio_wide_prev,
        primed=0.0 * st.primed + 1.0,
    )
    # Relative error of the smoothed regressor, from the measured noise of vr and z.
    rel_reg2 = var_vr * smooth_factor / _num.maximum(vr_abs, cfg.min_slip_mps) ** 2 + (
        var_z * smooth_factor / _num.maximum(_num.absolute(z_f), cfg.min_bristle_m) ** 2
    )
    # The correction leaves a random walk from the smoothed part of the noise of s.
    a11 = g0 + g1 * wheel_abs_radps
    rw_var = (a11 / ctx.e1) ** 2 * s_noise_var * (a_c / (2.0 - a_c)) * h
    # Sensitivity of xi to the slow slip error: d xi / d v = xi (1 / (sigma0 f3) - 1 / vr),
    # with f3 from the model (xi_hat phi) rather than the noisy injection. Low-slip data
    # are the most sensitive: the filter weighs them down by this error too.
    f3_model = _num.absolute(new.xi * phi)
    sens = 1.0 / _num.maximum(p.lugre_stiffness_per_m * f3_model, 1e-9) - 1.0 / _num.maximum(
        vr_abs, cfg.min_slip_mps
    )
    slow_sd = ctx.vr_slow_sigma_mps if vr_slow_sigma_mps is None else vr_slow_sigma_mps
    slow_rel = sens * slow_sd
    if blk_n >= ctx.block_steps:
        new = _kf_block(new, settled, rel_reg2, slow_rel * slow_rel, rw_var, cfg, ctx)
    f3_pub = nu_f / ctx.e1
    # Two errors that averaging over blocks does not remove widen the published band:
    # the regressor's own relative error (its products and the Stribeck level are
    # nonlinear in the noisy slip, so part of it is a bias), and the lag of a fast slip
    # change, measured as the gap between the once- and twice-smoothed slip less the
    # share of it that is noise.
    lag2 = (
        _num.maximum((vr_f - vr_ff) ** 2 - var_vr * a * 0.5, 0.0)
        / _num.maximum(vr_abs, cfg.min_slip_mps) ** 2
    )
    extra = slow_rel * slow_rel + rel_reg2 + lag2
    return new, _publish(new, h_vr, f3_pub, observable, settled, cfg, extra)


def _publish(
    st: RecoveryState,
    h_vr: _num.FloatOrArray,
    f3_f: _num.FloatOrArray,
    observable: bool | np.ndarray,
    settled: bool | np.ndarray,
    cfg: RecoveryConfig,
    extra_rel_var: _num.FloatOrArray,
) -> Estimate:
    xi = st.xi
    xi_safe = _num.maximum(_num.absolute(xi), 1e-6)
    var = st.p_xx + (cfg.xi_relative_floor**2 + extra_rel_var) * xi * xi
    std = _num.sqrt(_num.maximum(var, 0.0))
    rel = std / xi_safe
    lo = _num.maximum(xi - Z90 * std, 0.0)
    hi = xi + Z90 * std
    # A CUSUM half way to its alarm means the road may have changed: do not vouch for xi then.
    suspect = (
        (st.cusum_pos > SUSPECT_FRACTION * cfg.cusum_threshold)
        | (st.cusum_neg > SUSPECT_FRACTION * cfg.cusum_threshold)
        | (st.jump_run > 0.0)
    )
    valid = (
        observable
        & settled
        & (rel <= cfg.valid_relative_std)
        & (xi > 0.0)
        & _num.logical_not(suspect)
    )
    return Estimate(
        xi=xi,
        xi_lo=lo,
        xi_hi=hi,
        mu=h_vr / xi_safe,
        f3=f3_f,
        observable=observable,
        valid=valid,
        rel_std=rel,
    )


def _kf_block(
    st: RecoveryState,
    settled: bool | np.ndarray,
    rel_reg2: _num.FloatOrArray,
    slow_rel2: _num.FloatOrArray,
    rw_var: _num.FloatOrArray,
    cfg: RecoveryConfig,
    ctx: RecoveryContext,
) -> RecoveryState:
    """One Kalman update of [T, xi] with the block means of I and Psi.

    ``rel_reg2`` is the squared relative error of the smoothed regressor; its
    error is correlated over the smoothing time, so one block is given the
    variance that makes the long-run sum right (times smoothing / block).
    ``slow_rel2`` is the squared relative error of xi from the slow speed error,
    correlated over its own time. ``rw_var`` is the random-walk variance per step
    left in I by the correction.
    """
    n = float(st.blk_n)
    i_mean = st.blk_i / n
    psi_mean = st.blk_psi / n
    dpsi = psi_mean - st.psi_prev
    # The block counts as observable when most of its steps were, and the observer is settled.
    obs = (st.blk_obs >= 0.5 * n) & settled
    dt = n * ctx.period_s
    started = st.started > 0.0
    # First block: T starts at the measurement, nothing else is learnt.
    t0 = _num.where(started, st.t_est + st.xi * dpsi, i_mean)
    # Predict.
    p_tt = st.p_tt + 2.0 * dpsi * st.p_tx + dpsi * dpsi * st.p_xx
    p_tx = st.p_tx + dpsi * st.p_xx
    walk = _num.where(obs, cfg.xi_random_walk_per_sqrt_s, cfg.xi_unobserved_walk_per_sqrt_s)
    p_xx = st.p_xx + walk * walk * dt
    corr_blocks = _num.maximum(ctx.smoothing_s / dt, 1.0)
    slow_blocks = _num.maximum(ctx.vr_slow_time_s / dt, 1.0)
    rel2 = cfg.f3_relative_noise**2 + rel_reg2 * corr_blocks + slow_rel2 * slow_blocks
    p_tt = p_tt + rel2 * (st.xi * dpsi) ** 2 + rw_var * n
    p_tt = _num.where(started, p_tt, 0.0 * p_tt + st.r_meas)
    p_tx = _num.where(started, p_tx, 0.0 * p_tx)
    # Update on I = T + noise; xi's gain is zero when not observable.
    r = st.r_meas
    innov = i_mean - t0
    s = p_tt + r
    k_t = p_tt / s
    k_x = _num.where(obs & started, p_tx / s, 0.0 * s)
    t_new = t0 + k_t * innov
    xi_new = st.xi + k_x * innov
    # Joseph form with the (possibly suboptimal) gain [k_t, k_x].
    a11 = 1.0 - k_t
    pt = a11 * a11 * p_tt + k_t * k_t * r
    ptx = a11 * (p_tx - k_x * p_tt) + k_t * k_x * r
    px = p_xx - 2.0 * k_x * p_tx + k_x * k_x * s
    # Adaptive measurement noise from gated innovations (Mehra).
    u = innov / _num.sqrt(s)
    gate = started & (abs(u) < INNOVATION_GATE)
    c = dt / (R_ADAPT_TIME_S + dt)
    # Smoothing correlates neighbouring blocks: weigh the measured variance up by the
    # number of blocks per smoothing time so the long-run information stays right.
    r_target = _num.maximum(
        (innov * innov - p_tt) * corr_blocks, cfg.min_noise_fraction * ctx.r_design
    )
    r_meas = _num.where(gate, r + c * (r_target - r), r)
    # Two-sided CUSUM on the normalised innovation (only while xi is learnt).
    active = obs & started
    cp = _num.where(active, _num.maximum(st.cusum_pos + u - cfg.cusum_drift, 0.0), st.cusum_pos)
    cn = _num.where(active, _num.maximum(st.cusum_neg - u - cfg.cusum_drift, 0.0), st.cusum_neg)
    # Step detector on the block's own ratio r = dI / dPsi: a 2-block mean against a
    # 10-block mean, in units of r's measured scatter. A slow bias (the slow speed error)
    # shifts both means alike, so it neither hides a jump nor raises a false one.
    nonzero = _num.absolute(dpsi) > 0.0
    usable = active & nonzero
    ratio = i_mean / _num.where(nonzero, dpsi, 1.0 + 0.0 * dpsi)
    fresh_r = usable & (st.r_count <= 0.0)
    r_fast = _num.where(
        usable, _num.where(fresh_r, ratio, st.r_fast + RATIO_FAST * (ratio - st.r_fast)), st.r_fast
    )
    r_slow0 = _num.where(fresh_r, ratio, st.r_slow)
    floor2 = (RATIO_FLOOR_REL * st.xi) ** 2
    spread = _num.sqrt((floor2 + _num.maximum(st.r_var - floor2, 0.0)) * RATIO_DIFF_GAIN)
    gap = _num.absolute(r_fast - r_slow0)
    # The scatter test may have held on the previous block: once a step begins, the 10-block
    # mean and the scatter take part of it in, and the gap in scatters can fall below the
    # threshold on the very block where it first exceeds 10% of xi.
    wide = gap > RATIO_JUMP_SIGMAS * spread
    jump = (
        usable
        & (st.r_count >= RATIO_MIN_BLOCKS)
        & (wide | (st.ratio_wide_prev > 0.0))
        & (gap > RATIO_JUMP_MIN_REL * _num.absolute(st.xi))
    )
    jump_run = _num.where(jump, st.jump_run + 1.0, 0.0 * st.jump_run)
    calm = usable & _num.logical_not(jump)
    resid = ratio - r_slow0
    r_slow = _num.where(calm, r_slow0 + RATIO_SLOW * resid, r_slow0)
    r_var = _num.where(
        calm & (st.r_count > 0.0), st.r_var + RATIO_VAR * (resid * resid - st.r_var), st.r_var
    )
    r_count = _num.where(usable, st.r_count + 1.0, st.r_count)
    step_alarm = jump_run >= RATIO_JUMP_BLOCKS
    alarm = (cp > cfg.cusum_threshold) | (cn > cfg.cusum_threshold) | step_alarm
    # After a change the ratio's history restarts at the new level.
    r_slow = _num.where(alarm, r_fast, r_slow)
    jump_run = _num.where(alarm, 0.0 * jump_run, jump_run)
    # A detected change restarts the filter from this block: T at the measurement, xi
    # uncertain again, so the innovation built up under the old xi does not leak in.
    px = _num.where(alarm, px + cfg.xi_jump_std**2, px)
    # A step seen on a block whose ratio is as precise as a published estimate (its measured
    # scatter within the validity limit of both the old and the new level) and physically
    # plausible starts the new level at that ratio, one block earlier than the re-opened
    # filter would reach it. Elsewhere (5% noise) the next blocks find the level: the filter
    # weighs its data by errors relative to xi, so a wild start would lock it out.
    precise = (
        step_alarm
        & (ratio >= XI_PLAUSIBLE[0])
        & (ratio <= XI_PLAUSIBLE[1])
        & (st.r_var <= (cfg.valid_relative_std * _num.minimum(_num.absolute(r_slow0), ratio)) ** 2)
    )
    xi_new = _num.where(precise, ratio, xi_new)
    t_new = _num.where(alarm, i_mean, t_new)
    pt = _num.where(alarm, r_meas, pt)
    ptx = _num.where(alarm, 0.0 * ptx, ptx)
    cp = _num.where(alarm, 0.0 * cp, cp)
    cn = _num.where(alarm, 0.0 * cn, cn)
    changes = st.changes + _num.where(alarm, 1.0, 0.0)
    # Re-base the cumulative integrals on this block's mean so they stay small.
    return st._replace(
        cum_i=st.cum_i - i_mean,
        cum_psi=st.cum_psi - psi_mean,
        blk_i=0.0 * st.blk_i,
        blk_psi=0.0 * st.blk_psi,
        blk_obs=0.0 * st.blk_obs,
        blk_n=0,
        psi_prev=0.0 * psi_mean,
        started=0.0 * st.started + 1.0,
        t_est=t_new - i_mean,
        xi=xi_new,
        p_tt=pt,
        p_tx=ptx,
        p_xx=px,
        r_meas=r_meas,
        cusum_pos=cp,
        cusum_neg=cn,
        changes=changes,
        r_fast=r_fast,
        r_slow=r_slow,
        r_var=r_var,
        r_count=r_count,
        jump_run=jump_run,
        ratio_wide_prev=_num.where(
            usable, _num.where(wide & _num.logical_not(alarm), 1.0, 0.0), st.ratio_wide_prev
        ),
    )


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
(With 8 scatters the estimate crossed half way 70 ms after the paper's snow -> wet switch
under realistic noise, with 7 after 40 ms; 6 and 5 restarted the filter 4 and 8 times
instead of once on hard braking under realistic noise. Requiring both on the same block
missed that switch at 100 Hz with noise seed 4: 10.95 scatters at a gap of 9.95% of xi,
then 6.8 scatters at 18%; the CUSUM caught it 0.9 s later, after the band had been
published around the old level.)"""

XI_PLAUSIBLE = (0.5, 16.0)
"""Range of xi a detected step may start at: half the dry reference (1) to twice the ice
reference (8) [-]."""

SUSPECT_FRACTION = 0.5
"""Fraction of the CUSUM threshold above which a published estimate is not valid."""

POINTWISE_VARIANCE_TIME_S = 0.2
"""Time constant of the running variance behind the pointwise recovery's band [s]."""


def _pointwise(
    st: RecoveryState,
    nu_f: _num.FloatOrArray,
    vr_f: _num.FloatOrArray,
    vr_ff: _num.FloatOrArray,
    z_f: _num.FloatOrArray,
    s_noise_var: _num.FloatOrArray,
    s_prev1: _num.FloatOrArray,
    s_prev2: _num.FloatOrArray,
    f3_f: _num.FloatOrArray,
    phi: _num.FloatOrArray,
    phi_end: _num.FloatOrArray,
    h_vr: _num.FloatOrArray,
    observable: bool | np.ndarray,
    settled: bool | np.ndarray,
    cfg: RecoveryConfig,
    period_s: float,
) -> tuple[RecoveryState, Estimate]:
    """(31) on the smoothed injection, held while not observable; band from a running variance."""
    phi_safe = _num.where(_num.absolute(phi) > 0.0, phi, 1.0 + 0.0 * phi)
    xi_raw = f3_f / phi_safe
    use = observable & settled
    xi = _num.where(use, xi_raw, st.xi)
    # Running mean and variance of xi while observable (p_tx holds the running mean).
    c = period_s / (POINTWISE_VARIANCE_TIME_S + period_s)
    mean = _num.where(use, st.p_tx + c * (xi - st.p_tx), st.p_tx)
    var = _num.where(use, st.p_xx + c * ((xi - mean) ** 2 - st.p_xx), st.p_xx)
    new = st._replace(
        nu_f=nu_f,
        vr_f=vr_f,
        vr_ff=vr_ff,
        z_f=z_f,
        phi_f=phi,
        phi_prev=phi_end,
        s_prev1=s_prev1,
        s_prev2=s_prev2,
        s_noise_var=s_noise_var,
        xi=xi,
        p_tx=mean,
        p_xx=var,
        primed=0.0 * st.primed + 1.0,
    )
    return new, _publish(new, h_vr, f3_f, observable, settled, cfg, 0.0 * var)
