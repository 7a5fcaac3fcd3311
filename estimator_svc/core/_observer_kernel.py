"""The observer's period as one kernel: observer step, convergence monitors and xi recovery.

`estimator`, `observer` and `recovery` hold the meaning of every quantity; this module only
does their numbers, one trace at a time, in loops that Numba compiles (`_jit`). A trace's
whole state is one float vector (indices ``S_*`` below) and an estimator's constants another
(``C_*``, filled by `estimator.kernel_constants`); a batch is a matrix of states, one row per
trace, stepped by `period_batch`. One trace and a batch run the same arithmetic.
"""

from __future__ import annotations

import math

import numpy as np

from ._jit import kernel

NX = 5
"""Slots of the observer's state vector (the full model's five; the rigid model uses three)."""

# Indices into a trace's state vector.
S_X = 0
(S_W, S_SCHED, S_LAST_V, S_LAST_WR, S_LAST_TB, S_LAST_FRESH, S_LAST_AX, S_LAST_VSIG) = range(5, 13)
(
    S_INNOV_MEAN,
    S_SLIDING_MEAN,
    S_ACQUISITIONS,
    S_WARMUP,
    S_SLOW_VAR,
    S_OTHER_VAR,
    S_OTHER_N,
) = range(13, 20)
# The regressor's smoothers and moments (`recovery.regressor`).
(
    S_NU_F,
    S_NU_CF,
    S_VR_F,
    S_VR_FF,
    S_Z_F,
    S_Z_FF,
    S_PHI_F,
    S_PHI_PREV,
    S_VAR_VR,
    S_VAR_Z,
    S_COV_VZ,
    S_S_F,
    S_S_FF,
    S_S_FFF,
    S_S_PREV1,
    S_S_PREV2,
    S_S_NOISE_VAR,
    S_PRIMED,
) = range(20, 38)
# The block filter and its current block's sums (`recovery.block_kf`).
(
    S_CUM_I,
    S_CUM_PSI,
    S_BLK_I,
    S_BLK_PSI,
    S_BLK_OBS,
    S_BLK_N,
    S_PSI_PREV,
    S_STARTED,
    S_T_EST,
    S_KF_XI,
    S_P_TT,
    S_P_TX,
    S_P_XX,
    S_R_MEAS,
) = range(38, 52)
# The change tests (`recovery.step_detector`).
(
    S_CUSUM_POS,
    S_CUSUM_NEG,
    S_CHANGES,
    S_R_FAST,
    S_R_SLOW,
    S_R_VAR,
    S_R_COUNT,
    S_JUMP_RUN,
    S_WIDE_PREV,
) = range(52, 61)
# The pointwise recovery (`recovery.pointwise`).
S_PW_XI, S_PW_MEAN, S_PW_VAR = range(61, 64)
S_LPF = 64
"""The low-pass filter's second-order sections, two values each (the SMO baseline's)."""
MAX_SECTIONS = 4
S_N = S_LPF + 2 * MAX_SECTIONS
"""The model's state dimension n (constant: it lets a state say how much of S_X it uses)."""
N_STATE = S_N + 1

# Indices into a step's output vector.
(
    O_XI,
    O_XI_LO,
    O_XI_HI,
    O_MU,
    O_F3,
    O_OBSERVABLE,
    O_VALID,
    O_REL_STD,
    O_NU,
    O_E_SLIDING,
    O_IN_SET,
    O_SETTLED,
) = range(12)
O_X = 12
N_OUT = O_X + NX

# Indices into an estimator's constants.
(
    C_N,
    C_H,
    C_SUBSTEPS,
    C_FRONT_END,
    C_POINTWISE,
    C_SLIDING_ON_V,
    C_ACCEL_INPUT,
    C_IDX_V,
    C_IDX_WHEEL,
    C_IDX_Z,
    C_PIVOT,
    C_PIVOT_COEFF,
    C_OTHER_COEFF,
    C_SLIDING_SCALE,
    C_RADIUS,
    C_OMEGA_STEP,
    C_GRID_N,
    C_DELTA0,
    C_DELTA_SLOPE,
    C_VR_CAP,
    C_ZETA1,
    C_RELEASE_DECAY,
    C_STA_C1,
    C_STA_C2,
    C_SMO_RHO0,
    C_SMO_RHO_SLOPE,
    C_MONITOR_GAIN,
    C_INNOV_SE,
    C_INNOV_SIGMA,
    C_SLIDING_SETTLE,
    C_ACQUIRE_SIGMAS,
    C_SETTLED_SIGMAS,
    C_WARMUP_S,
    C_OTHER_ERR_VAR,
    C_SLOW_DECAY,
    C_SLOW_SCALE,
    C_SLOW_GAIN,
    C_SLOW_PROCESS_VAR,
    C_OTHER_NOISE_GAIN,
    C_OTHER_NOISE_MARGIN,
    C_SLOW_SCALE_FLOOR,
    C_OTHER_NOISE_MIN_SAMPLES,
    C_N_SECTIONS,
    # The recovery's context (`recovery.context.RecoveryContext`).
    C_E1,
    C_SMOOTH_GAIN,
    C_CORRECTION_GAIN,
    C_NOISE_GAIN,
    C_HP_GAIN,
    C_SELF_G0,
    C_SELF_G1,
    C_XI_MIN,
    C_XI_MAX,
    C_BLOCK_STEPS,
    C_R_DESIGN,
    C_VR_SLOW_TIME,
    C_CTX_SMOOTHING,
    # The model's tyre.
    C_COULOMB,
    C_STATIC,
    C_STRIBECK,
    C_SIGMA0,
    # The recovery's tuning (`recovery.config.RecoveryConfig`).
    C_NU_SMOOTHING,
    C_MAX_LAG_FRACTION,
    C_MIN_SLIP,
    C_MIN_BRISTLE,
    C_XI_FLOOR,
    C_VALID_REL_STD,
    C_STRIBECK_LO,
    C_STRIBECK_HI,
    C_XI_WALK,
    C_XI_UNOBSERVED_WALK,
    C_F3_REL_NOISE,
    C_MIN_NOISE_FRACTION,
    C_XI_JUMP_STD,
    C_CUSUM_DRIFT,
    C_CUSUM_THRESHOLD,
    C_Z90,
    C_BOUND_MARGIN,
    C_R_ADAPT_TIME,
    C_INNOVATION_GATE,
    # The step test (`recovery.step_detector`).
    C_RATIO_FAST,
    C_RATIO_SLOW,
    C_RATIO_VAR,
    C_RATIO_DIFF_GAIN,
    C_RATIO_JUMP_SIGMAS,
    C_RATIO_JUMP_MIN_REL,
    C_RATIO_JUMP_BLOCKS,
    C_RATIO_MIN_BLOCKS,
    C_RATIO_FLOOR_REL,
    C_XI_PLAUSIBLE_LO,
    C_XI_PLAUSIBLE_HI,
    C_SUSPECT_FRACTION,
    C_POINTWISE_GAIN,
) = range(92)
C_INNOVATION_ROW = 92
C_REACQUIRE_DIR = C_INNOVATION_ROW + NX
C_SOS = C_REACQUIRE_DIR + NX
"""The sections' coefficients, six each (b0, b1, b2, a0, a1, a2)."""
N_CONSTANTS = C_SOS + 6 * MAX_SECTIONS

W_VEC = 0
W_X_FREE = W_VEC + NX + 6
W_G = W_X_FREE + NX
N_WORK = W_G + NX
"""Scratch space of a step: the step's input vector, the free response and the injection's
effect (the kernels allocate nothing per step)."""

FRONT_IMPLICIT, FRONT_EXPLICIT, FRONT_SMO = 0, 1, 2
ROOT_FLOOR = 1e-300


@kernel
def sign(x: float) -> float:
    """sign(x), with sign(0) = 0."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@kernel
def stribeck(vr: float, vs: float, c: np.ndarray) -> float:
    """The Stribeck curve h(vr) with the Stribeck velocity ``vs`` (`model.stribeck`)."""
    return c[C_COULOMB] + (c[C_STATIC] - c[C_COULOMB]) * math.exp(-math.sqrt(abs(vr) / vs))


@kernel
def implicit_sta(
    e_free: float, w: float, gamma: float, h: float, k1: float, k2: float, k3: float
) -> tuple[float, float, float, float]:
    """One backward-Euler STA step in closed form (`sta`): the error at
    the step's end, the injection, the new integral state and the selected Sign value."""
    b = e_free + gamma * w
    q = gamma * h * k2
    abs_b = abs(b)
    a2 = 1.0 + gamma * k3
    a1 = gamma * k1
    excess = max(abs_b - q, 0.0)
    denominator = max(a1 + math.sqrt(a1 * a1 + 4.0 * a2 * excess), ROOT_FLOOR)
    root = 2.0 * excess / denominator
    if abs_b <= q:
        s = b / q
        e_next = 0.0
    else:
        s = sign(b)
        e_next = s * root * root
    w_next = w - h * k2 * s
    nu = (e_next - e_free) / gamma
    return e_next, nu, w_next, s


@kernel
def explicit_sta(
    e_now: float, w: float, h: float, k1: float, k2: float, k3: float
) -> tuple[float, float]:
    """One forward-Euler STA step (`sta`): the injection over the step and the new integral
    state, from the error at the step's start."""
    sg = sign(e_now)
    return -k1 * math.sqrt(abs(e_now)) * sg - k3 * e_now + w, w - h * k2 * sg


@kernel
def _sliding_measurement(v: float, wr: float, c: np.ndarray) -> float:
    """The measured sliding output s in m/s (v, or the scaled wheel speed)."""
    if c[C_SLIDING_ON_V] > 0.0:
        return v
    return c[C_SLIDING_SCALE] * wr


@kernel
def _other_bar(v: float, wr: float, fresh: bool, s_hat: float, c: np.ndarray) -> float:
    """o_bar = o - alpha s, with the observer's s_hat for a stale sliding sample
    (`observer`)."""
    s = _sliding_measurement(v, wr, c) if fresh else s_hat
    o = wr if c[C_SLIDING_ON_V] > 0.0 else v
    return o - c[C_OTHER_COEFF] * s


@kernel
def observer_step(
    s: np.ndarray, v: float, wr: float, tb: float, fresh: bool, ax: float,
    c: np.ndarray, table: np.ndarray, diff: np.ndarray, out: np.ndarray, work: np.ndarray,
) -> tuple[float, float, float, float]:  # fmt: skip
    """One observer step (`observer`) in place on the state ``s``; the measurement of
    the step's end becomes its last. Writes nu, e_sliding and in_set to ``out``; returns
    (nu, e_sliding, o_bar, s_meas). ``work``: scratch space of `N_WORK` values."""
    n = int(c[C_N])
    h = c[C_H]
    last_v, last_wr, last_tb = s[S_LAST_V], s[S_LAST_WR], s[S_LAST_TB]
    last_fresh = s[S_LAST_FRESH] > 0.0
    last_ax = s[S_LAST_AX]
    omega = 0.5 * (abs(last_wr) + abs(wr))
    grid_n = int(c[C_GRID_N])
    pos = min(max(omega / c[C_OMEGA_STEP], 0.0), float(grid_n - 1) - 1e-9)
    i = int(pos)
    f = pos - i
    pivot = int(c[C_PIVOT])
    cp = c[C_PIVOT_COEFF]
    v_prev = s[S_X + int(c[C_IDX_V])]
    s_hat = cp * s[S_X + pivot]
    o_prev = _other_bar(last_v, last_wr, last_fresh, s_hat, c)
    o_now = _other_bar(v, wr, fresh, s_hat, c)
    if c[C_ACCEL_INPUT] > 0.0:
        aux = last_ax
        daux = ax - last_ax
    else:
        aux = v_prev * v_prev
        daux = 0.0 * v_prev
    x_free = work[W_X_FREE:W_G]
    g = work[W_G:N_WORK]
    vec = work[W_VEC:W_X_FREE]
    for k in range(n):
        vec[k] = s[S_X + k]
    vec[n] = last_tb
    vec[n + 1] = aux
    vec[n + 2] = o_prev
    vec[n + 3] = tb - last_tb
    vec[n + 4] = daux
    vec[n + 5] = o_now - o_prev
    for r in range(n):
        acc = 0.0
        for k in range(n + 6):
            acc += (table[i, r, k] + f * diff[i, r, k]) * vec[k]
        x_free[r] = acc
        g[r] = table[i, r, n + 6] + f * diff[i, r, n + 6]
    gamma = cp * g[pivot]
    s_meas = _sliding_measurement(v, wr, c)
    sched = s[S_SCHED]
    delta = c[C_DELTA0] + c[C_DELTA_SLOPE] * min(sched, c[C_VR_CAP])
    k1 = c[C_STA_C1] * math.sqrt(delta)
    k2 = c[C_STA_C2] * delta
    k3 = 2.0 * c[C_ZETA1]
    w = s[S_W]
    front = int(c[C_FRONT_END])
    in_set = False
    if front == FRONT_IMPLICIT:
        e_free = cp * x_free[pivot] - s_meas
        _, nu_new, w_new, sel = implicit_sta(e_free, w, gamma, h, k1, k2, k3)
        in_set = abs(sel) < 1.0
        nu_hold = w
    else:
        e_prev = cp * s[S_X + pivot] - _sliding_measurement(last_v, last_wr, c)
        if front == FRONT_EXPLICIT:
            nu_new, w_new = explicit_sta(e_prev, w, h, k1, k2, k3)
            nu_hold = w
        else:
            rho = c[C_SMO_RHO0] + c[C_SMO_RHO_SLOPE] * sched
            nu_new = -rho * sign(e_prev)
            w_new = w
            nu_hold = nu_new
    if fresh:
        nu = nu_new
        s[S_W] = w_new
    else:
        nu = nu_hold
    for r in range(n):
        s[S_X + r] = x_free[r] + g[r] * nu
    e_sliding = cp * s[S_X + pivot] - s_meas
    vr_abs = abs(s[S_X + int(c[C_IDX_V])] - c[C_RADIUS] * s[S_X + int(c[C_IDX_WHEEL])])
    released = sched * c[C_RELEASE_DECAY]
    s[S_SCHED] = vr_abs if vr_abs > released else released
    s[S_LAST_V] = v
    s[S_LAST_WR] = wr
    s[S_LAST_TB] = tb
    s[S_LAST_FRESH] = 1.0 if fresh else 0.0
    s[S_LAST_AX] = ax
    out[O_NU] = nu
    out[O_E_SLIDING] = e_sliding
    out[O_IN_SET] = 1.0 if in_set else 0.0
    return nu, e_sliding, o_now, s_meas


@kernel
def other_noise(s: np.ndarray, v: float, wr: float, c: np.ndarray) -> tuple[float, bool]:
    """Update the other output's measured noise from a period's new sample (in place) and
    return the factor on the slow error with whether the sample was new
    (`estimator`, its measured noise)."""
    if c[C_ACCEL_INPUT] > 0.0:
        return 1.0, False
    d = wr - s[S_LAST_WR] if c[C_SLIDING_ON_V] > 0.0 else v - s[S_LAST_V]
    new_sample = d != 0.0
    if new_sample:
        n = s[S_OTHER_N] + 1.0
        gain = max(1.0 / n, c[C_OTHER_NOISE_GAIN])
        s[S_OTHER_N] = n
        s[S_OTHER_VAR] += gain * (0.5 * d * d - s[S_OTHER_VAR])
    return noise_factor(s[S_OTHER_VAR], s[S_OTHER_N], c), new_sample


@kernel
def noise_factor(var: float, n: float, c: np.ndarray) -> float:
    """The factor on the declared slow error from the measured noise (`estimator`)."""
    if n < c[C_OTHER_NOISE_MIN_SAMPLES]:
        return 1.0
    ratio = c[C_OTHER_NOISE_MARGIN] * var / (c[C_INNOV_SIGMA] * c[C_INNOV_SIGMA])
    return min(max(ratio, c[C_SLOW_SCALE_FLOOR]), 1.0)


@kernel
def _reacquire(s: np.ndarray, amount: float, c: np.ndarray) -> None:
    """Move the state along the re-acquisition direction by ``amount`` (in place)."""
    for r in range(int(c[C_N])):
        s[S_X + r] += c[C_REACQUIRE_DIR + r] * amount


@kernel
def substep(
    s: np.ndarray, v: float, wr: float, tb: float, fresh: bool, ax: float, v_sigma: float,
    factor: float, new_other: bool, sample_end: bool,
    c: np.ndarray, table: np.ndarray, diff: np.ndarray, out: np.ndarray, work: np.ndarray,
) -> None:  # fmt: skip
    """One internal step of the observer, its monitors and the recovery, in place on ``s``;
    the estimate and the signals worth logging in ``out`` (`estimator`).
    ``factor`` and ``new_other``: the period's `other_noise`."""
    n = int(c[C_N])
    h = c[C_H]
    slow_var_prev = s[S_SLOW_VAR]
    nu, e_sliding, o_bar, s_meas = observer_step(s, v, wr, tb, fresh, ax, c, table, diff, out, work)
    # The convergence monitors (`estimator`).
    o_hat = 0.0
    for r in range(n):
        o_hat += s[S_X + r] * c[C_INNOVATION_ROW + r]
    innov = o_bar - o_hat
    gain = c[C_MONITOR_GAIN]
    innov_mean = s[S_INNOV_MEAN] + gain * (innov - s[S_INNOV_MEAN])
    sliding_mean = s[S_SLIDING_MEAN] + gain * (abs(e_sliding) - s[S_SLIDING_MEAN])
    se = c[C_INNOV_SE]
    acquire = abs(innov_mean) > c[C_ACQUIRE_SIGMAS] * se
    p_ss = c[C_OTHER_ERR_VAR]
    if acquire:
        _reacquire(s, innov_mean, c)
        innov_mean = 0.0
        s[S_WARMUP] = c[C_WARMUP_S]
        slow_var = p_ss + (c[C_ACQUIRE_SIGMAS] * se) ** 2
        s[S_ACQUISITIONS] += 1.0
    else:
        s[S_WARMUP] = max(s[S_WARMUP] - h, 0.0)
        slow_var = p_ss + (slow_var_prev - p_ss) * c[C_SLOW_DECAY]
    # The faster correction where the measured noise is low (`estimator`), at the period's end.
    if sample_end and new_other and factor < 1.0 and not acquire:
        g = c[C_SLOW_GAIN]
        p_pred = (slow_var_prev + c[C_SLOW_PROCESS_VAR]) * factor
        k = p_pred / (p_pred + factor * c[C_INNOV_SIGMA] * c[C_INNOV_SIGMA])
        _reacquire(s, max(k - g, 0.0) / (1.0 - g) * innov, c)
        slow_var = (1.0 - k) * p_pred / factor
    s[S_INNOV_MEAN] = innov_mean
    s[S_SLIDING_MEAN] = sliding_mean
    s[S_SLOW_VAR] = slow_var
    settled = (
        abs(innov_mean) < c[C_SETTLED_SIGMAS] * se
        and sliding_mean < c[C_SLIDING_SETTLE]
        and s[S_WARMUP] <= 0.0
    )
    nu_rec = nu
    for k in range(int(c[C_N_SECTIONS])):
        base = C_SOS + 6 * k
        zi = S_LPF + 2 * k
        y = c[base] * nu_rec + s[zi]
        s[zi] = c[base + 1] * nu_rec - c[base + 4] * y + s[zi + 1]
        s[zi + 1] = c[base + 2] * nu_rec - c[base + 5] * y
        nu_rec = y
    if c[C_ACCEL_INPUT] > 0.0:
        slow_sigma = math.sqrt(slow_var + v_sigma * v_sigma)
    else:
        slow_sigma = math.sqrt(slow_var * factor) * c[C_SLOW_SCALE]
    r_w = c[C_RADIUS]
    vr = s[S_X + int(c[C_IDX_V])] - r_w * s[S_X + int(c[C_IDX_WHEEL])]
    z = s[S_X + int(c[C_IDX_Z])]
    pivot = int(c[C_PIVOT])
    s_hat = c[C_PIVOT_COEFF] * s[S_X + pivot]
    recovery_step(s, nu_rec, vr, z, s_meas, s_hat, abs(wr), fresh, settled, slow_sigma, c, out)
    out[O_SETTLED] = 1.0 if settled else 0.0
    for r in range(NX):
        out[O_X + r] = s[S_X + r] if r < n else 0.0


@kernel
def recovery_step(
    s: np.ndarray, nu: float, vr: float, z: float, s_meas: float, s_hat: float,
    wheel_abs: float, fresh: bool, settled: bool, slow_sd: float, c: np.ndarray,
    out: np.ndarray,
) -> None:  # fmt: skip
    """The recovery's step (`recovery`) in place on ``s``; the estimate in ``out``."""
    h = c[C_H]
    a = c[C_SMOOTH_GAIN]
    # The regressor (`recovery.regressor`).
    first = s[S_PRIMED] <= 0.0 or not settled
    if first:
        vr0, vr00, z0, z00 = vr, vr, z, z
    else:
        vr0, vr00, z0, z00 = s[S_VR_F], s[S_VR_FF], s[S_Z_F], s[S_Z_FF]
    vr_f = vr0 + a * (vr - vr0)
    vr_ff = vr00 + a * (vr_f - vr00)
    z_f = z0 + a * (z - z0)
    z_ff = z00 + a * (z_f - z00)
    a_c = c[C_CORRECTION_GAIN]
    s_f = s[S_S_F] + a_c * (s_hat - s[S_S_F])
    s_ff = s[S_S_FF] + a_c * (s_f - s[S_S_FF])
    s_fff = s[S_S_FFF] + a_c * (s_ff - s[S_S_FFF])
    s_smooth = 3.0 * s_f - 3.0 * s_ff + s_fff
    nu_f = s[S_NU_F] + (h / (c[C_NU_SMOOTHING] + h)) * (nu - s[S_NU_F])
    b = c[C_NOISE_GAIN]
    if fresh:
        d2 = s_meas - 2.0 * s[S_S_PREV1] + s[S_S_PREV2]
        s[S_S_NOISE_VAR] += b * (d2 * d2 / 6.0 - s[S_S_NOISE_VAR])
        s[S_S_PREV2] = s[S_S_PREV1]
        s[S_S_PREV1] = s_meas
    hp = c[C_HP_GAIN]
    dvr = vr - (2.0 * vr_f - vr_ff)
    dzz = z - (2.0 * z_f - z_ff)
    var_vr = s[S_VAR_VR] + b * (dvr * dvr * hp - s[S_VAR_VR])
    var_z = s[S_VAR_Z] + b * (dzz * dzz * hp - s[S_VAR_Z])
    cov_vz = s[S_COV_VZ] + b * (dvr * dzz * hp - s[S_COV_VZ])
    vr_abs = abs(vr_f)
    h_vr = stribeck(vr_f, c[C_STRIBECK], c)
    phi_end = sign(vr_f) * (vr * z - cov_vz) / h_vr
    phi_raw = 0.5 * (phi_end + (phi_end if first else s[S_PHI_PREV]))
    phi0 = phi_raw if first else s[S_PHI_F]
    phi = phi0 + a * (phi_raw - phi0)
    lag_noise = 3.0 * math.sqrt(var_vr * a * 0.5)
    steady = abs(vr_f - vr_ff) <= c[C_MAX_LAG_FRACTION] * vr_abs + lag_noise
    observable = vr_abs >= c[C_MIN_SLIP] and abs(z_f) >= c[C_MIN_BRISTLE] and steady
    g0, g1 = c[C_SELF_G0], c[C_SELF_G1]
    nu_c = nu + (g0 + g1 * wheel_abs) * (s_hat - s_smooth)
    nu_cf0 = nu_c if first else s[S_NU_CF]
    nu_cf = nu_cf0 + a * (nu_c - nu_cf0)
    s[S_NU_F], s[S_NU_CF] = nu_f, nu_cf
    s[S_VR_F], s[S_VR_FF], s[S_Z_F], s[S_Z_FF] = vr_f, vr_ff, z_f, z_ff
    s[S_PHI_F], s[S_PHI_PREV] = phi, phi_end
    s[S_VAR_VR], s[S_VAR_Z], s[S_COV_VZ] = var_vr, var_z, cov_vz
    s[S_S_F], s[S_S_FF], s[S_S_FFF] = s_f, s_ff, s_fff
    s[S_PRIMED] = 1.0
    e1 = c[C_E1]
    f3_now = nu_cf / e1
    f3_pub = nu_f / e1
    if c[C_POINTWISE] > 0.0:
        # (31) pointwise, held where not observable (`recovery.pointwise`).
        if observable and settled:
            phi_safe = phi if abs(phi) > 0.0 else 1.0
            xi_pw = f3_pub / phi_safe
            gain = c[C_POINTWISE_GAIN]
            mean = s[S_PW_MEAN] + gain * (xi_pw - s[S_PW_MEAN])
            s[S_PW_VAR] += gain * ((xi_pw - mean) ** 2 - s[S_PW_VAR])
            s[S_PW_MEAN] = mean
            s[S_PW_XI] = xi_pw
        s[S_PW_XI] = min(max(s[S_PW_XI], c[C_XI_MIN]), c[C_XI_MAX])
        publish(s[S_PW_XI], s[S_PW_VAR], s, observable, settled, h_vr, f3_pub, 0.0, c, out)
        return
    # The block filter's sums (`recovery.block_kf`).
    s[S_CUM_I] += h * f3_now
    s[S_CUM_PSI] += h * phi
    s[S_BLK_I] += s[S_CUM_I]
    s[S_BLK_PSI] += s[S_CUM_PSI]
    if observable:
        s[S_BLK_OBS] += 1.0
    s[S_BLK_N] += 1.0
    floor_vr2 = max(vr_abs, c[C_MIN_SLIP]) ** 2
    smooth_factor = a / (2.0 - a)
    rel_reg2 = var_vr * smooth_factor / floor_vr2 + var_z * smooth_factor / (
        max(abs(z_f), c[C_MIN_BRISTLE]) ** 2
    )
    a11 = g0 + g1 * wheel_abs
    rw_var = (a11 / e1) ** 2 * s[S_S_NOISE_VAR] * (a_c / (2.0 - a_c)) * h
    f3_model = abs(s[S_KF_XI] * phi)
    sens = 1.0 / max(c[C_SIGMA0] * f3_model, 1e-9) - 1.0 / max(vr_abs, c[C_MIN_SLIP])
    slow_rel = sens * slow_sd
    if s[S_BLK_N] >= c[C_BLOCK_STEPS]:
        block_update(s, settled, rel_reg2, slow_rel * slow_rel, rw_var, c)
    lag2 = max((vr_f - vr_ff) ** 2 - var_vr * a * 0.5, 0.0) / floor_vr2
    drop = c[C_STATIC] - c[C_COULOMB]
    h_lo = c[C_COULOMB] + drop * math.exp(-math.sqrt(vr_abs / c[C_STRIBECK_LO]))
    h_hi = c[C_COULOMB] + drop * math.exp(-math.sqrt(vr_abs / c[C_STRIBECK_HI]))
    bias = max(h_vr - h_lo, h_hi - h_vr) / min(h_lo, h_vr)
    tyre2 = (bias / c[C_Z90]) ** 2
    extra = slow_rel * slow_rel + rel_reg2 + lag2 + tyre2
    publish(s[S_KF_XI], s[S_P_XX], s, observable, settled, h_vr, f3_pub, extra, c, out)


@kernel
def block_update(
    s: np.ndarray, settled: bool, rel_reg2: float, slow_rel2: float, rw_var: float,
    c: np.ndarray,
) -> None:  # fmt: skip
    """A block's Kalman update of [T, xi], its change tests and the filter's restart where
    they alarm, in place (`recovery.block_kf`, `recovery.step_detector`)."""
    n = s[S_BLK_N]
    i_mean = s[S_BLK_I] / n
    psi_mean = s[S_BLK_PSI] / n
    dpsi = psi_mean - s[S_PSI_PREV]
    obs = s[S_BLK_OBS] >= 0.5 * n and settled
    dt = n * c[C_H]
    started = s[S_STARTED] > 0.0
    xi = s[S_KF_XI]
    t0 = s[S_T_EST] + xi * dpsi if started else i_mean
    p_tt = s[S_P_TT] + 2.0 * dpsi * s[S_P_TX] + dpsi * dpsi * s[S_P_XX]
    p_tx = s[S_P_TX] + dpsi * s[S_P_XX]
    walk = c[C_XI_WALK] if obs else c[C_XI_UNOBSERVED_WALK]
    p_xx = s[S_P_XX] + walk * walk * dt
    corr_blocks = max(c[C_CTX_SMOOTHING] / dt, 1.0)
    slow_blocks = max(c[C_VR_SLOW_TIME] / dt, 1.0)
    rel2 = c[C_F3_REL_NOISE] ** 2 + rel_reg2 * corr_blocks + slow_rel2 * slow_blocks
    p_tt = p_tt + rel2 * (xi * dpsi) ** 2 + rw_var * n
    r = s[S_R_MEAS]
    if not started:
        p_tt = r
        p_tx = 0.0
    innov = i_mean - t0
    sv = p_tt + r
    k_t = p_tt / sv
    k_x = p_tx / sv if obs and started else 0.0
    t_new = t0 + k_t * innov
    xi_new = xi + k_x * innov
    a11 = 1.0 - k_t
    pt = a11 * a11 * p_tt + k_t * k_t * r
    ptx = a11 * (p_tx - k_x * p_tt) + k_t * k_x * r
    px = p_xx - 2.0 * k_x * p_tx + k_x * k_x * sv
    u = innov / math.sqrt(sv)
    gain = dt / (c[C_R_ADAPT_TIME] + dt)
    r_meas = r
    if started and abs(u) < c[C_INNOVATION_GATE]:
        floor = c[C_MIN_NOISE_FRACTION] * c[C_R_DESIGN]
        r_target = max((innov * innov - p_tt) * corr_blocks, floor)
        r_meas = r + gain * (r_target - r)
    active = obs and started
    alarm, start_at, ratio = detect(s, active, u, dpsi, i_mean, xi, c)
    if alarm:
        px = px + c[C_XI_JUMP_STD] ** 2
        t_new = i_mean
        pt = r_meas
        ptx = 0.0
    if start_at:
        xi_new = ratio
    s[S_CUM_I] -= i_mean
    s[S_CUM_PSI] -= psi_mean
    s[S_BLK_I] = 0.0
    s[S_BLK_PSI] = 0.0
    s[S_BLK_OBS] = 0.0
    s[S_BLK_N] = 0.0
    s[S_PSI_PREV] = 0.0
    s[S_STARTED] = 1.0
    s[S_T_EST] = t_new - i_mean
    s[S_KF_XI] = min(max(xi_new, c[C_XI_MIN]), c[C_XI_MAX])
    s[S_P_TT] = pt
    s[S_P_TX] = ptx
    s[S_P_XX] = px
    s[S_R_MEAS] = r_meas


@kernel
def detect(
    s: np.ndarray, active: bool, u: float, dpsi: float, i_mean: float, xi: float,
    c: np.ndarray,
) -> tuple[bool, bool, float]:  # fmt: skip
    """One block's change tests in place (`recovery.step_detector`): (alarm, start_at,
    ratio)."""
    cp = s[S_CUSUM_POS]
    cn = s[S_CUSUM_NEG]
    if active:
        cp = max(cp + u - c[C_CUSUM_DRIFT], 0.0)
        cn = max(cn - u - c[C_CUSUM_DRIFT], 0.0)
    nonzero = abs(dpsi) > 0.0
    usable = active and nonzero
    ratio = i_mean / (dpsi if nonzero else 1.0)
    count = s[S_R_COUNT]
    fresh_r = usable and count <= 0.0
    r_fast = s[S_R_FAST]
    if usable:
        r_fast = ratio if fresh_r else r_fast + c[C_RATIO_FAST] * (ratio - r_fast)
    r_slow0 = ratio if fresh_r else s[S_R_SLOW]
    floor2 = (c[C_RATIO_FLOOR_REL] * xi) ** 2
    r_var = s[S_R_VAR]
    spread = math.sqrt((floor2 + max(r_var - floor2, 0.0)) * c[C_RATIO_DIFF_GAIN])
    gap = abs(r_fast - r_slow0)
    wide = gap > c[C_RATIO_JUMP_SIGMAS] * spread
    jump = (
        usable
        and count >= c[C_RATIO_MIN_BLOCKS]
        and (wide or s[S_WIDE_PREV] > 0.0)
        and gap > c[C_RATIO_JUMP_MIN_REL] * abs(xi)
    )
    jump_run = s[S_JUMP_RUN] + 1.0 if jump else 0.0
    calm = usable and not jump
    resid = ratio - r_slow0
    r_slow = r_slow0 + c[C_RATIO_SLOW] * resid if calm else r_slow0
    if calm and count > 0.0:
        r_var = r_var + c[C_RATIO_VAR] * (resid * resid - r_var)
    if usable:
        count += 1.0
    step_alarm = jump_run >= c[C_RATIO_JUMP_BLOCKS]
    threshold = c[C_CUSUM_THRESHOLD]
    alarm = cp > threshold or cn > threshold or step_alarm
    if alarm:
        r_slow = r_fast
        jump_run = 0.0
        cp = 0.0
        cn = 0.0
        s[S_CHANGES] += 1.0
    limit = c[C_VALID_REL_STD] * min(abs(r_slow0), ratio)
    start_at = (
        step_alarm
        and ratio >= c[C_XI_PLAUSIBLE_LO]
        and ratio <= c[C_XI_PLAUSIBLE_HI]
        and s[S_R_VAR] <= limit * limit
    )
    if usable:
        s[S_WIDE_PREV] = 1.0 if wide and not alarm else 0.0
    s[S_CUSUM_POS] = cp
    s[S_CUSUM_NEG] = cn
    s[S_R_FAST] = r_fast
    s[S_R_SLOW] = r_slow
    s[S_R_VAR] = r_var
    s[S_R_COUNT] = count
    s[S_JUMP_RUN] = jump_run
    return alarm, start_at, ratio


@kernel
def publish(
    xi: float, xi_var: float, s: np.ndarray, observable: bool, settled: bool, h_vr: float,
    f3: float, extra_rel_var: float, c: np.ndarray, out: np.ndarray,
) -> None:  # fmt: skip
    """The estimate with its band and flags (`recovery`) into ``out``."""
    xi_safe = max(abs(xi), 1e-6)
    var = xi_var + (c[C_XI_FLOOR] ** 2 + extra_rel_var) * xi * xi
    std = math.sqrt(max(var, 0.0))
    rel = std / xi_safe
    z90 = c[C_Z90]
    lo = min(max(xi - z90 * std, c[C_XI_MIN]), xi)
    hi = max(min(xi + z90 * std, c[C_XI_MAX]), xi)
    margin = c[C_BOUND_MARGIN]
    inside = xi > c[C_XI_MIN] * (1.0 + margin) and xi < c[C_XI_MAX] * (1.0 - margin)
    limit = c[C_SUSPECT_FRACTION] * c[C_CUSUM_THRESHOLD]
    suspect = s[S_CUSUM_POS] > limit or s[S_CUSUM_NEG] > limit or s[S_JUMP_RUN] > 0.0
    valid = observable and settled and rel <= c[C_VALID_REL_STD] and inside and not suspect
    out[O_XI] = xi
    out[O_XI_LO] = lo
    out[O_XI_HI] = hi
    out[O_MU] = h_vr / xi_safe
    out[O_F3] = f3
    out[O_OBSERVABLE] = 1.0 if observable else 0.0
    out[O_VALID] = 1.0 if valid else 0.0
    out[O_REL_STD] = rel


@kernel
def period(
    s: np.ndarray, v: float, wr: float, tb: float, fresh: bool, ax: float, v_sigma: float,
    c: np.ndarray, table: np.ndarray, diff: np.ndarray, out: np.ndarray, work: np.ndarray,
) -> None:  # fmt: skip
    """One period of one trace in place on ``s``: its sub-steps
    (`estimator.EstimatorConfig.max_internal_step_s`) on measurements interpolated from the
    previous period's; the last sub-step's output in ``out``. ``work``: scratch space of
    `N_WORK` values."""
    factor, new_other = other_noise(s, v, wr, c)
    n = int(c[C_SUBSTEPS])
    if n == 1:
        substep(
            s, v, wr, tb, fresh, ax, v_sigma, factor, new_other, True, c, table, diff, out, work
        )
        return
    pv, pw, pt, pa = s[S_LAST_V], s[S_LAST_WR], s[S_LAST_TB], s[S_LAST_AX]
    for j in range(1, n + 1):
        f = j / n
        substep(
            s, pv + f * (v - pv), pw + f * (wr - pw), pt + f * (tb - pt), fresh,
            pa + f * (ax - pa), v_sigma, factor, new_other, j == n, c, table, diff, out, work,
        )  # fmt: skip


@kernel
def period_batch(
    s_in: np.ndarray, s: np.ndarray, v: np.ndarray, wr: np.ndarray, tb: np.ndarray,
    fresh: np.ndarray, ax: np.ndarray, v_sigma: np.ndarray, c: np.ndarray, table: np.ndarray,
    diff: np.ndarray, out: np.ndarray,
) -> None:  # fmt: skip
    """`period` for B traces, from the states ``s_in`` (B, N_STATE, left as they were) into
    ``s``: the measurements (B,), ``out`` (B, N_OUT). (Each row is copied just before its
    step: one pass over the batch's memory instead of two.)"""
    work = np.empty(N_WORK)
    for b in range(s.shape[0]):
        for i in range(s.shape[1]):
            s[b, i] = s_in[b, i]
        period(s[b], v[b], wr[b], tb[b], fresh[b], ax[b], v_sigma[b], c, table, diff, out[b], work)
