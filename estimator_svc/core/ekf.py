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

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from .model import stribeck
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


def transition(x: np.ndarray, tb_nm: ArrayLike, h: float, p: QuarterVehicleParams) -> np.ndarray:
    """The rigid-wheel LuGre model over one step h with the brake torque held.

    ``x`` has shape (..., 6) and ``tb_nm`` broadcasts against ``x[..., 0]``. The bristle
    state is advanced exactly with the slip and wheel speed frozen (it is linear in z
    then); v and w by one explicit step with the step's mean force.
    """
    v, w, z, log_xi, drag, vs = (x[..., i] for i in range(N_STATES))
    r = p.wheel_radius_m
    vr = v - r * w
    vr_abs = np.abs(vr)
    level = stribeck(vr_abs, p, np.maximum(vs, 1e-3))
    rate = p.lugre_stiffness_per_m * np.exp(log_xi) * vr_abs / level
    rate = rate + p.load_distribution_per_m * r * np.abs(w)
    # z' = vr - rate z over h: z1 = z + (vr - rate z) phi, phi = (1 - e^(-rate h)) / rate,
    # which tends to h as the rate vanishes.
    decay = -np.expm1(-rate * h)
    phi = np.where(rate * h > 1e-12, decay / np.maximum(rate, 1e-300), h)
    z1 = z + (vr - rate * z) * phi
    z_rate = (z1 - z) / h
    fx = p.normal_load_n * (
        p.lugre_stiffness_per_m * 0.5 * (z + z1)
        + p.lugre_damping_s_per_m * z_rate
        + p.lugre_viscous_s_per_m * vr
    )
    m = p.mass_kg
    resist = (p.air_drag_kg_per_m + drag) * v * v
    resist = resist + p.rolling_resistance_s_per_m * m * p.gravity_mps2 * v
    v1 = v + h * (-fx - resist) / m
    w1 = w + h * (r * fx - tb_nm) / p.wheel_inertia_kgm2
    out = np.empty_like(x)
    for i, value in enumerate((v1, w1, z1, log_xi, drag, vs)):
        out[..., i] = value
    return out


STALE_VARIANCE = 1e12
"""Variance given to a held measurement, so that it carries no information."""

_PERTURB = np.vstack([np.zeros(N_STATES), np.diag(FD_STEPS)])
"""The base state and one finite-difference step per state, as rows."""


def _jacobian(
    x: np.ndarray, tb_nm: np.ndarray, h: float, p: QuarterVehicleParams
) -> tuple[np.ndarray, np.ndarray]:
    """The step and its Jacobian for every filter at once, by forward differences."""
    f = transition(x[..., None, :] + _PERTURB, tb_nm[..., None], h, p)
    jac = np.swapaxes((f[..., 1:, :] - f[..., :1, :]) / FD_STEPS[:, None], -1, -2)
    return f[..., 0, :], jac


@functools.lru_cache(maxsize=16)
def _process_noise(cfg: EkfConfig, p: QuarterVehicleParams, h: float) -> np.ndarray:
    """Process noise per model step of the filter and of the challenger, shape (2, 1, 6, 6)."""
    q = np.zeros((2, N_STATES))
    q[:, V] = cfg.speed_walk_mps2**2
    q[:, W] = (cfg.torque_walk / p.wheel_inertia_kgm2) ** 2
    q[:, Z] = cfg.bristle_walk_mps**2
    q[:, LOG_XI] = (cfg.log_xi_walk**2, cfg.challenger_log_xi_walk**2)
    q[:, DRAG] = cfg.drag_walk**2
    return (q[:, None, :, None] * np.eye(N_STATES)) * h


def _predict(
    f: Filter, tb_prev: np.ndarray, tb_now: np.ndarray, cfg: EkfConfig, p: QuarterVehicleParams
) -> Filter:
    """Every filter over one period, sub-stepped on the torque ramping between samples."""
    n = cfg.substeps
    h = cfg.period_s / n
    q = _process_noise(cfg, p, h)
    x, cov = f.x, f.p
    for j in range(n):
        tb = tb_prev + (j + 0.5) / n * (tb_now - tb_prev)
        x, jac = _jacobian(x, np.broadcast_to(tb, x.shape[:-1]), h, p)
        cov = jac @ cov @ np.swapaxes(jac, -1, -2) + q
    return Filter(x, cov)


def _update(
    f: Filter,
    v_mps: np.ndarray,
    wr_radps: np.ndarray,
    cfg: EkfConfig,
    fresh_v: np.ndarray | bool = True,
    fresh_w: np.ndarray | bool = True,
) -> tuple[Filter, np.ndarray]:
    """The measurement update on (v, w), which the state holds as its first two entries;
    returns the filters and the measurements' log likelihoods. A measurement that is not
    fresh (a held sample) is left out: its variance is made too large to count."""
    s = f.p[..., :2, :2].copy()
    s[..., 0, 0] += np.where(fresh_v, cfg.speed_sigma_mps**2, STALE_VARIANCE)
    s[..., 1, 1] += np.where(fresh_w, cfg.wheel_sigma_radps**2, STALE_VARIANCE)
    det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
    s_inv = np.stack([s[..., 1, 1], -s[..., 0, 1], -s[..., 1, 0], s[..., 0, 0]], axis=-1)
    s_inv = s_inv.reshape(s.shape) / det[..., None, None]
    innov = np.stack([v_mps - f.x[..., V], wr_radps - f.x[..., W]], axis=-1)
    gain = f.p[..., :, :2] @ s_inv
    x = f.x + (gain @ innov[..., None])[..., 0]
    cov = f.p - gain @ f.p[..., :2, :]
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    lo, hi = cfg.stribeck_range_mps
    x[..., STRIBECK] = np.clip(x[..., STRIBECK], 0.5 * lo, 2.0 * hi)
    x[..., LOG_XI] = np.clip(x[..., LOG_XI], *_LOG_XI_RANGE(cfg.xi_range))
    ll = -0.5 * np.einsum("...i,...ij,...j->...", innov, s_inv, innov) - 0.5 * np.log(det)
    return Filter(x, cov), ll


@functools.lru_cache(maxsize=4)
def _LOG_XI_RANGE(xi_range: tuple[float, float]) -> tuple[float, float]:  # noqa: N802
    return math.log(xi_range[0]), math.log(xi_range[1])


def _fresh_xi(f: Filter, cfg: EkfConfig) -> Filter:
    """The filters with xi's uncertainty reset to its prior and its correlations cut."""
    cov = f.p.copy()
    cov[..., LOG_XI, :] = 0.0
    cov[..., :, LOG_XI] = 0.0
    cov[..., LOG_XI, LOG_XI] = cfg.challenger_log_xi_sd**2
    return Filter(f.x.copy(), cov)


def initial_state(
    cfg: EkfConfig, p: QuarterVehicleParams, v_mps: ArrayLike, wr_radps: ArrayLike, tb_nm: ArrayLike
) -> EkfState:
    """The filters at their first measurements (scalars for one trace, or (B,) arrays):
    speeds measured, no deflection, priors."""
    v, w, tb = np.broadcast_arrays(
        *(np.atleast_1d(np.asarray(a, float)) for a in (v_mps, wr_radps, tb_nm))
    )
    b = v.shape[0]
    lo, hi = cfg.stribeck_range_mps
    x = np.zeros((b, N_STATES))
    x[:, LOG_XI] = math.log(cfg.xi_start)
    x[:, STRIBECK] = min(max(p.stribeck_velocity_mps, lo), hi)
    spread = max(hi - lo, 1e-6 * hi) / math.sqrt(12.0)
    sd = [10.0, 10.0, 1e-4, cfg.log_xi_start_sd, cfg.drag_prior_sd_kg_per_m, spread]
    cov = np.broadcast_to(np.diag(np.square(sd)), (b, N_STATES, N_STATES))
    main, _ = _update(Filter(x, cov.copy()), v, w, cfg)
    challenger = _fresh_xi(main, cfg)
    bank = Filter(np.stack([main.x, challenger.x]), np.stack([main.p, challenger.p]))
    return EkfState(bank, np.zeros(b), np.zeros(b, dtype=int), np.zeros(b), tb.copy())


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
    ``fresh_w`` say which speeds are new samples (default: all)."""
    v, w, tb = (
        np.broadcast_to(np.asarray(a, float), state.tb_nm.shape) for a in (v_mps, wr_radps, tb_nm)
    )
    bank = _predict(state.bank, state.tb_nm, tb, cfg, p)
    fv = True if fresh_v is None else np.asarray(fresh_v, bool)
    fw = True if fresh_w is None else np.asarray(fresh_w, bool)
    bank, ll = _update(bank, v, w, cfg, fv, fw)
    x, cov = bank  # new arrays: changed in place below
    llr = state.llr + ll[1] - ll[0]
    age = state.age + 1
    wins = llr > cfg.challenger_llr
    if wins.any():
        x[0, wins] = x[1, wins]
        cov[0, wins] = cov[1, wins]
    restart = wins | (age * cfg.period_s >= cfg.challenger_s - 1e-12)
    odds = change_odds(state.odds, llr, age, cfg)
    # The odds a challenger ends with are the next one's prior; after a win, the odds that
    # the new filter's xi is the wrong one.
    odds_next = np.where(wins, 1.0 / odds, odds)
    odds_next = np.where(restart, odds_next, state.odds)
    if restart.any():
        fresh = _fresh_xi(Filter(x[0, restart], cov[0, restart]), cfg)
        x[1, restart] = fresh.x
        cov[1, restart] = fresh.p
        llr = np.where(restart, 0.0, llr)
        age = np.where(restart, 0, age)
    new = EkfState(Filter(x, cov), llr, age, odds_next, tb.copy())
    return new, _output(new, cfg, p)


ODDS_RANGE = (1e-9, 1e9)


def change_odds(prior: np.ndarray, llr: np.ndarray, age: np.ndarray, cfg: EkfConfig) -> np.ndarray:
    """Posterior odds that xi is no longer the filter's: the prior odds when the challenger
    started, plus the chance of a change since, times the challenger's likelihood ratio."""
    lead = np.exp(np.clip(llr, -50.0, 50.0))
    odds = (prior + cfg.change_rate_per_s * age * cfg.period_s) * lead
    return np.clip(odds, *ODDS_RANGE)


def _output(state: EkfState, cfg: EkfConfig, p: QuarterVehicleParams) -> EkfOutput:
    x, cov = state.bank.x, state.bank.p
    log_xi = x[0, :, LOG_XI]
    sd = np.sqrt(
        cfg.inflation**2 * np.maximum(cov[0, :, LOG_XI, LOG_XI], 0.0) + cfg.model_error_floor**2
    )
    xi = np.exp(log_xi)
    lo = np.exp(log_xi - Z90 * sd)
    hi = np.exp(log_xi + Z90 * sd)
    vr = x[0, :, V] - p.wheel_radius_m * x[0, :, W]
    level = stribeck(vr, p, np.maximum(x[0, :, STRIBECK], 1e-3))
    # The agile challenger follows a change of surface within milliseconds; until it has
    # won, a challenger far outside the band says the band may no longer hold.
    gap = np.abs(x[1, :, LOG_XI] - log_xi)
    odds = change_odds(state.odds, state.llr, state.age, cfg)
    doubt = cfg.change_doubt / (1.0 - cfg.change_doubt) if cfg.change_doubt < 1.0 else math.inf
    # xi held at an end of its range is the range's, not the data's.
    xi_lo, xi_hi = cfg.xi_range
    valid = (
        (xi > xi_lo * (1.0 + 1e-9))
        & (xi < xi_hi * (1.0 - 1e-9))
        & (0.5 * (hi - lo) / xi <= cfg.valid_half_width)
        & (gap <= cfg.challenger_doubt * Z90 * sd)
        & (odds <= doubt)
    )
    return EkfOutput(xi, lo, hi, sd, valid, vr, level / xi)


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
    out = _output(state, cfg, p)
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
