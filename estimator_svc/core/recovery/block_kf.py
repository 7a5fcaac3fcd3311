"""xi as a parameter of a linear regression, solved by a two-state Kalman filter over blocks.

The injection acts like a differentiator of the sliding output's noise, so its time
integral I(t) = int f3_hat dt carries white noise instead of differentiated noise. With
Psi(t) = int phi dt::

    I = T + noise,    T_j = T_{j-1} + xi (Psi_j - Psi_{j-1}),    state [T, xi]

updated once per block of ``block_steps`` observer steps with the block means of I and
Psi. When the block is not observable the filter still tracks T but its gain on xi is zero:
xi is held, and its variance grows at ``xi_unobserved_walk_per_sqrt_s`` because the road
may change unseen. The measurement noise adapts to the gated innovations (Mehra).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import _num
from .config import RecoveryConfig
from .context import XI_MAX, RecoveryContext

R_ADAPT_TIME_S = 1.0
"""Time constant of the adaptive measurement-noise estimate [s]."""

INNOVATION_GATE = 3.0
"""Normalised innovations above this do not adapt the noise estimate [std]."""


class BlockKfState(NamedTuple):
    """The filter and the current block's sums (floats, or arrays (N,) for a batch)."""

    cum_i: _num.FloatOrArray
    """I since the last block's mean, re-based at every block [m]."""
    cum_psi: _num.FloatOrArray
    """Psi likewise [m]."""
    blk_i: _num.FloatOrArray
    blk_psi: _num.FloatOrArray
    """Sums of cum_i and cum_psi over the current block."""
    blk_obs: _num.FloatOrArray
    """Observable steps in the current block."""
    blk_n: int
    """Steps in the current block."""
    psi_prev: _num.FloatOrArray
    """The previous block's mean of Psi, on the current base (0 after re-basing)."""
    started: _num.FloatOrArray
    """1 once the first block set T, else 0."""
    t_est: _num.FloatOrArray
    """T on the current base [m]."""
    xi: _num.FloatOrArray
    p_tt: _num.FloatOrArray
    p_tx: _num.FloatOrArray
    p_xx: _num.FloatOrArray
    """Covariance of [T, xi]."""
    r_meas: _num.FloatOrArray
    """Adaptive variance of one block mean of I [m^2]."""


def initial_state(
    zero: _num.FloatOrArray, cfg: RecoveryConfig, ctx: RecoveryContext
) -> BlockKfState:
    """The filter at its prior; ``zero`` is 0.0 or an array of zeros of the batch's shape."""
    return BlockKfState(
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
        r_meas=zero + ctx.r_design,
    )


def accumulate(
    kf: BlockKfState,
    f3: _num.FloatOrArray,
    phi: _num.FloatOrArray,
    observable: bool | np.ndarray,
    period_s: float,
) -> BlockKfState:
    """Add one observer step to the current block."""
    cum_i = kf.cum_i + period_s * f3
    cum_psi = kf.cum_psi + period_s * phi
    return kf._replace(
        cum_i=cum_i,
        cum_psi=cum_psi,
        blk_i=kf.blk_i + cum_i,
        blk_psi=kf.blk_psi + cum_psi,
        blk_obs=kf.blk_obs + _num.where(observable, 1.0, 0.0),
        blk_n=kf.blk_n + 1,
    )


class BlockUpdate(NamedTuple):
    """A block's Kalman update, before a detected surface change restarts it."""

    i_mean: _num.FloatOrArray
    psi_mean: _num.FloatOrArray
    dpsi: _num.FloatOrArray
    """Block mean of Psi minus the previous block's [m]."""
    u: _num.FloatOrArray
    """Normalised innovation [std]."""
    active: bool | np.ndarray
    """Whether xi was learnt on this block (observable, settled, after the first block)."""
    t_new: _num.FloatOrArray
    xi_new: _num.FloatOrArray
    p_tt: _num.FloatOrArray
    p_tx: _num.FloatOrArray
    p_xx: _num.FloatOrArray
    r_meas: _num.FloatOrArray


def update(
    kf: BlockKfState,
    settled: bool | np.ndarray,
    rel_reg2: _num.FloatOrArray,
    slow_rel2: _num.FloatOrArray,
    rw_var: _num.FloatOrArray,
    cfg: RecoveryConfig,
    ctx: RecoveryContext,
) -> BlockUpdate:
    """One Kalman update of [T, xi] with the block means of I and Psi.

    ``rel_reg2`` is the squared relative error of the smoothed regressor; its
    error is correlated over the smoothing time, so one block is given the
    variance that makes the long-run sum right (times smoothing / block).
    ``slow_rel2`` is the squared relative error of xi from the slow speed error,
    correlated over its own time. ``rw_var`` is the random-walk variance per step
    left in I by the correction.
    """
    n = float(kf.blk_n)
    i_mean = kf.blk_i / n
    psi_mean = kf.blk_psi / n
    dpsi = psi_mean - kf.psi_prev
    # The block counts as observable when most of its steps were, and the observer is settled.
    obs = (kf.blk_obs >= 0.5 * n) & settled
    dt = n * ctx.period_s
    started = kf.started > 0.0
    # First block: T starts at the measurement, nothing else is learnt.
    t0 = _num.where(started, kf.t_est + kf.xi * dpsi, i_mean)
    # Predict.
    p_tt = kf.p_tt + 2.0 * dpsi * kf.p_tx + dpsi * dpsi * kf.p_xx
    p_tx = kf.p_tx + dpsi * kf.p_xx
    walk = _num.where(obs, cfg.xi_random_walk_per_sqrt_s, cfg.xi_unobserved_walk_per_sqrt_s)
    p_xx = kf.p_xx + walk * walk * dt
    corr_blocks = _num.maximum(ctx.smoothing_s / dt, 1.0)
    slow_blocks = _num.maximum(ctx.vr_slow_time_s / dt, 1.0)
    rel2 = cfg.f3_relative_noise**2 + rel_reg2 * corr_blocks + slow_rel2 * slow_blocks
    p_tt = p_tt + rel2 * (kf.xi * dpsi) ** 2 + rw_var * n
    p_tt = _num.where(started, p_tt, 0.0 * p_tt + kf.r_meas)
    p_tx = _num.where(started, p_tx, 0.0 * p_tx)
    # Update on I = T + noise; xi's gain is zero when not observable.
    r = kf.r_meas
    innov = i_mean - t0
    s = p_tt + r
    k_t = p_tt / s
    k_x = _num.where(obs & started, p_tx / s, 0.0 * s)
    t_new = t0 + k_t * innov
    xi_new = kf.xi + k_x * innov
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
    return BlockUpdate(
        i_mean=i_mean,
        psi_mean=psi_mean,
        dpsi=dpsi,
        u=u,
        active=obs & started,
        t_new=t_new,
        xi_new=xi_new,
        p_tt=pt,
        p_tx=ptx,
        p_xx=px,
        r_meas=r_meas,
    )


def finish(
    kf: BlockKfState,
    upd: BlockUpdate,
    alarm: bool | np.ndarray,
    start_at: bool | np.ndarray,
    ratio: _num.FloatOrArray,
    cfg: RecoveryConfig,
    ctx: RecoveryContext,
) -> BlockKfState:
    """The filter after the block: restarted where a surface change was detected, and the
    sums re-based on the block's means so they stay small.

    A detected change restarts the filter from this block: T at the measurement, xi
    uncertain again, so the innovation built up under the old xi does not leak in; where
    ``start_at`` holds, xi starts at the block's own ``ratio``. xi is kept within its
    physical range [``ctx.xi_min``, `XI_MAX`] (the estimate projected onto it): data that
    push it beyond are data the model does not explain, and an estimate at either end is
    never valid.
    """
    px = _num.where(alarm, upd.p_xx + cfg.xi_jump_std**2, upd.p_xx)
    xi_new = clip_xi(_num.where(start_at, ratio, upd.xi_new), ctx)
    t_new = _num.where(alarm, upd.i_mean, upd.t_new)
    pt = _num.where(alarm, upd.r_meas, upd.p_tt)
    ptx = _num.where(alarm, 0.0 * upd.p_tx, upd.p_tx)
    return kf._replace(
        cum_i=kf.cum_i - upd.i_mean,
        cum_psi=kf.cum_psi - upd.psi_mean,
        blk_i=0.0 * kf.blk_i,
        blk_psi=0.0 * kf.blk_psi,
        blk_obs=0.0 * kf.blk_obs,
        blk_n=0,
        psi_prev=0.0 * upd.psi_mean,
        started=0.0 * kf.started + 1.0,
        t_est=t_new - upd.i_mean,
        xi=xi_new,
        p_tt=pt,
        p_tx=ptx,
        p_xx=px,
        r_meas=upd.r_meas,
    )


def clip_xi(xi: _num.FloatOrArray, ctx: RecoveryContext) -> _num.FloatOrArray:
    """xi within its physical range (NaN stays NaN: a diverged observer is caught upstream)."""
    return _num.minimum(_num.maximum(xi, ctx.xi_min), XI_MAX)
