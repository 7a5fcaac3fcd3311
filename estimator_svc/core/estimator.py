"""The friction estimator: HOSM observer front end plus xi recovery.

This is the unit the service, the playback tool and the benchmark run. It is
pure: ``step(state, measurement, estimator) -> (state, output)``, with no
clock, no I/O, and the same code for one corner (floats) and a batch of
independent traces (arrays of shape (N,)).

Besides the observer and the recovery it tracks whether the observer has
converged ("settled": the sliding error and the mean innovation of the
reduced-order observer are both small) and re-acquires a gross error of the
reduced-order states (for example a wrong initial speed) by correcting the
f3-free coordinate at once, the way an estimator is re-initialised from its
measurements.

Two refinements use the measured noise of the other output (v when sliding on the wheel
speed, the wheel speed when sliding on v):

* Its variance is tracked from new samples: half the mean square of its first differences
  (a difference of exactly zero is a held value, not a sample; a braking car's drift over
  one period is negligible against the noise), the cumulative mean until its gain 1 / n
  falls to that of a running mean over `recovery.NOISE_ESTIMATE_TIME_S`, that running mean
  from then on. The declared noise is a design bound and real noise wanders below it, so
  the slow error's declared variance is kept (factor 1) unless the measured variance times
  `OTHER_NOISE_MARGIN` is smaller, and not before `OTHER_NOISE_MIN_SAMPLES` samples; the
  factor never falls below `SLOW_SCALE_FLOOR`, which leaves room for model error. The corner
  model's speed is an estimate given with its own error, so there the declared noise holds.
* Where that factor f is below 1, the reduced-order estimate is corrected faster after
  start-up or a re-acquisition: the design's gain L is the steady Kalman gain for the
  declared noise (it removes the fraction g = p_ss / sigma_o^2 of the slow error per
  sample); a scalar Kalman filter on the slow error with every variance scaled by f has
  gain k = P / (P + f sigma_o^2) >= g, and the state moves by the difference along the
  re-acquisition direction. The process noise is scaled alike, so k falls back to g at the
  steady state (the paper's 5 m/s start offset converges sooner than the fixed gain's
  0.17 s at 1 kHz or 0.54 s at 100 Hz). At f = 1 nothing changes.

The arithmetic of a period (these, the observer step and the recovery) is
`_observer_kernel.period`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from . import _num, ekf
from . import _observer_kernel as _k
from . import observer as obs
from . import recovery as rec
from .design import (
    NOMINAL_WHEEL_SPEED_RADPS,
    GainSchedule,
    NoiseSpec,
    ObserverDesign,
    SlidingOutput,
    build_design,
    default_gain_schedule,
)
from .model import ModelKind, rigid_twist_rad
from .params import QuarterVehicleParams
from .sta import STA_C1, STA_C2


class EstimatorKind(enum.Enum):
    """The estimators the project ships, by their command-line names."""

    IMPLICIT_STA = "implicit-sta"
    EXPLICIT_STA = "explicit-sta"
    SMO_LPF = "smo-lpf"


FRONT_END = {
    EstimatorKind.IMPLICIT_STA: _k.FRONT_IMPLICIT,
    EstimatorKind.EXPLICIT_STA: _k.FRONT_EXPLICIT,
    EstimatorKind.SMO_LPF: _k.FRONT_SMO,
}
"""The injection law of each kind (`observer`), as the kernel's code of it."""

TESTED_RATES_HZ = (100.0, 1000.0)
"""The lowest and highest observer rates at which the published band is tested
(``python bench/random_accuracy.py`` scores 100, 200 and 1000 Hz); the service and
``simulate`` refuse any other."""

SMO_LPF_CUTOFF_HZ = 10.0
"""Cut-off of the 5th-order Butterworth low-pass on the first-order SMO's injection [Hz]."""

SMO_LPF_ORDER = 5


@dataclass(frozen=True)
class EstimatorConfig:
    """Everything that defines one estimator.

    Parameters
    ----------
    kind : EstimatorKind
        Injection law and recovery pairing.
    period_s : float
        Observer period [s].
    model : ModelKind
        Observer model structure.
    sliding : SlidingOutput
        Output the sliding mode acts on.
    noise : NoiseSpec
        Sensor and model noise the design assumes.
    schedule : GainSchedule
        STA gain schedule.
    recovery : RecoveryConfig
        xi recovery tuning; the SMO baseline always uses the pointwise recovery.
    joint : ekf.EkfConfig or None
        With a configuration, the joint extended Kalman filter (`ekf`) runs beside the
        observer on the same measurements, and the published xi is the observer's where
        it is valid, else the joint filter's; where their bands exclude each other, neither
        is valid (`fuse`). Without, the observer's recovery alone.
    max_internal_step_s : float
        Longest internal observer step [s]. A longer period is split into equal
        sub-steps on measurements interpolated linearly between the period's two
        samples (both known when the period ends, so no latency is added): the
        injection is held over a sub-step, not over the whole period, which
        removes the first-order bias of a held injection on a fast slip ramp.
    """

    kind: EstimatorKind
    period_s: float
    model: ModelKind
    sliding: SlidingOutput
    noise: NoiseSpec
    schedule: GainSchedule
    recovery: rec.RecoveryConfig
    max_internal_step_s: float = 1e-3
    joint: ekf.EkfConfig | None = None

    def __post_init__(self) -> None:
        if not (self.period_s > 0.0 and math.isfinite(self.period_s)):
            raise ValueError(f"estimator period_s must be finite and > 0, got {self.period_s!r}")
        if not (self.max_internal_step_s > 0.0 and math.isfinite(self.max_internal_step_s)):
            raise ValueError(
                "estimator max_internal_step_s must be finite and > 0, "
                f"got {self.max_internal_step_s!r}"
            )

    @property
    def substeps(self) -> int:
        """Internal observer steps per period."""
        return max(1, math.ceil(self.period_s / self.max_internal_step_s - 1e-9))


SMOOTH_Z_RELATIVE = 0.1
SMOOTH_Z_REFERENCE_M = 5e-4
"""The regressor's smoothing keeps the noise on z below 10% of 5e-4 m (a low-slip z)."""
MAX_SMOOTHING_S = 0.1
"""Longest smoothing of the regressor [s]."""
MIN_CORRECTION_SMOOTHING_S = 0.01
MAX_CORRECTION_SMOOTHING_S = 0.2
"""Range of the smoothing of s in the integral's correction term [s]."""
CORRECTION_F3_REFERENCE_MPS = 1e-4
CORRECTION_THRESHOLD = 0.01
"""The self-feedback correction of the integral is used only where, without it, the
random walk it removes would exceed 1% of an f3 of 1e-4 m/s over one second. Its smoother
lags on a curving wheel speed, so it is as short as that 1% allows: the residual walk
shrinks as sqrt(h / (2 tau)), giving tau = (h / 2) (walk / (1% f3_ref))^2, within the range
above (10 ms at realistic sensor noise, 0.2 s at the paper's 5%)."""
WARMUP_TIME_CONSTANTS = 2.0
"""After start or a re-acquisition the recovery waits this many smoothing times."""

SETTLE_TIME_S = 0.05
"""Time constant of the convergence monitors [s]."""
SETTLED_SIGMAS = 5.0
"""The observer counts as settled while its mean innovation is within this many standard errors."""
ACQUIRE_SIGMAS = 8.0
"""A mean innovation beyond this many standard errors is re-acquired at once."""
SETTLED_SLIDING_MPS = 2e-3
"""Mean |sliding error| below which the sliding mode counts as established [m/s],
or SETTLED_SLIDING_SIGMAS times the sliding output's noise if that is larger."""
SETTLED_SLIDING_SIGMAS = 3.0
OTHER_NOISE_MIN_SAMPLES = 10
"""Samples of the other output before its measured noise may shrink the slow error."""
OTHER_NOISE_MARGIN = 4.0
"""The slow error shrinks only where the measured noise variance is below 1 / 4 of the
declared (its standard deviation below half), and then in proportion to 4 times it."""
SLOW_SCALE_FLOOR = 0.05
"""Smallest factor on the declared slow-error variance (model error remains)."""


@dataclass(frozen=True)
class Estimator:
    """A built estimator: configuration, observer design and recovery constants."""

    config: EstimatorConfig
    params: QuarterVehicleParams
    design: ObserverDesign
    ctx: rec.RecoveryContext
    recovery: rec.RecoveryConfig
    innovation_sigma: float
    sliding_settle_mps: float
    innovation_se: float
    """Standard error of the running mean of the innovation."""
    monitor_gain: float
    """Gain of the convergence monitors' running means per step."""
    slow_decay: float
    """Per-step decay of the reduced-order error variance, exp(-2 h / T_slow)."""
    slow_scale: float
    """Factor from the other output's error to the slip error [m/s per unit].

    1 when sliding on the wheel speed (the other output is v), r when sliding on v."""
    lpf_sos: np.ndarray | None = field(default=None)
    other_noise_gain: float = field(init=False)
    """Gain per period of the running noise estimate of the other output [-]."""
    slow_gain: float = field(init=False)
    """g = p_ss / sigma_o^2: the fraction of the slow error L removes per sample [-]."""
    slow_process_var: float = field(init=False)
    """Process variance per sample of the scalar slow-error filter whose steady gain is g."""
    substeps: int = field(init=False)
    """``config.substeps``, computed once (it is read every period)."""
    kernel: tuple[np.ndarray, np.ndarray, np.ndarray] = field(init=False, repr=False)
    """What `_observer_kernel.period` takes: the constants, the step table and its differences."""
    work: np.ndarray = field(init=False, repr=False)
    """The kernel's scratch space for one trace's period (nothing is kept in it between calls)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "substeps", self.config.substeps)
        h = self.config.period_s
        object.__setattr__(self, "other_noise_gain", h / (rec.NOISE_ESTIMATE_TIME_S + h))
        r = self.innovation_sigma**2
        g = self.design.other_error_var / r
        object.__setattr__(self, "slow_gain", g)
        object.__setattr__(self, "slow_process_var", g * g * r / (1.0 - g))
        object.__setattr__(self, "kernel", _kernel_inputs(self))
        object.__setattr__(self, "work", np.empty(_k.N_WORK))


def _kernel_inputs(est: Estimator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The constants of `_observer_kernel` for an estimator (indices ``C_*`` there), and its
    design's step table and the table's differences, as contiguous arrays."""
    d, ctx, p = est.design, est.ctx, est.params
    c = np.zeros(_k.N_CONSTANTS)
    rec.fill_constants(c, est.recovery, ctx)
    h = d.period_s
    idx = d.ss.index
    sched = d.schedule
    sos = est.lpf_sos
    if sos is not None and sos.shape[0] > _k.MAX_SECTIONS:
        raise ValueError(f"the low-pass filter has more than {_k.MAX_SECTIONS} sections")
    values = {
        _k.C_N: d.ss.n,
        _k.C_H: h,
        _k.C_SUBSTEPS: est.substeps,
        _k.C_FRONT_END: FRONT_END[est.config.kind],
        _k.C_SLIDING_ON_V: 1.0 if d.sliding is SlidingOutput.VEHICLE_SPEED else 0.0,
        _k.C_ACCEL_INPUT: 1.0 if d.ss.accel_input else 0.0,
        _k.C_IDX_V: idx.v,
        _k.C_IDX_WHEEL: idx.wheel,
        _k.C_IDX_Z: idx.z,
        _k.C_PIVOT: d.sliding_index,
        _k.C_PIVOT_COEFF: float(d.sliding_row[d.sliding_index]),
        _k.C_OTHER_COEFF: d.other_coeff,
        _k.C_SLIDING_SCALE: d.sliding_scale,
        _k.C_RADIUS: p.wheel_radius_m,
        _k.C_OMEGA_STEP: d.omega_grid_step,
        _k.C_GRID_N: d.step_table.shape[0],
        _k.C_DELTA0: sched.delta0_mps3,
        _k.C_DELTA_SLOPE: sched.delta_slope_mps3_per_mps,
        _k.C_VR_CAP: sched.vr_cap_mps,
        _k.C_ZETA1: sched.zeta1_per_s,
        _k.C_RELEASE_DECAY: math.exp(-h / sched.release_time_s),
        _k.C_STA_C1: STA_C1,
        _k.C_STA_C2: STA_C2,
        _k.C_SMO_RHO0: obs.SMO_RHO0_MPS2,
        _k.C_SMO_RHO_SLOPE: obs.SMO_RHO_SLOPE_PER_S,
        _k.C_MONITOR_GAIN: est.monitor_gain,
        _k.C_INNOV_SE: est.innovation_se,
        _k.C_INNOV_SIGMA: est.innovation_sigma,
        _k.C_SLIDING_SETTLE: est.sliding_settle_mps,
        _k.C_ACQUIRE_SIGMAS: ACQUIRE_SIGMAS,
        _k.C_SETTLED_SIGMAS: SETTLED_SIGMAS,
        _k.C_WARMUP_S: WARMUP_TIME_CONSTANTS * ctx.smoothing_s,
        _k.C_OTHER_ERR_VAR: d.other_error_var,
        _k.C_SLOW_DECAY: est.slow_decay,
        _k.C_SLOW_SCALE: est.slow_scale,
        _k.C_SLOW_GAIN: est.slow_gain,
        _k.C_SLOW_PROCESS_VAR: est.slow_process_var,
        _k.C_OTHER_NOISE_GAIN: est.other_noise_gain,
        _k.C_OTHER_NOISE_MARGIN: OTHER_NOISE_MARGIN,
        _k.C_SLOW_SCALE_FLOOR: SLOW_SCALE_FLOOR,
        _k.C_OTHER_NOISE_MIN_SAMPLES: OTHER_NOISE_MIN_SAMPLES,
        _k.C_N_SECTIONS: 0 if sos is None else sos.shape[0],
    }
    for i, value in values.items():
        c[i] = value
    n = d.ss.n
    c[_k.C_INNOVATION_ROW : _k.C_INNOVATION_ROW + n] = d.innovation_row
    c[_k.C_REACQUIRE_DIR : _k.C_REACQUIRE_DIR + n] = d.reacquire_dir
    if sos is not None:
        c[_k.C_SOS : _k.C_SOS + sos.size] = np.asarray(sos, float).ravel()
    c.flags.writeable = False
    table = np.ascontiguousarray(d.step_table, dtype=float)
    diff = np.ascontiguousarray(d.step_table_diff, dtype=float)
    return c, table, diff


class EstimatorState(NamedTuple):
    """State of the estimator between steps.

    ``flat`` is the observer's, its monitors' and the recovery's whole state, one vector of
    `_observer_kernel.N_STATE` values per trace (shape (N_STATE,), or (N, N_STATE) for a
    batch): the kernel's layout (`_observer_kernel`, indices ``S_*``). ``anchor`` is the
    state at the last fresh sample of the sliding output and ``pending`` the measurements
    since; see `step`.
    """

    flat: np.ndarray
    anchor: EstimatorState | None = None
    pending: tuple[obs.Measurement, ...] = ()
    joint: ekf.EkfState | None = None
    """The joint filter's state, where the configuration has one."""

    @property
    def x(self) -> np.ndarray:
        """The observer's state estimate in its model's coordinates, (n,) or (N, n); a copy."""
        return self.flat[..., _k.S_X : _k.S_X + _observer_n(self)].copy()

    @property
    def acquisitions(self) -> _num.FloatOrArray:
        """Gross errors re-acquired so far."""
        return _field(self.flat, _k.S_ACQUISITIONS)

    @property
    def changes(self) -> _num.FloatOrArray:
        """Surface changes the recovery has detected so far."""
        return _field(self.flat, _k.S_CHANGES)


def _observer_n(state: EstimatorState) -> int:
    return int(state.flat[..., _k.S_N].reshape(-1)[0])


def _field(flat: np.ndarray, i: int) -> _num.FloatOrArray:
    """One value of every trace's state: a float for one trace, an array (N,) for a batch."""
    return float(flat[i]) if flat.ndim == 1 else flat[:, i].copy()


class EstimatorOutput(NamedTuple):
    """Per-step output: the estimate and the observer internals worth logging."""

    estimate: rec.Estimate
    x: np.ndarray
    nu: _num.FloatOrArray
    e_sliding: _num.FloatOrArray
    in_sliding_set: bool | np.ndarray
    settled: bool | np.ndarray


def default_config(
    kind: EstimatorKind,
    rate_hz: float,
    noise: NoiseSpec,
    model: ModelKind = ModelKind.RIGID,
    sliding: SlidingOutput = SlidingOutput.WHEEL_SPEED,
) -> EstimatorConfig:
    """The project's configuration of an estimator at a rate: the default STA gain schedule
    and recovery tuning."""
    return EstimatorConfig(
        kind=kind,
        period_s=1.0 / rate_hz,
        model=model,
        sliding=sliding,
        noise=noise,
        schedule=default_gain_schedule(),
        recovery=rec.default_recovery_config(),
    )


def with_joint(config: EstimatorConfig) -> EstimatorConfig:
    """The configuration with the joint filter beside the observer, told the same sensor
    noise, period, validity width and Stribeck range (one corner's models only)."""
    if config.model is ModelKind.CORNER:
        raise ValueError("the joint filter models one quarter car, not a corner of a car")
    rc = config.recovery
    joint = ekf.EkfConfig(
        period_s=config.period_s,
        speed_sigma_mps=config.noise.speed_sigma_mps,
        wheel_sigma_radps=config.noise.wheel_sigma_radps,
        stribeck_range_mps=rc.stribeck_range_mps,
        valid_half_width=rc.valid_relative_std * ekf.Z90,
    )
    return replace(config, joint=joint)


def build_estimator(config: EstimatorConfig, params: QuarterVehicleParams) -> Estimator:
    """Design the observer and prepare the recovery for one configuration."""
    h = config.period_s / config.substeps
    design = build_design(
        params,
        h,
        config.sliding,
        config.model,
        config.noise,
        config.schedule,
        measurement_rate_hz=1.0 / config.period_s,
    )
    recovery = config.recovery
    if config.kind is EstimatorKind.SMO_LPF:
        recovery = rec.RecoveryConfig(**{**recovery.__dict__, "kind": rec.Recovery.POINTWISE})
    ss = design.ss
    r = params.wheel_radius_m
    # In the sliding mode z_hat = z_bar_hat - (E_z / E1) s and vr_hat follows s through
    # v (v-sliding) or w = s / scale (wheel-sliding).
    dz_ds = -float(ss.e[ss.index.z] / design.e1)
    dvr_ds = 1.0 if config.sliding is SlidingOutput.VEHICLE_SPEED else -r / design.sliding_scale
    sigma_s = design.sliding_noise_mps
    # Smooth vr and z long enough that z's share of the sliding noise stays below
    # SMOOTH_Z_RELATIVE of a typical low-slip z; never less than the configured time.
    z_noise = dz_ds * sigma_s
    smoothing = (h / 2.0) * (z_noise / (SMOOTH_Z_RELATIVE * SMOOTH_Z_REFERENCE_M)) ** 2
    smoothing = min(max(smoothing, recovery.smoothing_s), MAX_SMOOTHING_S)
    n_block = (
        max(1, int(round(recovery.block_s / h))) if recovery.kind is rec.Recovery.INTEGRAL_KF else 1
    )
    # Variance of one block mean of I = int f3_hat dt: the sliding output's noise over E1,
    # averaged over the independent samples in a block (sub-steps share one sample).
    r_design = (sigma_s / design.e1) ** 2 / max(1.0, n_block / config.substeps)
    slow_sd = math.sqrt(design.other_error_var) * (
        1.0 if config.sliding is SlidingOutput.WHEEL_SPEED else r
    )
    g0, g1 = design.self_gain
    walk = abs(g0 + g1 * NOMINAL_WHEEL_SPEED_RADPS) * sigma_s * math.sqrt(h) / design.e1
    walk_ratio = walk / (CORRECTION_THRESHOLD * CORRECTION_F3_REFERENCE_MPS)
    use_correction = walk_ratio > 1.0
    correction_smoothing = min(
        max(0.5 * h * walk_ratio**2, MIN_CORRECTION_SMOOTHING_S), MAX_CORRECTION_SMOOTHING_S
    )
    ctx = rec.RecoveryContext(
        params=params,
        period_s=h,
        e1=design.e1,
        smoothing_s=smoothing,
        dvr_ds=dvr_ds,
        dz_ds=dz_ds,
        sliding_sigma_mps=sigma_s,
        vr_slow_sigma_mps=slow_sd,
        vr_slow_time_s=design.other_error_time_s,
        self_gain=design.self_gain if use_correction else (0.0, 0.0),
        correction_smoothing_s=correction_smoothing,
        r_design=r_design,
        block_steps=n_block,
    )
    sigma_o = (
        config.noise.speed_sigma_mps
        if design.sliding is SlidingOutput.WHEEL_SPEED
        else config.noise.wheel_sigma_radps
    )
    sos = None
    if config.kind is EstimatorKind.SMO_LPF:
        import scipy.signal  # design-time only

        sos = scipy.signal.butter(SMO_LPF_ORDER, SMO_LPF_CUTOFF_HZ, fs=1.0 / h, output="sos")
    settle = max(SETTLED_SLIDING_MPS, SETTLED_SLIDING_SIGMAS * design.sliding_noise_mps)
    if config.kind is EstimatorKind.SMO_LPF:
        # A first-order SMO chatters with an amplitude of about rho h: allow twice that.
        rho_max = obs.SMO_RHO0_MPS2 + obs.SMO_RHO_SLOPE_PER_S * config.schedule.vr_cap_mps
        settle = max(settle, 2.0 * rho_max * h)
    c = h / (SETTLE_TIME_S + h)
    se = sigma_o * math.sqrt(c / (2.0 - c))
    slow_decay = math.exp(-2.0 * h / design.other_error_time_s)
    slow_scale = 1.0 if config.sliding is SlidingOutput.WHEEL_SPEED else r
    if config.joint is not None:
        # Compiled (or loaded from the cache) here, not in the loop's first period.
        ekf.warm_up(config.joint, params)
    est = Estimator(
        config=config,
        params=params,
        design=design,
        ctx=ctx,
        recovery=recovery,
        innovation_sigma=sigma_o,
        sliding_settle_mps=settle,
        innovation_se=se,
        monitor_gain=c,
        slow_decay=slow_decay,
        slow_scale=slow_scale,
        lpf_sos=sos,
    )
    _warm_up(est)
    return est


def _warm_up(est: Estimator) -> None:
    """Run the period kernel once, for one trace and for a batch, so that it is compiled (or
    loaded from Numba's cache) before a loop's first period, not in it."""
    wheel = 20.0 / est.params.wheel_radius_m
    for first in (obs.Measurement(20.0, wheel, 0.0, True), obs.Measurement(
        np.full(1, 20.0), np.full(1, wheel), np.zeros(1), np.ones(1, bool)
    )):  # fmt: skip
        _period(initial_state(est, first), first, est)


def initial_state(
    est: Estimator, first: obs.Measurement, x0: np.ndarray | None = None
) -> EstimatorState:
    """Estimator state at start-up; the observer starts from the measurement unless x0 is given."""
    batch = None if np.ndim(first.v_mps) == 0 else int(np.shape(first.v_mps)[0])
    x0_given = x0 is not None
    if x0 is None:
        x0 = obs.state_from_measurement(est.design, first, batch)
    x = np.array(x0, dtype=float)
    n = est.design.ss.n
    if x.shape[-1] != n:
        raise ValueError(
            f"initial state has {x.shape[-1]} components, the {est.design.ss.kind.value} model {n}"
        )
    flat = np.zeros((1 if batch is None else batch, _k.N_STATE))
    flat[:, _k.S_X : _k.S_X + n] = x.reshape(-1, n)
    flat[:, _k.S_N] = n
    for i, value in (
        (_k.S_LAST_V, first.v_mps),
        (_k.S_LAST_WR, first.wr_radps),
        (_k.S_LAST_TB, first.tb_nm),
        (_k.S_LAST_FRESH, np.asarray(first.fresh_sliding, float)),
        (_k.S_LAST_AX, first.ax_mps2),
        (_k.S_LAST_VSIG, first.v_sigma_mps),
    ):
        flat[:, i] = value
    # Started from a measurement, the reduced-order error is one sample's noise; started
    # from a given state it may be anything up to what re-acquisition tolerates.
    start_var = (
        est.innovation_sigma**2 if x0_given is False else (ACQUIRE_SIGMAS * est.innovation_se) ** 2
    )
    flat[:, _k.S_SLIDING_MEAN] = 1.0
    flat[:, _k.S_WARMUP] = WARMUP_TIME_CONSTANTS * est.ctx.smoothing_s
    flat[:, _k.S_SLOW_VAR] = est.design.other_error_var + start_var
    flat[:, _k.S_OTHER_VAR] = est.innovation_sigma**2
    rec.initial_recovery_state(
        est.recovery, obs.sliding_measurement(est.design, first), est.ctx, flat
    )
    joint = None
    if est.config.joint is not None:
        joint = ekf.initial_state(
            est.config.joint, est.params, first.v_mps, first.wr_radps, first.tb_nm
        )
    return EstimatorState(flat=flat[0] if batch is None else flat, joint=joint)


MAX_PENDING_STEPS = 50
"""Longest gap between sliding-output samples that is re-run on their interpolation [periods];
beyond it the estimator only predicts until the next sample."""


def _uniform(flag: bool | np.ndarray) -> bool | None:
    """A batch's freshness flag as one bool if it is the same for every trace, else None."""
    if isinstance(flag, (bool, np.bool_)):
        return bool(flag)
    arr = np.asarray(flag)
    if arr.all():
        return True
    if not arr.any():
        return False
    return None


def step(
    state: EstimatorState, meas: obs.Measurement, est: Estimator
) -> tuple[EstimatorState, EstimatorOutput]:
    """Advance the estimator by one period: the observer (`_observer_step`), and the joint
    filter where the configuration has one."""
    new, out = _observer_step(state, meas, est)
    if state.joint is None or est.config.joint is None:
        return new, out
    joint, jout = ekf.step(
        state.joint,
        meas.v_mps,
        meas.wr_radps,
        meas.tb_nm,
        est.config.joint,
        est.params,
        fresh_w=meas.fresh_sliding if est.design.sliding is SlidingOutput.WHEEL_SPEED else None,
        fresh_v=meas.fresh_sliding if est.design.sliding is SlidingOutput.VEHICLE_SPEED else None,
    )
    fused = fuse(out.estimate, jout, np.ndim(meas.v_mps) == 0)
    return new._replace(joint=joint), out._replace(estimate=fused)


def fuse(o: rec.Estimate, e: ekf.EkfOutput, scalar: bool) -> rec.Estimate:
    """The observer's estimate and the joint filter's as one: the observer's where it is
    valid (past the lock torque it is the more accurate: 0.2-0.4% against 0.8-1.4% in hard
    braking), else the joint filter's; not valid where the two bands exclude each other,
    since one of them then fails to hold xi. ``scalar``: one trace, as floats and bools."""
    if scalar:
        e = ekf.EkfOutput(*(a.item() for a in e))
    use_o = o.valid
    disjoint = (o.xi_hi < e.xi_lo) | (e.xi_hi < o.xi_lo)
    return rec.Estimate(
        xi=_num.where(use_o, o.xi, e.xi),
        xi_lo=_num.where(use_o, o.xi_lo, e.xi_lo),
        xi_hi=_num.where(use_o, o.xi_hi, e.xi_hi),
        mu=_num.where(use_o, o.mu, e.mu),
        f3=o.f3,
        observable=o.observable,
        valid=(o.valid | e.valid) & _num.logical_not(disjoint),
        rel_std=_num.where(use_o, o.rel_std, e.rel_std),
    )


def _observer_step(
    state: EstimatorState, meas: obs.Measurement, est: Estimator
) -> tuple[EstimatorState, EstimatorOutput]:
    """Advance the observer and its recovery by one period.

    The sliding output may arrive more slowly than the period. Between its
    samples the estimator predicts (the injection held, the output published as
    usual). When a new sample arrives, the periods since the previous sample are
    run again from that sample's state, with the sliding output interpolated
    linearly between the two samples: the same result as an observer at the
    sample rate, sub-stepped, with no lag added at the samples and a prediction
    in between. (For a batch this needs the same sample times in every trace;
    otherwise it predicts and corrects in one step.)
    """
    fresh = _uniform(meas.fresh_sliding)
    if fresh is None:
        return _period(state, meas, est)
    if not fresh:
        # The anchor is the state at the last fresh sample: the current one, if this is
        # the first stale period since.
        anchor = state if state.anchor is None else state.anchor
        new, out = _period(state, meas, est)
        if len(state.pending) < MAX_PENDING_STEPS:
            return new._replace(anchor=anchor, pending=(*state.pending, meas)), out
        return new._replace(anchor=None, pending=()), out
    if state.anchor is None:
        return _period(state, meas, est)
    base = state.anchor
    ms = (*state.pending, meas)
    last = obs.Measurement(
        _field(base.flat, _k.S_LAST_V), _field(base.flat, _k.S_LAST_WR), 0.0, True
    )
    s0 = obs.sliding_measurement(est.design, last)
    s1 = obs.sliding_measurement(est.design, meas)
    n = len(ms)
    last_out: EstimatorOutput | None = None
    for j, m in enumerate(ms, start=1):
        s = s0 + (j / n) * (s1 - s0)
        base, last_out = _period(base, _with_sliding(est.design, m, s), est)
    assert last_out is not None
    return base._replace(anchor=None, pending=()), last_out


def _with_sliding(
    design: ObserverDesign, m: obs.Measurement, s: _num.FloatOrArray
) -> obs.Measurement:
    """A copy of a measurement with the sliding output set to s [m/s] and marked fresh."""
    if design.sliding is SlidingOutput.VEHICLE_SPEED:
        return m._replace(
            v_mps=s, fresh_sliding=True if isinstance(s, float) else np.ones(np.shape(s), bool)
        )
    wheel = s / design.sliding_scale
    return m._replace(
        wr_radps=wheel, fresh_sliding=True if isinstance(s, float) else np.ones(np.shape(s), bool)
    )


def _period(
    state: EstimatorState, meas: obs.Measurement, est: Estimator
) -> tuple[EstimatorState, EstimatorOutput]:
    """One period: its sub-steps on measurements interpolated from the previous period's,
    each the observer's step, its monitors and the recovery (`_observer_kernel.period`)."""
    c, table, diff = est.kernel
    if state.flat.ndim == 1:
        flat = state.flat.copy()
        out = np.empty(_k.N_OUT)
        _k.period(
            flat,
            float(meas.v_mps),
            float(meas.wr_radps),
            float(meas.tb_nm),
            bool(meas.fresh_sliding),
            float(meas.ax_mps2),
            float(meas.v_sigma_mps),
            c,
            table,
            diff,
            out,
            est.work,
        )
        n = est.design.ss.n
        return state._replace(flat=flat), EstimatorOutput(
            estimate=rec.estimate_from(out),
            x=out[_k.O_X : _k.O_X + n],
            nu=float(out[_k.O_NU]),
            e_sliding=float(out[_k.O_E_SLIDING]),
            in_sliding_set=bool(out[_k.O_IN_SET]),
            settled=bool(out[_k.O_SETTLED]),
        )
    b = state.flat.shape[0]
    v, wr, tb, ax, vsig = (
        _column(a, b, float)
        for a in (meas.v_mps, meas.wr_radps, meas.tb_nm, meas.ax_mps2, meas.v_sigma_mps)
    )
    fresh = _column(meas.fresh_sliding, b, bool)
    out = np.empty((b, _k.N_OUT))
    flat = np.empty_like(state.flat)
    _k.period_batch(state.flat, flat, v, wr, tb, fresh, ax, vsig, c, table, diff, out)
    return state._replace(flat=flat), _batch_output(out, est.design.ss.n)


def _column(a: ArrayLike, b: int, dtype: type) -> np.ndarray:
    """A measurement as a new writable array of the batch's length (one kernel signature:
    Numba compiles read-only and broadcast arrays as types of their own)."""
    out: np.ndarray = np.empty(b, dtype)
    out[...] = a
    return out


def _batch_output(out: np.ndarray, n: int) -> EstimatorOutput:
    """A batch's kernel output (B, N_OUT) as arrays (B,)."""
    col = out.T
    return EstimatorOutput(
        estimate=rec.estimate_from(out),
        x=out[:, _k.O_X : _k.O_X + n].copy(),
        nu=col[_k.O_NU].copy(),
        e_sliding=col[_k.O_E_SLIDING].copy(),
        in_sliding_set=col[_k.O_IN_SET] > 0.0,
        settled=col[_k.O_SETTLED] > 0.0,
    )


def slow_noise_factor(state: EstimatorState, est: Estimator) -> _num.FloatOrArray:
    """The factor on the declared slow speed error that the measured noise gives in ``state``."""
    c = est.kernel[0]
    flat = np.atleast_2d(state.flat)
    f = np.array([_k.noise_factor(row[_k.S_OTHER_VAR], row[_k.S_OTHER_N], c) for row in flat])
    return float(f[0]) if state.flat.ndim == 1 else f


def full_state(est: Estimator, x: np.ndarray, brake_torque_nm: float, f3: float) -> np.ndarray:
    """The estimate as the paper's five states [v, ww, wr, th, z] (one trace).

    For the rigid-wheel model ww = wr = w and the twist is its quasi-static
    value, with the friction force from the estimated states and f3.

    Parameters
    ----------
    est : Estimator
        The estimator.
    x : ndarray
        State estimate in the observer's model coordinates.
    brake_torque_nm : float
        Brake torque [N m].
    f3 : float
        Estimated unknown input [m/s].
    """
    ss = est.design.ss
    if ss.kind is ModelKind.FULL:
        return np.asarray(x, dtype=float)
    p = est.params
    v, w, z = (float(c) for c in x)
    vr = v - p.wheel_radius_m * w
    s0, s1, s2 = p.lugre_stiffness_per_m, p.lugre_damping_s_per_m, p.lugre_viscous_s_per_m
    dz = vr - s0 * f3 - p.load_distribution_per_m * p.wheel_radius_m * abs(w) * z
    fx = p.normal_load_n * (s0 * z + s1 * dz + s2 * vr)
    return np.array([v, w, w, rigid_twist_rad(p, brake_torque_nm, fx), z])
