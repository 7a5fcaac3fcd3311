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
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np

from . import _num, ekf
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


class EstimatorKind(enum.Enum):
    """The estimators the project ships, by their command-line names."""

    IMPLICIT_STA = "implicit-sta"
    EXPLICIT_STA = "explicit-sta"
    SMO_LPF = "smo-lpf"


FRONT_END = {
    EstimatorKind.IMPLICIT_STA: obs.FrontEnd.IMPLICIT_STA,
    EstimatorKind.EXPLICIT_STA: obs.FrontEnd.EXPLICIT_STA,
    EstimatorKind.SMO_LPF: obs.FrontEnd.SMO,
}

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

    def __post_init__(self) -> None:
        object.__setattr__(self, "substeps", self.config.substeps)
        h = self.config.period_s
        object.__setattr__(self, "other_noise_gain", h / (rec.NOISE_ESTIMATE_TIME_S + h))
        r = self.innovation_sigma**2
        g = self.design.other_error_var / r
        object.__setattr__(self, "slow_gain", g)
        object.__setattr__(self, "slow_process_var", g * g * r / (1.0 - g))


class EstimatorState(NamedTuple):
    """State of the estimator between steps.

    ``anchor`` is the state at the last fresh sample of the sliding output and
    ``pending`` the measurements since; see `step`.
    """

    obs: obs.ObserverState
    rec: rec.RecoveryState
    lpf: np.ndarray | None
    innov_mean: _num.FloatOrArray
    sliding_mean: _num.FloatOrArray
    acquisitions: _num.FloatOrArray
    warmup_s: _num.FloatOrArray
    slow_var: _num.FloatOrArray
    """Variance of the reduced-order estimate's error (the other output's units): from its
    start-up or re-acquisition value it decays to the design's steady value."""
    other_noise_var: _num.FloatOrArray
    """Running estimate of the other output's noise variance, from its new samples."""
    other_noise_n: _num.FloatOrArray
    """New samples of the other output seen so far."""
    anchor: EstimatorState | None = None
    pending: tuple[obs.Measurement, ...] = ()
    joint: ekf.EkfState | None = None
    """The joint filter's state, where the configuration has one."""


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
    return Estimator(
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


def initial_state(
    est: Estimator, first: obs.Measurement, x0: np.ndarray | None = None
) -> EstimatorState:
    """Estimator state at start-up; the observer starts from the measurement unless x0 is given."""
    batch = None if np.ndim(first.v_mps) == 0 else int(np.shape(first.v_mps)[0])
    x0_given = x0 is not None
    if x0 is None:
        x0 = obs.state_from_measurement(est.design, first, batch)
    ost = obs.initial_state(est.design, x0, first)
    rst = rec.initial_recovery_state(
        est.recovery, obs.sliding_measurement(est.design, first), est.ctx
    )
    zero = 0.0 if batch is None else np.zeros(batch)
    lpf = None
    if est.lpf_sos is not None:
        shape = (est.lpf_sos.shape[0], 2) if batch is None else (est.lpf_sos.shape[0], 2, batch)
        lpf = np.zeros(shape)
    # Started from a measurement, the reduced-order error is one sample's noise; started
    # from a given state it may be anything up to what re-acquisition tolerates.
    start_var = (
        est.innovation_sigma**2 if x0_given is False else (ACQUIRE_SIGMAS * est.innovation_se) ** 2
    )
    joint = None
    if est.config.joint is not None:
        joint = ekf.initial_state(
            est.config.joint, est.params, first.v_mps, first.wr_radps, first.tb_nm
        )
    return EstimatorState(
        joint=joint,
        obs=ost,
        rec=rst,
        lpf=lpf,
        innov_mean=zero,
        sliding_mean=zero + 1.0,
        acquisitions=zero,
        warmup_s=zero + WARMUP_TIME_CONSTANTS * est.ctx.smoothing_s,
        slow_var=zero + est.design.other_error_var + start_var,
        other_noise_var=zero + est.innovation_sigma**2,
        other_noise_n=zero,
    )


def _sosfilt_step(
    sos: np.ndarray, zi: np.ndarray, x: _num.FloatOrArray
) -> tuple[_num.FloatOrArray, np.ndarray]:
    """One sample through second-order sections (transposed direct form II)."""
    zi = zi.copy()
    for k in range(sos.shape[0]):
        b0, b1, b2, _, a1, a2 = sos[k]
        y = b0 * x + zi[k, 0]
        zi[k, 0] = b1 * x - a1 * y + zi[k, 1]
        zi[k, 1] = b2 * x - a2 * y
        x = y
    return x, zi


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
    s0 = obs.sliding_measurement(est.design, base.obs.last)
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
    """One period: its sub-steps on measurements interpolated from the previous period's."""
    noise = _track_other_noise(state, meas, est)
    n = est.substeps
    if n == 1:
        return _substep(state, meas, est, noise)
    prev = state.obs.last
    out: EstimatorOutput | None = None
    for j in range(1, n + 1):
        f = j / n
        m = obs.Measurement(
            v_mps=prev.v_mps + f * (meas.v_mps - prev.v_mps),
            wr_radps=prev.wr_radps + f * (meas.wr_radps - prev.wr_radps),
            tb_nm=prev.tb_nm + f * (meas.tb_nm - prev.tb_nm),
            fresh_sliding=meas.fresh_sliding,
            ax_mps2=prev.ax_mps2 + f * (meas.ax_mps2 - prev.ax_mps2),
            v_sigma_mps=meas.v_sigma_mps,
        )
        state, out = _substep(state, m, est, noise, sample_end=j == n)
    assert out is not None
    return state, out


class _OtherNoise(NamedTuple):
    """The other output's measured noise after a period (see `_track_other_noise`)."""

    var: _num.FloatOrArray
    n: _num.FloatOrArray
    factor: _num.FloatOrArray
    fresh: bool | np.ndarray


def _track_other_noise(state: EstimatorState, meas: obs.Measurement, est: Estimator) -> _OtherNoise:
    """Update the measured noise of the other output and the slow error's scale from it.

    The variance is half the mean square of the other output's first differences between
    new samples (a difference of exactly zero is a held value, not a sample; the drift of
    a braking car over one period is negligible against the noise). It is the cumulative
    mean until its gain 1 / n falls to that of a running mean over
    `rec.NOISE_ESTIMATE_TIME_S`, and that running mean from then on.
    The slow error's variance scales with the noise that drives it, but the declared noise
    is a design bound, and multiplicative or speed-dependent noise wanders below it by a
    factor of two or so: the declared slow error is kept (scale 1) unless the measured
    variance, times `OTHER_NOISE_MARGIN`, is smaller, and not before
    `OTHER_NOISE_MIN_SAMPLES` samples; it never goes below `SLOW_SCALE_FLOOR`, which leaves
    room for model error.
    """
    prev = state.obs.last
    if est.design.ss.accel_input:
        # The corner model's speed is an estimate whose error is given with it (v_sigma_mps):
        # its smoothness says nothing about the sensors' noise, so the declared noise holds.
        return _OtherNoise(state.other_noise_var, state.other_noise_n, 1.0, False)
    if est.design.sliding is SlidingOutput.WHEEL_SPEED:
        d = meas.v_mps - prev.v_mps
    else:
        d = meas.wr_radps - prev.wr_radps
    # Selections by multiplying with the flags (a bool or a bool array): this runs every
    # period, and the single-corner step is timed in microseconds.
    new_sample = d != 0.0
    n = state.other_noise_n + new_sample * 1.0
    gain = _num.maximum(1.0 / (n + (n == 0.0)), est.other_noise_gain)
    var = state.other_noise_var + new_sample * gain * (0.5 * d * d - state.other_noise_var)
    return _OtherNoise(var, n, _noise_factor(var, n, est), new_sample)


def _noise_factor(
    var: _num.FloatOrArray, n: _num.FloatOrArray, est: Estimator
) -> _num.FloatOrArray:
    """The factor on the declared slow error from the measured noise (`_track_other_noise`)."""
    ratio = OTHER_NOISE_MARGIN * var / est.innovation_sigma**2
    clipped = _num.minimum(_num.maximum(ratio, SLOW_SCALE_FLOOR), 1.0)
    return _num.where(n >= OTHER_NOISE_MIN_SAMPLES, clipped, 1.0)


def slow_noise_factor(state: EstimatorState, est: Estimator) -> _num.FloatOrArray:
    """The factor on the declared slow speed error that the measured noise gives in ``state``."""
    return _noise_factor(state.other_noise_var, state.other_noise_n, est)


def _measured_noise_gain(
    state: EstimatorState,
    noise: _OtherNoise,
    x: np.ndarray,
    slow_var: _num.FloatOrArray,
    innov: _num.FloatOrArray,
    acquire: bool | np.ndarray,
    est: Estimator,
) -> tuple[np.ndarray, _num.FloatOrArray]:
    """Extra correction of the reduced-order estimate where the noise is below the declared.

    The design's gain L is the steady Kalman gain for the declared noise: per sample it
    removes the fraction g = p_ss / sigma_o^2 of the slow error (the slow mode is a scalar
    filter with that gain). Where `_track_other_noise` has measured the noise well below
    the declared (factor f < 1), a scalar Kalman filter on the slow error, with every
    variance scaled by f, has gain k = P / (P + f sigma_o^2) >= g, and the state is moved
    by the difference along the re-acquisition direction. The process noise is scaled
    alike, so k falls back to g at the steady state: this only speeds up the convergence
    after start-up or a re-acquisition (the paper's 5 m/s start offset), which the fixed
    gain leaves to its 0.17 s (1 kHz) or 0.54 s (100 Hz) time constant. At f = 1 (noise as
    declared, the realistic and 5% cases) nothing changes.
    """
    f = noise.factor
    if not isinstance(f, np.ndarray) and f >= 1.0:
        return x, slow_var  # one trace, noise as declared: the common case, at no cost
    use = noise.fresh & (f < 1.0) & _num.logical_not(acquire)
    if use is False:
        return x, slow_var
    g = est.slow_gain
    p_pred = (state.slow_var + est.slow_process_var) * f
    k = p_pred / (p_pred + f * est.innovation_sigma**2)
    extra = _num.where(use, _num.maximum(k - g, 0.0) / (1.0 - g) * innov, 0.0)
    dir_ = est.design.reacquire_dir
    x = x + (dir_ * extra if x.ndim == 1 else np.asarray(extra)[:, None] * dir_[None, :])
    return x, _num.where(use, (1.0 - k) * p_pred / f, slow_var)


class _Monitors(NamedTuple):
    """The convergence monitors after an observer step (see `_monitor`)."""

    x: np.ndarray
    """The state, moved where a gross error was re-acquired."""
    innov: _num.FloatOrArray
    innov_mean: _num.FloatOrArray
    sliding_mean: _num.FloatOrArray
    acquire: bool | np.ndarray
    acquisitions: _num.FloatOrArray
    warmup_s: _num.FloatOrArray
    slow_var: _num.FloatOrArray


def _monitor(
    state: EstimatorState, res: obs.StepResult, x: np.ndarray, est: Estimator
) -> _Monitors:
    """Running means of the innovation and the sliding error; a mean innovation beyond
    `ACQUIRE_SIGMAS` standard errors is a gross error of the reduced-order states, corrected
    at once along the re-acquisition direction (the way an estimator is re-initialised from
    its measurements), which also restarts the warm-up and the slow error's variance."""
    design = est.design
    one = x.ndim == 1
    # Innovation of the f3-free measured combination, and its running mean.
    o_hat = x @ design.innovation_row
    innov = res.o_bar - (float(o_hat) if one else o_hat)
    h = design.period_s
    c = est.monitor_gain
    innov_mean = state.innov_mean + c * (innov - state.innov_mean)
    sliding_mean = state.sliding_mean + c * (_num.absolute(res.e_sliding) - state.sliding_mean)
    se = est.innovation_se
    acquire = _num.absolute(innov_mean) > ACQUIRE_SIGMAS * se
    if one:
        if acquire:
            x = x + design.reacquire_dir * innov_mean
            innov_mean = 0.0
    else:
        x = x + np.where(acquire, innov_mean, 0.0)[:, None] * design.reacquire_dir[None, :]
        innov_mean = np.where(acquire, 0.0, innov_mean)
    warmup = _num.where(
        acquire, WARMUP_TIME_CONSTANTS * est.ctx.smoothing_s, _num.maximum(state.warmup_s - h, 0.0)
    )
    p_ss = design.other_error_var
    slow_var = _num.where(
        acquire,
        p_ss + (ACQUIRE_SIGMAS * se) ** 2,
        p_ss + (state.slow_var - p_ss) * est.slow_decay,
    )
    return _Monitors(
        x=x,
        innov=innov,
        innov_mean=innov_mean,
        sliding_mean=sliding_mean,
        acquire=acquire,
        acquisitions=state.acquisitions + _num.where(acquire, 1.0, 0.0),
        warmup_s=warmup,
        slow_var=slow_var,
    )


def _signals(
    x: np.ndarray,
    nu: _num.FloatOrArray,
    res: obs.StepResult,
    meas: obs.Measurement,
    settled: bool | np.ndarray,
    slow_sigma_mps: _num.FloatOrArray,
    est: Estimator,
) -> rec.ObserverSignals:
    """What the recovery takes from the observer's state after a step."""
    design = est.design
    idx = design.ss.index
    one = x.ndim == 1
    r = est.params.wheel_radius_m
    v = x[idx.v] if one else x[:, idx.v]
    w = x[idx.wheel] if one else x[:, idx.wheel]
    zz = x[idx.z] if one else x[:, idx.z]
    if one:
        v, w, zz = float(v), float(w), float(zz)
    s_hat = design.sliding_row[design.sliding_index] * (
        x[design.sliding_index] if one else x[:, design.sliding_index]
    )
    if one:
        s_hat = float(s_hat)
    return rec.ObserverSignals(
        nu=nu,
        vr=v - r * w,
        z=zz,
        s_meas=res.s_meas,
        s_hat=s_hat,
        wheel_abs_radps=_num.absolute(meas.wr_radps),
        fresh=meas.fresh_sliding,
        settled=settled,
        slow_sigma_mps=slow_sigma_mps,
    )


def _substep(
    state: EstimatorState,
    meas: obs.Measurement,
    est: Estimator,
    noise: _OtherNoise,
    sample_end: bool = True,
) -> tuple[EstimatorState, EstimatorOutput]:
    """One internal step of the observer, the monitors and the recovery.

    ``noise`` is the period's `_track_other_noise`; ``sample_end`` marks the last sub-step of
    a period, where its measurement is the sample's own.
    """
    ost, res = obs.step(state.obs, meas, est.design, FRONT_END[est.config.kind])
    mon = _monitor(state, res, ost.x, est)
    x, slow_var = mon.x, mon.slow_var
    if sample_end:
        x, slow_var = _measured_noise_gain(state, noise, x, slow_var, mon.innov, mon.acquire, est)
    if x is not ost.x:
        ost = ost._replace(x=x)
    se = est.innovation_se
    settled = (
        (_num.absolute(mon.innov_mean) < SETTLED_SIGMAS * se)
        & (mon.sliding_mean < est.sliding_settle_mps)
        & (mon.warmup_s <= 0.0)
    )
    nu = res.nu
    lpf = state.lpf
    if est.lpf_sos is not None and lpf is not None:
        nu, lpf = _sosfilt_step(est.lpf_sos, lpf, nu)
    if est.design.ss.accel_input:
        # The ground speed's own slow error adds to the observer's (both in the slip).
        slow_sigma = _num.sqrt(slow_var + meas.v_sigma_mps * meas.v_sigma_mps)
    else:
        slow_sigma = _num.sqrt(slow_var * noise.factor) * est.slow_scale
    signals = _signals(x, nu, res, meas, settled, slow_sigma, est)
    rst, estimate = rec.step(state.rec, signals, est.recovery, est.ctx)
    new = EstimatorState(
        obs=ost,
        rec=rst,
        lpf=lpf,
        innov_mean=mon.innov_mean,
        sliding_mean=mon.sliding_mean,
        acquisitions=mon.acquisitions,
        warmup_s=mon.warmup_s,
        slow_var=slow_var,
        other_noise_var=noise.var,
        other_noise_n=noise.n,
    )
    out = EstimatorOutput(
        estimate=estimate,
        x=x,
        nu=res.nu,
        e_sliding=res.e_sliding,
        in_sliding_set=res.in_sliding_set,
        settled=settled,
    )
    return new, out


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
