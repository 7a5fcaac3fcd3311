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

The arithmetic of a step is `_observer_kernel.recovery_step`, on the recovery's part of a
trace's state vector (its ``S_*`` indices from ``S_NU_F`` to ``S_PW_VAR``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import _num
from .. import _observer_kernel as _k
from . import block_kf, step_detector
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
from .pointwise import POINTWISE_VARIANCE_TIME_S
from .regressor import ObserverSignals

__all__ = [
    "NOISE_ESTIMATE_TIME_S",
    "SURFACE_BOUNDS",
    "Z90",
    "Estimate",
    "ObserverSignals",
    "Recovery",
    "RecoveryConfig",
    "RecoveryContext",
    "SurfaceClass",
    "classify_surface",
    "default_recovery_config",
    "estimate_from",
    "fill_constants",
    "initial_recovery_state",
    "step",
]


BOUND_MARGIN = 1e-3
"""An estimate within this fraction of either end of xi's range counts as pinned there."""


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


def fill_constants(c: np.ndarray, cfg: RecoveryConfig, ctx: RecoveryContext) -> None:
    """Write the recovery's constants into a kernel constants vector ``c`` (in place)."""
    p = ctx.params
    d = step_detector
    values = {
        _k.C_H: ctx.period_s,
        _k.C_POINTWISE: 1.0 if cfg.kind is Recovery.POINTWISE else 0.0,
        _k.C_E1: ctx.e1,
        _k.C_SMOOTH_GAIN: ctx.smooth_gain,
        _k.C_CORRECTION_GAIN: ctx.correction_gain,
        _k.C_NOISE_GAIN: ctx.noise_gain,
        _k.C_HP_GAIN: ctx.hp_gain,
        _k.C_SELF_G0: ctx.self_gain[0],
        _k.C_SELF_G1: ctx.self_gain[1],
        _k.C_XI_MIN: ctx.xi_min,
        _k.C_XI_MAX: XI_MAX,
        _k.C_BLOCK_STEPS: ctx.block_steps,
        _k.C_R_DESIGN: ctx.r_design,
        _k.C_VR_SLOW_TIME: ctx.vr_slow_time_s,
        _k.C_CTX_SMOOTHING: ctx.smoothing_s,
        _k.C_COULOMB: p.coulomb_friction,
        _k.C_STATIC: p.static_friction,
        _k.C_STRIBECK: p.stribeck_velocity_mps,
        _k.C_SIGMA0: p.lugre_stiffness_per_m,
        _k.C_NU_SMOOTHING: cfg.smoothing_s,
        _k.C_MAX_LAG_FRACTION: cfg.max_lag_fraction,
        _k.C_MIN_SLIP: cfg.min_slip_mps,
        _k.C_MIN_BRISTLE: cfg.min_bristle_m,
        _k.C_XI_FLOOR: cfg.xi_relative_floor,
        _k.C_VALID_REL_STD: cfg.valid_relative_std,
        _k.C_STRIBECK_LO: cfg.stribeck_range_mps[0],
        _k.C_STRIBECK_HI: cfg.stribeck_range_mps[1],
        _k.C_XI_WALK: cfg.xi_random_walk_per_sqrt_s,
        _k.C_XI_UNOBSERVED_WALK: cfg.xi_unobserved_walk_per_sqrt_s,
        _k.C_F3_REL_NOISE: cfg.f3_relative_noise,
        _k.C_MIN_NOISE_FRACTION: cfg.min_noise_fraction,
        _k.C_XI_JUMP_STD: cfg.xi_jump_std,
        _k.C_CUSUM_DRIFT: cfg.cusum_drift,
        _k.C_CUSUM_THRESHOLD: cfg.cusum_threshold,
        _k.C_Z90: Z90,
        _k.C_BOUND_MARGIN: BOUND_MARGIN,
        _k.C_R_ADAPT_TIME: block_kf.R_ADAPT_TIME_S,
        _k.C_INNOVATION_GATE: block_kf.INNOVATION_GATE,
        _k.C_RATIO_FAST: d.RATIO_FAST,
        _k.C_RATIO_SLOW: d.RATIO_SLOW,
        _k.C_RATIO_VAR: d.RATIO_VAR,
        _k.C_RATIO_DIFF_GAIN: d.RATIO_DIFF_GAIN,
        _k.C_RATIO_JUMP_SIGMAS: d.RATIO_JUMP_SIGMAS,
        _k.C_RATIO_JUMP_MIN_REL: d.RATIO_JUMP_MIN_REL,
        _k.C_RATIO_JUMP_BLOCKS: d.RATIO_JUMP_BLOCKS,
        _k.C_RATIO_MIN_BLOCKS: d.RATIO_MIN_BLOCKS,
        _k.C_RATIO_FLOOR_REL: d.RATIO_FLOOR_REL,
        _k.C_XI_PLAUSIBLE_LO: d.XI_PLAUSIBLE[0],
        _k.C_XI_PLAUSIBLE_HI: d.XI_PLAUSIBLE[1],
        _k.C_SUSPECT_FRACTION: d.SUSPECT_FRACTION,
        _k.C_POINTWISE_GAIN: ctx.period_s / (POINTWISE_VARIANCE_TIME_S + ctx.period_s),
    }
    for i, value in values.items():
        c[i] = value


def initial_recovery_state(
    cfg: RecoveryConfig,
    s_meas: _num.FloatOrArray,
    ctx: RecoveryContext,
    flat: np.ndarray | None = None,
) -> np.ndarray:
    """The recovery at start-up, written into the recovery's slots of ``flat`` (a state
    vector or a batch's matrix of them; a new vector when None), which is returned: the
    smoothers of s at the first measured sliding output ``s_meas``, the noise estimate at
    its design value, the filters at their priors."""
    if flat is None:
        flat = np.zeros(_k.N_STATE)
    rows = flat.reshape(-1, _k.N_STATE)
    rows[:, _k.S_NU_F : _k.S_PW_VAR + 1] = 0.0
    for i in (_k.S_S_F, _k.S_S_FF, _k.S_S_FFF, _k.S_S_PREV1, _k.S_S_PREV2):
        rows[:, i] = s_meas
    rows[:, _k.S_S_NOISE_VAR] = ctx.sliding_sigma_mps**2
    rows[:, _k.S_KF_XI] = cfg.xi_prior
    rows[:, _k.S_P_TT] = 1.0
    rows[:, _k.S_P_XX] = cfg.xi_prior_std**2
    rows[:, _k.S_R_MEAS] = ctx.r_design
    rows[:, _k.S_PW_XI] = cfg.xi_prior
    rows[:, _k.S_PW_VAR] = cfg.xi_prior_std**2
    return flat


def step(
    st: np.ndarray, sig: ObserverSignals, cfg: RecoveryConfig, ctx: RecoveryContext
) -> tuple[np.ndarray, Estimate]:
    """Advance one trace's recovery by one observer step, on its own: ``st`` is a state
    vector (`initial_recovery_state`), left as it was; returns the new one and the estimate.
    (The estimator runs the same kernel inside its period.)"""
    c = np.zeros(_k.N_CONSTANTS)
    fill_constants(c, cfg, ctx)
    new = st.copy()
    out = np.zeros(_k.N_OUT)
    slow = ctx.vr_slow_sigma_mps if sig.slow_sigma_mps is None else sig.slow_sigma_mps
    _k.recovery_step(
        new,
        float(sig.nu),
        float(sig.vr),
        float(sig.z),
        float(sig.s_meas),
        float(sig.s_hat),
        float(sig.wheel_abs_radps),
        bool(sig.fresh),
        bool(sig.settled),
        float(slow),
        c,
        out,
    )
    return new, estimate_from(out)


def estimate_from(out: np.ndarray) -> Estimate:
    """The estimate in a kernel's output: one trace's vector (N_OUT,) as floats and bools, a
    batch's matrix (B, N_OUT) as arrays (B,)."""
    if out.ndim == 1:
        return Estimate(
            xi=float(out[_k.O_XI]),
            xi_lo=float(out[_k.O_XI_LO]),
            xi_hi=float(out[_k.O_XI_HI]),
            mu=float(out[_k.O_MU]),
            f3=float(out[_k.O_F3]),
            observable=bool(out[_k.O_OBSERVABLE]),
            valid=bool(out[_k.O_VALID]),
            rel_std=float(out[_k.O_REL_STD]),
        )
    col = out.T
    return Estimate(
        xi=col[_k.O_XI].copy(),
        xi_lo=col[_k.O_XI_LO].copy(),
        xi_hi=col[_k.O_XI_HI].copy(),
        mu=col[_k.O_MU].copy(),
        f3=col[_k.O_F3].copy(),
        observable=col[_k.O_OBSERVABLE] > 0.0,
        valid=col[_k.O_VALID] > 0.0,
        rel_std=col[_k.O_REL_STD].copy(),
    )


def changes(st: np.ndarray) -> float:
    """Surface changes detected so far in one trace's state vector."""
    return float(st[_k.S_CHANGES])
