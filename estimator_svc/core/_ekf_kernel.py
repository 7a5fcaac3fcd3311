"""The joint filter's arithmetic, one trace at a time, in loops that Numba compiles (`_jit`).

`ekf` holds the model's and the filter's meaning; this module only does its numbers. Every
kernel takes the constants of one filter as a float array (`constants`, indices below) and
works on the bank's arrays in place: x of shape (2, B, 6) (filter and challenger of each
trace), p (2, B, 6, 6).
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import kernel

# Indices into the constants array.
(
    C_RADIUS,
    C_COULOMB,
    C_STATIC,
    C_SIGMA0,
    C_SIGMA1,
    C_SIGMA2,
    C_LOAD_DIST,
    C_NORMAL_LOAD,
    C_MASS,
    C_ROLLING,
    C_GRAVITY,
    C_DRAG,
    C_INERTIA,
    C_PERIOD,
    C_SUBSTEPS,
    C_VAR_V,
    C_VAR_W,
    C_LOG_XI_LO,
    C_LOG_XI_HI,
    C_VS_LO,
    C_VS_HI,
    C_CHALLENGER_LLR,
    C_CHALLENGER_S,
    C_CHANGE_RATE,
    C_DOUBT,
    C_INFLATION,
    C_FLOOR,
    C_CHALLENGER_DOUBT,
    C_VALID_HALF_WIDTH,
    C_XI_LO,
    C_XI_HI,
    C_CHALLENGER_SD,
    C_Z90,
    C_STALE,
    C_CONFIRM_WIDTH,
) = range(35)
C_Q = 35
"""Process noise per second, 12 entries: the filter's diagonal, then the challenger's."""
C_FD = 47
"""Finite-difference steps of the Jacobian, 6 entries."""
N_CONSTANTS = 53

ODDS_LO, ODDS_HI = 1e-9, 1e9


@kernel
def stribeck(vr: float, vs: float, c: np.ndarray) -> float:
    """The Stribeck curve h(vr) with the Stribeck velocity ``vs`` (`model.stribeck`)."""
    ratio = abs(vr) / max(vs, 1e-3)
    return c[C_COULOMB] + (c[C_STATIC] - c[C_COULOMB]) * math.exp(-math.sqrt(ratio))


@kernel
def transition(
    v: float, w: float, z: float, log_xi: float, drag: float, vs: float, tb: float, h: float,
    c: np.ndarray,
) -> tuple[float, float, float]:  # fmt: skip
    """(v, w, z) after one step h of the rigid-wheel LuGre model with the torque held: z
    exactly with the slip and the wheel speed frozen (it is linear in z then), v and w by
    one explicit step with the step's mean force."""
    r = c[C_RADIUS]
    vr = v - r * w
    vr_abs = abs(vr)
    level = stribeck(vr_abs, vs, c)
    rate = c[C_SIGMA0] * math.exp(log_xi) * vr_abs / level + c[C_LOAD_DIST] * r * abs(w)
    # z' = vr - rate z over h: z1 = z + (vr - rate z) phi, phi = (1 - e^(-rate h)) / rate,
    # which tends to h as the rate vanishes.
    rate_h = rate * h
    phi = -math.expm1(-rate_h) / max(rate, 1e-300) if rate_h > 1e-12 else h
    z1 = z + (vr - rate * z) * phi
    z_rate = (z1 - z) / h
    fx = c[C_NORMAL_LOAD] * (c[C_SIGMA0] * 0.5 * (z + z1) + c[C_SIGMA1] * z_rate + c[C_SIGMA2] * vr)
    m = c[C_MASS]
    resist = (c[C_DRAG] + drag) * v * v + c[C_ROLLING] * m * c[C_GRAVITY] * v
    v1 = v + h * (-fx - resist) / m
    w1 = w + h * (r * fx - tb) / c[C_INERTIA]
    return v1, w1, z1


@kernel
def _predict_one(x: np.ndarray, p: np.ndarray, q: np.ndarray, tb: float, h: float,
                 c: np.ndarray) -> None:  # fmt: skip
    """One model step of one filter, x (6,) and p (6, 6) in place; q: process noise (6,).

    Only v, w and z move, so the Jacobian is [A; 0 I] with A (3 x 6) by forward
    differences, and P' = J P J' + Q needs A P alone."""
    base = transition(x[0], x[1], x[2], x[3], x[4], x[5], tb, h, c)
    a = np.empty((3, 6))
    xs = np.empty(6)
    for i in range(6):
        for k in range(6):
            xs[k] = x[k]
        d = c[C_FD + i]
        xs[i] += d
        f = transition(xs[0], xs[1], xs[2], xs[3], xs[4], xs[5], tb, h, c)
        for r in range(3):
            a[r, i] = (f[r] - base[r]) / d
    ap = np.zeros((3, 6))
    for r in range(3):
        for k in range(6):
            s = 0.0
            for m in range(6):
                s += a[r, m] * p[m, k]
            ap[r, k] = s
    for r in range(3):
        for k in range(3):
            s = 0.0
            for m in range(6):
                s += ap[r, m] * a[k, m]
            p[r, k] = s
        for k in range(3, 6):
            p[r, k] = ap[r, k]
            p[k, r] = ap[r, k]
    for i in range(6):
        p[i, i] += q[i] * h
    x[0], x[1], x[2] = base[0], base[1], base[2]


@kernel
def update_one(x: np.ndarray, p: np.ndarray, v: float, w: float, var_v: float, var_w: float,
               c: np.ndarray) -> float:  # fmt: skip
    """The measurement update of one filter on (v, w), its first two states, in place;
    returns the measurements' log likelihood."""
    s_vv = p[0, 0] + var_v
    s_ww = p[1, 1] + var_w
    s_vw = 0.5 * (p[0, 1] + p[1, 0])
    det = s_vv * s_ww - s_vw * s_vw
    d_v = v - x[0]
    d_w = w - x[1]
    # S^-1 times the innovation, and the gain's columns P[:, :2] S^-1.
    a_v = (s_ww * d_v - s_vw * d_w) / det
    a_w = (s_vv * d_w - s_vw * d_v) / det
    k_v = np.empty(6)
    k_w = np.empty(6)
    for i in range(6):
        k_v[i] = (p[i, 0] * s_ww - p[i, 1] * s_vw) / det
        k_w[i] = (p[i, 1] * s_vv - p[i, 0] * s_vw) / det
        x[i] += p[i, 0] * a_v + p[i, 1] * a_w
    row_v = np.empty(6)
    row_w = np.empty(6)
    for j in range(6):
        row_v[j] = p[0, j]
        row_w[j] = p[1, j]
    for i in range(6):
        for j in range(i, 6):
            lower = p[j, i] - k_v[j] * row_v[i] - k_w[j] * row_w[i]
            upper = p[i, j] - k_v[i] * row_v[j] - k_w[i] * row_w[j]
            p[i, j] = 0.5 * (upper + lower)
            p[j, i] = p[i, j]
    x[3] = min(max(x[3], c[C_LOG_XI_LO]), c[C_LOG_XI_HI])
    x[5] = min(max(x[5], c[C_VS_LO]), c[C_VS_HI])
    return -0.5 * (d_v * a_v + d_w * a_w) - 0.5 * math.log(det)


@kernel
def change_odds(prior: float, llr: float, age: float, c: np.ndarray) -> float:
    """Posterior odds that xi is no longer the filter's (see `ekf.change_odds`)."""
    lead = math.exp(min(max(llr, -50.0), 50.0))
    odds = (prior + c[C_CHANGE_RATE] * c[C_PERIOD] * age) * lead
    return min(max(odds, ODDS_LO), ODDS_HI)


@kernel
def evidence(llr: float, var_log_xi: float, c: np.ndarray) -> float:
    """The challenger's log-likelihood lead as evidence on the change odds: a challenger
    whose own band on xi is wider than `EkfConfig.confirm_half_width` has seen too little
    to confirm the filter's xi, so its lead may raise the odds but not lower them (an agile
    challenger loses likelihood to its own spread where the data say little, which would
    otherwise read as the data confirming the filter)."""
    if c[C_Z90] * math.sqrt(max(var_log_xi, 0.0)) > c[C_CONFIRM_WIDTH]:
        return max(llr, 0.0)
    return llr


@kernel
def fresh_xi(x: np.ndarray, p: np.ndarray, x_to: np.ndarray, p_to: np.ndarray,
             c: np.ndarray) -> None:  # fmt: skip
    """Copy a filter into ``x_to``, ``p_to`` with xi's uncertainty reset and its
    correlations cut: a challenger."""
    for i in range(6):
        x_to[i] = x[i]
        for j in range(6):
            p_to[i, j] = p[i, j]
    for i in range(6):
        p_to[3, i] = 0.0
        p_to[i, 3] = 0.0
    p_to[3, 3] = c[C_CHALLENGER_SD] ** 2


@kernel
def output(x: np.ndarray, p: np.ndarray, llr: np.ndarray, age: np.ndarray, odds: np.ndarray,
           c: np.ndarray, out: np.ndarray, valid: np.ndarray) -> None:  # fmt: skip
    """The published estimates of every trace into ``out`` (6, B): xi, its band's ends,
    the published deviation of ln xi, the slip velocity and mu; and ``valid`` (B,)."""
    doubt = c[C_DOUBT] / (1.0 - c[C_DOUBT]) if c[C_DOUBT] < 1.0 else math.inf
    for b in range(x.shape[1]):
        log_xi = x[0, b, 3]
        sd = math.sqrt(c[C_INFLATION] ** 2 * max(p[0, b, 3, 3], 0.0) + c[C_FLOOR] ** 2)
        xi = math.exp(log_xi)
        lo = math.exp(log_xi - c[C_Z90] * sd)
        hi = math.exp(log_xi + c[C_Z90] * sd)
        vr = x[0, b, 0] - c[C_RADIUS] * x[0, b, 1]
        level = stribeck(vr, x[0, b, 5], c)
        # The agile challenger follows a change of surface within milliseconds; until it
        # has won, a challenger far outside the band says the band may no longer hold.
        gap = abs(x[1, b, 3] - log_xi)
        o = change_odds(odds[b], evidence(llr[b], p[1, b, 3, 3], c), age[b], c)
        # xi held at an end of its range is the range's, not the data's.
        valid[b] = (
            xi > c[C_XI_LO] * (1.0 + 1e-9)
            and xi < c[C_XI_HI] * (1.0 - 1e-9)
            and 0.5 * (hi - lo) / xi <= c[C_VALID_HALF_WIDTH]
            and gap <= c[C_CHALLENGER_DOUBT] * c[C_Z90] * sd
            and o <= doubt
        )
        out[0, b] = xi
        out[1, b] = lo
        out[2, b] = hi
        out[3, b] = sd
        out[4, b] = vr
        out[5, b] = level / xi


@kernel
def step(x: np.ndarray, p: np.ndarray, llr: np.ndarray, age: np.ndarray, odds: np.ndarray,
         tb_prev: np.ndarray, v: np.ndarray, w: np.ndarray, tb: np.ndarray,
         fresh_v: np.ndarray, fresh_w: np.ndarray, c: np.ndarray) -> None:  # fmt: skip
    """Every trace's filter and challenger over one period, in place: the model sub-stepped
    on the torque ramping between samples, the update on the fresh measurements, and the
    challenger's win or restart."""
    n = int(c[C_SUBSTEPS])
    h = c[C_PERIOD] / n
    q = np.empty(6)
    for b in range(x.shape[1]):
        ll = np.zeros(2)
        var_v = c[C_VAR_V] if fresh_v[b] else c[C_STALE]
        var_w = c[C_VAR_W] if fresh_w[b] else c[C_STALE]
        for j in range(2):
            for i in range(6):
                q[i] = c[C_Q + 6 * j + i]
            for s in range(n):
                tb_s = tb_prev[b] + (s + 0.5) / n * (tb[b] - tb_prev[b])
                _predict_one(x[j, b], p[j, b], q, tb_s, h, c)
            ll[j] = update_one(x[j, b], p[j, b], v[b], w[b], var_v, var_w, c)
        lead = llr[b] + ll[1] - ll[0]
        new_age = age[b] + 1
        wins = lead > c[C_CHALLENGER_LLR]
        if wins:
            for i in range(6):
                x[0, b, i] = x[1, b, i]
                for k in range(6):
                    p[0, b, i, k] = p[1, b, i, k]
        restart = wins or new_age * c[C_PERIOD] >= c[C_CHALLENGER_S] - 1e-12
        if restart:
            o = change_odds(odds[b], evidence(lead, p[1, b, 3, 3], c), new_age, c)
            # The odds a challenger ends with are the next one's prior; after a win, the
            # odds that the new filter's xi is the wrong one.
            odds[b] = 1.0 / o if wins else o
            fresh_xi(x[0, b], p[0, b], x[1, b], p[1, b], c)
            llr[b] = 0.0
            age[b] = 0
        else:
            llr[b] = lead
            age[b] = new_age
        tb_prev[b] = tb[b]
