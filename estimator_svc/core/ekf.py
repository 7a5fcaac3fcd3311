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
likelihood. The published band is the filter's xi variance times `band_inflation`: the
linearisation of a filter that pins xi to a few percent from millimetres per second of
slip is itself a few percent wrong, and the bench measures the factor
(``python bench/random_accuracy.py --estimator ekf``).

It is an evaluation back-end: the bench runs it; the service does not yet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .model import stribeck
from .params import QuarterVehicleParams

V, W, Z, LOG_XI, DRAG, STRIBECK = range(6)
N_STATES = 6
FD_STEPS = np.array([1e-5, 1e-5, 1e-8, 1e-4, 1e-4, 1e-3])
"""Finite-difference steps of the Jacobian, per state (m/s, rad/s, m, -, kg/m, m/s)."""
Z90 = 1.6448536269514722
"""Two-sided 90% quantile of the standard normal."""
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
    torque_walk_nm : float
        Unmodelled torque on the wheel, white [N m per sqrt(s)].
    bristle_walk_mps : float
        Unmodelled bristle rate, white [m/s per sqrt(s)].
    log_xi_walk : float
        Random walk of ln xi [1 / sqrt(s)].
    xi_start, log_xi_start_sd : float
        Prior of xi: its value and the standard deviation of its log.
    drag_prior_sd_kg_per_m, drag_walk : float
        Prior standard deviation of the air drag about the configured value, and its walk.
    stribeck_range_mps : tuple of float
        Where the tyre's Stribeck velocity may lie: the prior is uniform's mean and spread.
    challenger_s : float
        Life of a challenger with xi's uncertainty reset [s].
    challenger_llr : float
        Log-likelihood lead over the filter at which a challenger replaces it.
    challenger_log_xi_walk : float
        Random walk of ln xi in the challenger [1 / sqrt(s)]: agile, so that a change of
        surface moves its xi rather than its speed.
    challenger_doubt : float
        The estimate is not valid while the challenger's xi lies more than this many
        half-bands from it.
    band_inflation : float
        Factor on xi's standard deviation in the published band.
    valid_half_width : float
        The estimate is valid while its 90% band is within this fraction of xi.
    """

    period_s: float
    speed_sigma_mps: float
    wheel_sigma_radps: float
    speed_walk_mps2: float = 5e-4
    torque_walk_nm: float = 0.1
    bristle_walk_mps: float = 1e-6
    log_xi_walk: float = 0.02
    xi_start: float = 3.0
    log_xi_start_sd: float = 1.0
    drag_prior_sd_kg_per_m: float = 0.03
    drag_walk: float = 1e-4
    stribeck_range_mps: tuple[float, float] = (5.0, 15.0)
    challenger_s: float = 0.3
    challenger_llr: float = 4.0
    challenger_log_xi_walk: float = 0.5
    challenger_doubt: float = 1.0
    band_inflation: float = 2.0
    valid_half_width: float = 0.165

    def __post_init__(self) -> None:
        for name in ("period_s", "speed_sigma_mps", "wheel_sigma_radps", "band_inflation"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ekf {name} must be finite and > 0, got {value!r}")
        lo, hi = self.stribeck_range_mps
        if not 0.0 < lo <= hi:
            raise ValueError(f"ekf stribeck_range_mps must be 0 < lo <= hi, got {lo!r}, {hi!r}")

    @property
    def substeps(self) -> int:
        """Model steps per period."""
        return max(1, math.ceil(self.period_s / MAX_INTERNAL_STEP_S - 1e-9))


class Filter(NamedTuple):
    """Mean and covariance of the state."""

    x: np.ndarray
    p: np.ndarray


class EkfState(NamedTuple):
    """The filter, its challenger, and the last inputs."""

    main: Filter
    challenger: Filter | None
    llr: float
    """The challenger's log-likelihood lead over the filter since it started."""
    age: int
    """Periods since the challenger started."""
    tb_nm: float
    """Brake torque at the last measurement [N m]."""


class EkfOutput(NamedTuple):
    """One period's estimate."""

    xi: float
    xi_lo: float
    xi_hi: float
    rel_std: float
    """Published standard deviation of xi, relative (inflated) [-]."""
    valid: bool
    vr_mps: float
    mu: float


def transition(x: np.ndarray, tb_nm: float, h: float, p: QuarterVehicleParams) -> np.ndarray:
    """The rigid-wheel LuGre model over one step h with the brake torque held.

    The bristle state is advanced exactly with the slip and wheel speed frozen (it is
    linear in z then); v and w by one explicit step with the step's mean force.
    """
    v, w, z, log_xi, drag, vs = x
    xi = math.exp(log_xi)
    r = p.wheel_radius_m
    vr = v - r * w
    vr_abs = abs(vr)
    level = stribeck(vr_abs, p, max(vs, 1e-3))
    rate = p.lugre_stiffness_per_m * xi * vr_abs / level + p.load_distribution_per_m * r * abs(w)
    if rate * h > 1e-9:
        z_eq = vr / rate
        z1 = z_eq + (z - z_eq) * math.exp(-rate * h)
    else:
        z1 = z + h * vr
    z_rate = (z1 - z) / h
    fx = p.normal_load_n * (
        p.lugre_stiffness_per_m * 0.5 * (z + z1)
        + p.lugre_damping_s_per_m * z_rate
        + p.lugre_viscous_s_per_m * vr
    )
    m = p.mass_kg
    resist = (
        p.air_drag_kg_per_m + drag
    ) * v * v + p.rolling_resistance_s_per_m * m * p.gravity_mps2 * v
    v1 = v + h * (-fx - resist) / m
    w1 = w + h * (r * fx - tb_nm) / p.wheel_inertia_kgm2
    return np.array([v1, w1, z1, log_xi, drag, vs])


def _jacobian(
    x: np.ndarray, tb_nm: float, h: float, p: QuarterVehicleParams
) -> tuple[np.ndarray, np.ndarray]:
    f0 = transition(x, tb_nm, h, p)
    jac = np.empty((N_STATES, N_STATES))
    for i in range(N_STATES):
        xp = x.copy()
        xp[i] += FD_STEPS[i]
        jac[:, i] = (transition(xp, tb_nm, h, p) - f0) / FD_STEPS[i]
    return f0, jac


_H = np.zeros((2, N_STATES))
_H[0, V] = 1.0
_H[1, W] = 1.0


def _process_noise(
    cfg: EkfConfig, p: QuarterVehicleParams, h: float, log_xi_walk: float
) -> np.ndarray:
    q = np.zeros(N_STATES)
    q[V] = cfg.speed_walk_mps2**2
    q[W] = (cfg.torque_walk_nm / p.wheel_inertia_kgm2) ** 2
    q[Z] = cfg.bristle_walk_mps**2
    q[LOG_XI] = log_xi_walk**2
    q[DRAG] = cfg.drag_walk**2
    return np.diag(q * h)


def _advance(
    f: Filter,
    v_mps: float,
    wr_radps: float,
    tb_prev: float,
    tb_now: float,
    cfg: EkfConfig,
    p: QuarterVehicleParams,
    log_xi_walk: float,
) -> tuple[Filter, float]:
    """Predict over one period (sub-stepped, torque ramping) and update on (v, w); returns
    the filter and the measurement's log likelihood."""
    n = cfg.substeps
    h = cfg.period_s / n
    q = _process_noise(cfg, p, h, log_xi_walk)
    x, cov = f.x, f.p
    for j in range(n):
        tb = tb_prev + (j + 0.5) / n * (tb_now - tb_prev)
        x, jac = _jacobian(x, tb, h, p)
        cov = jac @ cov @ jac.T + q
    return _update(Filter(x, cov), v_mps, wr_radps, cfg, p)


def _update(
    f: Filter, v_mps: float, wr_radps: float, cfg: EkfConfig, p: QuarterVehicleParams
) -> tuple[Filter, float]:
    r = np.diag([cfg.speed_sigma_mps**2, cfg.wheel_sigma_radps**2])
    s = _H @ f.p @ _H.T + r
    s_inv = np.linalg.inv(s)
    innov = np.array([v_mps, wr_radps]) - _H @ f.x
    gain = f.p @ _H.T @ s_inv
    x = f.x + gain @ innov
    cov = (np.eye(N_STATES) - gain @ _H) @ f.p
    cov = 0.5 * (cov + cov.T)
    lo, hi = cfg.stribeck_range_mps
    x[STRIBECK] = min(max(x[STRIBECK], 0.5 * lo), 2.0 * hi)
    ll = -0.5 * float(innov @ s_inv @ innov) - 0.5 * math.log(float(np.linalg.det(s)))
    return Filter(x, cov), ll


def initial_state(
    cfg: EkfConfig, p: QuarterVehicleParams, v_mps: float, wr_radps: float, tb_nm: float
) -> EkfState:
    """The filter at its first measurement: speeds measured, no deflection, priors."""
    lo, hi = cfg.stribeck_range_mps
    x = np.array([0.0, 0.0, 0.0, math.log(cfg.xi_start), 0.0, 0.5 * (lo + hi)])
    spread = max(hi - lo, 1e-6 * hi) / math.sqrt(12.0)
    cov = np.diag(
        [
            10.0**2,
            10.0**2,
            1e-4**2,
            cfg.log_xi_start_sd**2,
            cfg.drag_prior_sd_kg_per_m**2,
            spread**2,
        ]
    )
    main, _ = _update(Filter(x, cov), v_mps, wr_radps, cfg, p)
    return EkfState(main=main, challenger=None, llr=0.0, age=0, tb_nm=tb_nm)


def _fresh_xi(f: Filter, cfg: EkfConfig) -> Filter:
    cov = f.p.copy()
    cov[LOG_XI, :] = 0.0
    cov[:, LOG_XI] = 0.0
    cov[LOG_XI, LOG_XI] = cfg.log_xi_start_sd**2
    return Filter(f.x.copy(), cov)


def step(
    state: EkfState,
    v_mps: float,
    wr_radps: float,
    tb_nm: float,
    cfg: EkfConfig,
    p: QuarterVehicleParams,
) -> tuple[EkfState, EkfOutput]:
    """Advance by one period with the measurements at its end."""
    main, ll = _advance(state.main, v_mps, wr_radps, state.tb_nm, tb_nm, cfg, p, cfg.log_xi_walk)
    challenger, llr, age = state.challenger, state.llr, state.age
    if challenger is not None:
        challenger, cll = _advance(
            challenger, v_mps, wr_radps, state.tb_nm, tb_nm, cfg, p, cfg.challenger_log_xi_walk
        )
        llr += cll - ll
        age += 1
        if llr > cfg.challenger_llr:
            main, challenger = challenger, None
        elif age * cfg.period_s >= cfg.challenger_s:
            challenger = None
    if challenger is None:
        challenger, llr, age = _fresh_xi(main, cfg), 0.0, 0
    new = EkfState(main=main, challenger=challenger, llr=llr, age=age, tb_nm=tb_nm)
    return new, _output(main, cfg, p, challenger)


def _output(
    f: Filter, cfg: EkfConfig, p: QuarterVehicleParams, challenger: Filter | None = None
) -> EkfOutput:
    log_xi = float(f.x[LOG_XI])
    sd = cfg.band_inflation * math.sqrt(max(float(f.p[LOG_XI, LOG_XI]), 0.0))
    xi = math.exp(log_xi)
    lo = math.exp(log_xi - Z90 * sd)
    hi = math.exp(log_xi + Z90 * sd)
    vr = float(f.x[V] - p.wheel_radius_m * f.x[W])
    level = stribeck(vr, p, max(float(f.x[STRIBECK]), 1e-3))
    valid = 0.5 * (hi - lo) / xi <= cfg.valid_half_width
    if challenger is not None:
        # The agile challenger follows a change of surface within milliseconds; until it
        # has won, a challenger far outside the band says the band may no longer hold.
        gap = abs(float(challenger.x[LOG_XI]) - log_xi)
        valid = valid and gap <= cfg.challenger_doubt * Z90 * sd
    return EkfOutput(xi, lo, hi, sd, bool(valid), vr, level / xi)


def run(
    cfg: EkfConfig,
    p: QuarterVehicleParams,
    v_mps: np.ndarray,
    wr_radps: np.ndarray,
    tb_nm: np.ndarray,
) -> dict[str, np.ndarray]:
    """The filter over a sampled record: xi, its band, validity and the slip, per sample."""
    n = len(v_mps)
    cols = {k: np.zeros(n) for k in ("xi", "xi_lo", "xi_hi", "rel_std", "vr")}
    valid = np.zeros(n, dtype=bool)
    state = initial_state(cfg, p, float(v_mps[0]), float(wr_radps[0]), float(tb_nm[0]))
    out = _output(state.main, cfg, p)
    for k in range(n):
        if k > 0:
            state, out = step(state, float(v_mps[k]), float(wr_radps[k]), float(tb_nm[k]), cfg, p)
        cols["xi"][k], cols["xi_lo"][k], cols["xi_hi"][k] = out.xi, out.xi_lo, out.xi_hi
        cols["rel_std"][k], cols["vr"][k] = out.rel_std, out.vr_mps
        valid[k] = out.valid
    return {**cols, "valid": valid}
