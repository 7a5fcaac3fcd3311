"""A joint estimator of the speed, the bristle state, xi and the tyre: an extended Kalman filter.

The HOSM observer (`estimator`) reads xi from the injection against a speed estimate whose
memory is a fraction of a second; in gentle braking the slip is a few centimetres per
second, xi moves the force by a tenth of its own change there, and that short memory is
what keeps the band wide (`docs/results.md`, random drives). The information the causal
Cramer-Rao bound counts lies in the slip relative to a speed carried precisely through the
whole run. This filter carries it: one state vector

    [v, w, z, ln xi, dC, vs]

(vehicle speed, rigid wheel speed, bristle state, log adhesion, the air drag the configured
value lacks, Stribeck velocity) on the rigid-wheel LuGre model, with the brake torque as its
input and v and w measured. xi is a slow random walk; a surface change is caught by a
challenger: every `EkfConfig.challenger_s` a copy of the filter starts with xi's uncertainty
reset, and replaces the filter when the measurements favour it by `challenger_llr` in log
likelihood. The odds that xi has changed unseen are carried from one challenger to the
next (`change_odds`). The published band is the filter's xi deviation times a factor
(`EkfConfig.inflation`): a filter that pins xi to a few percent from millimetres per
second of slip is now and then a few percent wrong, and the bench measures the factor
(``python bench/random_accuracy.py --estimator ekf``). Every function takes a batch: B
traces' filters are stacked arrays, and one trace is a batch of one.

The service runs it beside the observer with ``[estimator] xi_filter = "joint"``
(`estimator.with_joint`, `estimator.fuse`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from . import _ekf_kernel as _k
from .params import QuarterVehicleParams
from .recovery.config import Z90

V, W, Z, LOG_XI, DRAG, STRIBECK = range(6)
N_STATES = 6
FD_STEPS = np.array([1e-5, 1e-5, 1e-8, 1e-4, 1e-4, 1e-3])
"""Finite-difference steps of the Jacobian, per state (m/s, rad/s, m, -, kg/m, m/s)."""
MAX_INTERNAL_STEP_S = 1e-3
"""Longest model step [s]: the slip mode (about 300 1/s) needs it; the bristle state is
advanced exactly over a step, whatever its rate."""


@dataclass(frozen=True)
class EkfConfig:
    """Noise, priors and surface-change handling of the filter.

    Parameters
    ----------
    period_s : float
        Measurement period [s].
    speed_sigma_mps, wheel_sigma_radps : float
        Standard deviations of the vehicle and wheel speed measurements.
    speed_walk_mps2 : float
        Unmodelled acceleration of the car, white [m/s^2 per sqrt(s)].
    torque_walk_nm : float, optional
        Unmodelled torque on the wheel, white [N m per sqrt(s)]. By default 0.05 at 1 kHz
        rising to 0.1 at 100 Hz (as the period to the power 0.3): between samples the
        torque is interpolated and the actuator moves unseen. Less throws away less of
        the low-slip information (paper's dry plateau: 3.9% at 0.05, 5.0% at 0.1, median
        while valid); more is needed where the periods are long (100 Hz: 7 of the plateaus
        of runs 0-19 under 80% coverage at 0.05, 2 at 0.1).
    bristle_walk_mps : float
        Unmodelled bristle rate, white [m/s per sqrt(s)].
    log_xi_walk : float
        Random walk of ln xi [1 / sqrt(s)].
    xi_start, log_xi_start_sd : float
        Prior of xi: its value and the standard deviation of its log.
    xi_range : tuple of float
        Where xi may lie: the filters' xi is held inside it (a filter that a sudden change
        of force has thrown off would otherwise chase it out of the physical range).
    drag_prior_sd_kg_per_m, drag_walk : float
        Prior standard deviation of the air drag about the configured value, and its walk.
    stribeck_range_mps : tuple of float
        Where the tyre's Stribeck velocity may lie: the prior is the model's value (held
        inside the range) with the spread of a uniform draw from it.
    challenger_s : float
        Life of a challenger with xi's uncertainty reset [s].
    challenger_log_xi_sd : float
        Standard deviation of ln xi about the filter's when a challenger starts.
    challenger_llr : float
        Log-likelihood lead over the filter at which a challenger replaces it.
    challenger_log_xi_walk : float
        Random walk of ln xi in the challenger [1 / sqrt(s)]: agile, so that a change of
        surface moves its xi rather than its speed.
    challenger_doubt : float
        The estimate is not valid while the challenger's xi lies more than this many
        half-bands from it.
    change_rate_per_s : float
        Rate of surface changes the filter allows for [1/s]: the prior of a change within a
        challenger's life.
    change_doubt : float
        The estimate is not valid while the posterior probability that xi is no longer the
        filter's exceeds this. The challengers' likelihood ratios carry it from one to the
        next: where the data cannot tell a change (too little excitation), it grows at
        `change_rate_per_s`, and where they confirm the filter's xi it falls.
    confirm_half_width : float
        A challenger lowers the change odds only if its own 90% band on xi is within this
        fraction of it when it ends: one that has learnt less has not seen whether xi moved
        (gentle braking at a low torque after a change: run 43 of the random bench kept the
        old xi valid and 34% wrong, its challengers' bands +/-26-35%).
    band_inflation : float, optional
        Factor on xi's standard deviation in the published band. By default 1.3 at 1 kHz
        rising to 2 at 100 Hz (linear in the log of the period): the random bench
        measured the bulk of the filter's errors within its own deviation (median
        |error| / deviation 0.58 at 1 kHz, 0.67 if exact) and these factors as the least
        that keep the plateaus' coverage at each rate (runs 0-19).
    model_error_floor : float
        Standard deviation of ln xi that the model's own errors leave however much the data
        say (added in quadrature to the published one): past the lock torque the filter's
        deviation falls to 0.5% while its error stays at 1-3% (hard braking on dry).
    valid_half_width : float
        The estimate is valid while its 90% band is within this fraction of xi.
    """

    period_s: float
    speed_sigma_mps: float
    wheel_sigma_radps: float
    speed_walk_mps2: float = 5e-4
    torque_walk_nm: float | None = None
    bristle_walk_mps: float = 1e-6
    log_xi_walk: float = 0.02
    xi_start: float = 3.0
    xi_range: tuple[float, float] = (0.5, 20.0)
    log_xi_start_sd: float = 1.0
    drag_prior_sd_kg_per_m: float = 0.03
    drag_walk: float = 1e-4
    stribeck_range_mps: tuple[float, float] = (5.0, 15.0)
    challenger_s: float = 0.3
    challenger_log_xi_sd: float = 1.0
    challenger_llr: float = 4.0
    challenger_log_xi_walk: float = 0.5
    challenger_doubt: float = 1.5
    change_rate_per_s: float = 0.3
    change_doubt: float = 0.1
    confirm_half_width: float = 0.2
    band_inflation: float | None = None
    model_error_floor: float = 0.02
    valid_half_width: float = 0.165

    def __post_init__(self) -> None:
        for name in ("period_s", "speed_sigma_mps", "wheel_sigma_radps", "inflation"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ekf {name} must be finite and > 0, got {value!r}")
        if not 0.0 < self.change_doubt <= 1.0:
            raise ValueError(f"ekf change_doubt must be in (0, 1], got {self.change_doubt!r}")
        lo, hi = self.xi_range
        if not 0.0 < lo < hi:
            raise ValueError(f"ekf xi_range must be 0 < lo < hi, got {lo!r}, {hi!r}")
        lo, hi = self.stribeck_range_mps
        if not 0.0 < lo <= hi:
            raise ValueError(f"ekf stribeck_range_mps must be 0 < lo <= hi, got {lo!r}, {hi!r}")

    @property
    def torque_walk(self) -> float:
        """The unmodelled torque on the wheel [N m per sqrt(s)]."""
        if self.torque_walk_nm is not None:
            return self.torque_walk_nm
        return 0.05 * max(self.period_s * 1e3, 1.0) ** math.log10(2.0)

    @property
    def inflation(self) -> float:
        """The factor on xi's standard deviation in the published band."""
        if self.band_inflation is not None:
            return self.band_inflation
        period_ms = self.period_s * 1e3
        return min(max(1.3 + 0.7 * math.log10(max(period_ms, 1e-9)), 1.3), 2.0)

    @property
    def substeps(self) -> int:
        """Model steps per period."""
        return max(1, math.ceil(self.period_s / MAX_INTERNAL_STEP_S - 1e-9))


class Filter(NamedTuple):
    """Means and covariances of a bank of filters: x of shape (..., 6), p (..., 6, 6)."""

    x: np.ndarray
    p: np.ndarray


class EkfState(NamedTuple):
    """B traces' filters and challengers, stacked, and their last inputs.

    ``bank.x`` has shape (2, B, 6): row 0 is each trace's filter, row 1 its challenger,
    which always runs (a new one starts when the last wins or expires).
    """

    bank: Filter
    llr: np.ndarray
    """Each challenger's log-likelihood lead over its filter since it started, (B,)."""
    age: np.ndarray
    """Periods since each challenger started, (B,)."""
    odds: np.ndarray
    """Odds, when each challenger started, that xi was no longer its filter's, (B,)."""
    tb_nm: np.ndarray
    """Brake torque at the last measurement [N m], (B,)."""

    @property
    def main(self) -> Filter:
        """The filters whose estimates are published."""
        return Filter(self.bank.x[0], self.bank.p[0])


class EkfOutput(NamedTuple):
    """One period's estimates, each of shape (B,)."""

    xi: np.ndarray
    xi_lo: np.ndarray
    xi_hi: np.ndarray
    rel_std: np.ndarray
    """Published standard deviation of ln xi (inflated) [-]."""
    valid: np.ndarray
    vr_mps: np.ndarray
    mu: np.ndarray


def transition(x: np.ndarray, tb_nm: float, h: float, p: QuarterVehicleParams) -> np.ndarray:
    """The rigid-wheel LuGre model over one step h with the brake torque held, for one
    state ``x`` (6,): the bristle state is advanced exactly with the slip and wheel speed
    frozen (it is linear in z then), v and w by one explicit step with the step's mean
    force. The filter's own step (`_ekf_kernel.transition`)."""
    v, w, z, log_xi, drag, vs = (float(a) for a in x)
    c = _model_constants(p)
    v1, w1, z1 = _k.transition(v, w, z, log_xi, drag, vs, float(tb_nm), float(h), c)
    out = np.array(x, float)
    out[V], out[W], out[Z] = v1, w1, z1
    return out


STALE_VARIANCE = 1e12
"""Variance given to a held measurement, so that it carries no information."""


def _model_constants(p: QuarterVehicleParams) -> np.ndarray:
    """The model's part of the kernels' constants (`_ekf_kernel`)."""
    c = np.zeros(_k.N_CONSTANTS)
    c[_k.C_RADIUS] = p.wheel_radius_m
    c[_k.C_COULOMB] = p.coulomb_friction
    c[_k.C_STATIC] = p.static_friction
    c[_k.C_SIGMA0] = p.lugre_stiffness_per_m
    c[_k.C_SIGMA1] = p.lugre_damping_s_per_m
    c[_k.C_SIGMA2] = p.lugre_viscous_s_per_m
    c[_k.C_LOAD_DIST] = p.load_distribution_per_m
    c[_k.C_NORMAL_LOAD] = p.normal_load_n
    c[_k.C_MASS] = p.mass_kg
    c[_k.C_ROLLING] = p.rolling_resistance_s_per_m
    c[_k.C_GRAVITY] = p.gravity_mps2
    c[_k.C_DRAG] = p.air_drag_kg_per_m
    c[_k.C_INERTIA] = p.wheel_inertia_kgm2
    return c


_CONSTANTS: dict[tuple[int, int], tuple[EkfConfig, QuarterVehicleParams, np.ndarray]] = {}
"""The kernels' constants per (configuration, parameters) object: hashing the two frozen
dataclasses on every step would cost more than the step's arithmetic. The entries hold
their keys' objects, so no id is reused while cached."""


def _constants(cfg: EkfConfig, p: QuarterVehicleParams) -> np.ndarray:
    """Every constant the kernels need, of the model and of the filter."""
    key = (id(cfg), id(p))
    hit = _CONSTANTS.get(key)
    if hit is not None and hit[0] is cfg and hit[1] is p:
        return hit[2]
    if len(_CONSTANTS) >= 64:
        _CONSTANTS.clear()
    c = _make_constants(cfg, p)
    _CONSTANTS[key] = (cfg, p, c)
    return c


def _make_constants(cfg: EkfConfig, p: QuarterVehicleParams) -> np.ndarray:
    c = _model_constants(p)
    lo, hi = cfg.stribeck_range_mps
    c[_k.C_PERIOD] = cfg.period_s
    c[_k.C_SUBSTEPS] = cfg.substeps
    c[_k.C_VAR_V] = cfg.speed_sigma_mps**2
    c[_k.C_VAR_W] = cfg.wheel_sigma_radps**2
    c[_k.C_LOG_XI_LO], c[_k.C_LOG_XI_HI] = (math.log(a) for a in cfg.xi_range)
    c[_k.C_VS_LO], c[_k.C_VS_HI] = 0.5 * lo, 2.0 * hi
    c[_k.C_CHALLENGER_LLR] = cfg.challenger_llr
    c[_k.C_CHALLENGER_S] = cfg.challenger_s
    c[_k.C_CHANGE_RATE] = cfg.change_rate_per_s
    c[_k.C_DOUBT] = cfg.change_doubt
    c[_k.C_INFLATION] = cfg.inflation
    c[_k.C_FLOOR] = cfg.model_error_floor
    c[_k.C_CHALLENGER_DOUBT] = cfg.challenger_doubt
    c[_k.C_VALID_HALF_WIDTH] = cfg.valid_half_width
    c[_k.C_XI_LO], c[_k.C_XI_HI] = cfg.xi_range
    c[_k.C_CHALLENGER_SD] = cfg.challenger_log_xi_sd
    c[_k.C_Z90] = Z90
    c[_k.C_STALE] = STALE_VARIANCE
    c[_k.C_CONFIRM_WIDTH] = cfg.confirm_half_width
    q = np.zeros((2, N_STATES))
    q[:, V] = cfg.speed_walk_mps2**2
    q[:, W] = (cfg.torque_walk / p.wheel_inertia_kgm2) ** 2
    q[:, Z] = cfg.bristle_walk_mps**2
    q[:, LOG_XI] = (cfg.log_xi_walk**2, cfg.challenger_log_xi_walk**2)
    q[:, DRAG] = cfg.drag_walk**2
    c[_k.C_Q : _k.C_Q + 12] = q.ravel()
    c[_k.C_FD : _k.C_FD + N_STATES] = FD_STEPS
    c.flags.writeable = False
    return c


def initial_state(
    cfg: EkfConfig, p: QuarterVehicleParams, v_mps: ArrayLike, wr_radps: ArrayLike, tb_nm: ArrayLike
) -> EkfState:
    """The filters at their first measurements (scalars for one trace, or (B,) arrays):
    speeds measured, no deflection, priors."""
    v, w, tb = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(a, float)) for a in (v_mps, wr_radps, tb_nm))
    )
    b = v.shape[0]
    c = _constants(cfg, p)
    lo, hi = cfg.stribeck_range_mps
    x = np.zeros((2, b, N_STATES))
    x[0, :, LOG_XI] = math.log(cfg.xi_start)
    x[0, :, STRIBECK] = min(max(p.stribeck_velocity_mps, lo), hi)
    spread = max(hi - lo, 1e-6 * hi) / math.sqrt(12.0)
    sd = [10.0, 10.0, 1e-4, cfg.log_xi_start_sd, cfg.drag_prior_sd_kg_per_m, spread]
    cov = np.zeros((2, b, N_STATES, N_STATES))
    cov[0] = np.diag(np.square(sd))
    for k in range(b):
        _k.update_one(x[0, k], cov[0, k], v[k], w[k], c[_k.C_VAR_V], c[_k.C_VAR_W], c)
        _k.fresh_xi(x[0, k], cov[0, k], x[1, k], cov[1, k], c)
    age = np.zeros(b, dtype=np.int64)
    return EkfState(Filter(x, cov), np.zeros(b), age, np.zeros(b), tb.copy())


def step(
    state: EkfState,
    v_mps: ArrayLike,
    wr_radps: ArrayLike,
    tb_nm: ArrayLike,
    cfg: EkfConfig,
    p: QuarterVehicleParams,
    fresh_v: ArrayLike | None = None,
    fresh_w: ArrayLike | None = None,
) -> tuple[EkfState, EkfOutput]:
    """Advance every trace by one period with the measurements at its end; ``fresh_v`` and
    ``fresh_w`` say which speeds are new samples (default: all). The state given is left
    as it was."""
    shape = state.tb_nm.shape
    v, w, tb = (_batch(a, shape, float) for a in (v_mps, wr_radps, tb_nm))
    fv, fw = (_batch(True if a is None else a, shape, bool) for a in (fresh_v, fresh_w))
    x, cov = state.bank.x.copy(), state.bank.p.copy()
    llr, age, odds, tb_prev = (a.copy() for a in (state.llr, state.age, state.odds, state.tb_nm))
    c = _constants(cfg, p)
    _k.step(x, cov, llr, age, odds, tb_prev, v, w, tb, fv, fw, c)
    new = EkfState(Filter(x, cov), llr, age, odds, tb_prev)
    return new, _output(new, c)


def warm_up(cfg: EkfConfig, p: QuarterVehicleParams) -> None:
    """Run every kernel once, so that a compiled one is ready before a loop's first period
    (a first call compiles it, or loads it from Numba's cache: a few seconds, or a tenth)."""
    state = initial_state(cfg, p, 20.0, 20.0 / p.wheel_radius_m, 0.0)
    step(state, 20.0, 20.0 / p.wheel_radius_m, 10.0, cfg, p)
    transition(state.bank.x[0, 0], 10.0, cfg.period_s, p)
    change_odds(np.zeros(1), np.zeros(1), np.zeros(1), cfg)


def _batch(a: ArrayLike, shape: tuple[int, ...], dtype: type) -> np.ndarray:
    """An input as a contiguous array of the batch's shape and type (one kernel signature)."""
    if isinstance(a, (float, int, bool, np.bool_)):
        return np.full(shape, a, dtype)
    arr: np.ndarray = np.asarray(a, dtype)
    if arr.shape != shape:
        arr = np.broadcast_to(arr, shape)
    return np.ascontiguousarray(arr)


def change_odds(prior: np.ndarray, llr: np.ndarray, age: np.ndarray, cfg: EkfConfig) -> np.ndarray:
    """Posterior odds that xi is no longer the filter's: the prior odds when the challenger
    started, plus the chance of a change since, times the challenger's likelihood ratio
    (held inside [1e-9, 1e9])."""
    c = np.zeros(_k.N_CONSTANTS)
    c[_k.C_CHANGE_RATE] = cfg.change_rate_per_s
    c[_k.C_PERIOD] = cfg.period_s
    args = np.broadcast_arrays(*(np.asarray(a, float) for a in (prior, llr, age)))
    flat = (a.ravel() for a in args)
    return np.array([_k.change_odds(a, b, n, c) for a, b, n in zip(*flat, strict=True)])


def _output(state: EkfState, c: np.ndarray) -> EkfOutput:
    """The published estimates of the filters; ``c``: the kernels' constants."""
    b = state.tb_nm.shape[0]
    out = np.empty((6, b))
    valid = np.empty(b, dtype=bool)
    x, cov = state.bank
    _k.output(x, cov, state.llr, state.age, state.odds, c, out, valid)
    xi, lo, hi, sd, vr, mu = out
    return EkfOutput(xi, lo, hi, sd, valid, vr, mu)


def run(
    cfg: EkfConfig,
    p: QuarterVehicleParams,
    v_mps: np.ndarray,
    wr_radps: np.ndarray,
    tb_nm: np.ndarray,
) -> dict[str, np.ndarray]:
    """The filter over sampled records, one trace (shape (T,)) or a batch (shape (B, T)):
    xi, its band, validity and the slip, per sample, in the records' shape."""
    v, w, tb = (np.atleast_2d(np.asarray(a, float)) for a in (v_mps, wr_radps, tb_nm))
    n = v.shape[1]
    keys = ("xi", "xi_lo", "xi_hi", "rel_std", "vr")
    cols = {k: np.zeros(v.shape) for k in keys}
    valid = np.zeros(v.shape, dtype=bool)
    state = initial_state(cfg, p, v[:, 0], w[:, 0], tb[:, 0])
    out = _output(state, _constants(cfg, p))
    for k in range(n):
        if k > 0:
            state, out = step(state, v[:, k], w[:, k], tb[:, k], cfg, p)
        for key, value in zip(
            keys, (out.xi, out.xi_lo, out.xi_hi, out.rel_std, out.vr_mps), strict=True
        ):
            cols[key][:, k] = value
        valid[:, k] = out.valid
    result = {**cols, "valid": valid}
    if np.ndim(v_mps) == 1:
        return {key: value[0] for key, value in result.items()}
    return result
