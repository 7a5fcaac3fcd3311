"""The car's ground speed from its accelerometer and its wheels: a three-state Kalman filter.

Almost every car's "vehicle speed" signal is the ABS's reference, computed from the wheels:
the slip against it is zero by construction. Without an independent speed (GNSS, an optical
sensor, a test rig), the estimator needs its own. States ``[v, b, g_s]``: the speed [m/s], the
accelerometer's bias and the road grade's share of gravity g sin(theta) [m/s^2]. The
accelerometer reads the specific force f = dv/dt + g_s + b (+ noise), so::

    v_k+1 = v_k + h (f_k - b_k - g_s,k) + process noise (the accelerometer's noise)
    b, g_s: random walks (the bias slowly, the grade as the road goes)

Measurements, each weighted by how likely it is to be off:

* every wheel's surface speed r_i w_i. A wheel under torque slips (slower than the car under
  a brake, faster under a drive torque) by about v mu_i / C with mu_i the friction it uses
  and C the tyre's slip stiffness, with a conservative (low) C. That slip is unknown,
  one-sided and lasts as long as the torque: it is no white noise that averaging removes.
  Where that slip is small against the sensor's noise, it enters as measurement noise whose
  information per second is fixed (its variance times the samples per
  ``slip_correlation_s``). Where it is larger, the wheel is a bound, the way an ABS builds
  its reference: a braked wheel says the car is at least as fast, a driven one that it is at
  most as fast. A wheel on its expected side adds nothing; one on the other side pulls the
  estimate toward it with a noise that includes its expected slip (the car may be faster
  than a braked wheel by about that much), counted once per correlation time, so the
  estimate does not claim to know the slip.
  Free-rolling wheels (the
  non-driven axle in traction) then carry the speed; under a brake the fastest wheel bounds
  it from below; through hard braking, with every wheel slower than the car, the speed is
  the accelerometer's integral and its uncertainty grows;
* an independent speed (GNSS), where there is one, with its own noise and latency: a sample
  that describes the car ``independent_latency_s`` ago is moved to now by the speed change
  the accelerometer saw since (the filter keeps that short history).

Only the sum b + g_s shows in the data over short times; their split rests on their priors
and on how fast each may change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True)
class GroundSpeedConfig:
    """Tuning of the ground-speed filter.

    Parameters
    ----------
    accel_sigma_mps2 : float
        White noise of the accelerometer per sample [m/s^2].
    accel_rate_hz : float
        Rate of independent accelerometer samples [Hz].
    bias_walk_mps2_per_sqrt_s : float
        Random-walk intensity of the accelerometer's bias [m/s^2/sqrt(s)].
    grade_walk_mps2_per_sqrt_s : float
        Random-walk intensity of g sin(grade) along the road [m/s^2/sqrt(s)].
    bias_prior_mps2, grade_prior_mps2 : float
        Prior standard deviations of the bias and of g sin(grade) [m/s^2].
    wheel_sigma_mps : float
        Noise of a wheel's surface speed [m/s].
    slip_stiffness : float
        Slip stiffness C of the tyres assumed for the wheels' slip noise [-] (low: a soft
        tyre slips more, so its wheels are trusted less).
    rolling_slip : float
        Slip ratio of a wheel under no torque (rolling resistance, radius error) [-].
    slip_correlation_s : float
        How long a wheel's slip keeps its value [s]: the slip part of a wheel's noise counts
        once per this time, not once per sample.
    independent_sigma_mps : float
        Noise of the independent speed sensor, if any [m/s].
    independent_latency_s : float
        How old the independent speed's samples are when they arrive [s] (a GNSS receiver's
        solution typically describes the car 50 to 200 ms earlier).
    """

    accel_sigma_mps2: float
    accel_rate_hz: float
    bias_walk_mps2_per_sqrt_s: float
    grade_walk_mps2_per_sqrt_s: float
    bias_prior_mps2: float
    grade_prior_mps2: float
    wheel_sigma_mps: float
    slip_stiffness: float
    rolling_slip: float
    slip_correlation_s: float
    independent_sigma_mps: float
    independent_latency_s: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "accel_sigma_mps2",
            "accel_rate_hz",
            "bias_walk_mps2_per_sqrt_s",
            "grade_walk_mps2_per_sqrt_s",
            "bias_prior_mps2",
            "grade_prior_mps2",
            "wheel_sigma_mps",
            "slip_stiffness",
            "slip_correlation_s",
            "independent_sigma_mps",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ground speed {name} must be finite and > 0, got {value!r}")
        for name in ("rolling_slip", "independent_latency_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"ground speed {name} must be finite and >= 0, got {value!r}")


def default_ground_speed_config() -> GroundSpeedConfig:
    """A passenger car's accelerometer and tyres."""
    return GroundSpeedConfig(
        accel_sigma_mps2=0.05,
        accel_rate_hz=100.0,
        bias_walk_mps2_per_sqrt_s=1e-3,
        grade_walk_mps2_per_sqrt_s=0.05,
        bias_prior_mps2=0.2,
        grade_prior_mps2=0.3,
        wheel_sigma_mps=0.01,
        slip_stiffness=15.0,
        rolling_slip=3e-4,
        slip_correlation_s=1.0,
        independent_sigma_mps=0.05,
    )


class GroundSpeedState(NamedTuple):
    """The filter's estimate and covariance of [v, b, g_s]."""

    x: np.ndarray
    p: np.ndarray
    specific_force_mps2: float
    """The accelerometer's last reading [m/s^2]."""
    recent: tuple[tuple[float, float], ...] = ()
    """The last periods' lengths [s] and predicted speed changes [m/s], newest last, as far
    back as the independent speed's latency."""


class GroundSpeed(NamedTuple):
    """What the filter says after a step."""

    speed_mps: float
    sigma_mps: float
    """Standard deviation of the speed [m/s]."""
    accel_mps2: float
    """dv/dt: the specific force less the bias and the grade [m/s^2]."""
    specific_force_mps2: float
    """The specific force less the bias [m/s^2] (what moves the load between the axles)."""
    bias_mps2: float
    grade_mps2: float
    """g sin(grade) [m/s^2]."""


def initial_state(
    cfg: GroundSpeedConfig, speed_mps: float, speed_sigma_mps: float, specific_force_mps2: float
) -> GroundSpeedState:
    """The filter at its priors, the speed from a first measurement."""
    p = np.diag([speed_sigma_mps**2, cfg.bias_prior_mps2**2, cfg.grade_prior_mps2**2])
    return GroundSpeedState(np.array([speed_mps, 0.0, 0.0]), p, specific_force_mps2)


class WheelWeights(NamedTuple):
    """How each wheel's surface speed enters the filter (`wheel_weights`)."""

    sigma_mps: np.ndarray
    """Noise per sample [m/s]."""
    bound: np.ndarray
    """+1: a lower bound on the speed (a braked wheel, slower than the car); -1: an upper
    bound (a driven wheel, faster); 0: a measurement."""
    offset_mps: np.ndarray
    """Where a bound's wheel says the car is, given that it is on the wrong side: the middle
    of the range its expected slip allows (signed like the bound) [m/s]."""


SLIP_BOUND_SIGMAS = 2.0
"""A wheel whose expected slip exceeds this many sensor deviations is used as a bound."""


def wheel_weights(
    cfg: GroundSpeedConfig,
    speed_mps: float,
    used_friction: np.ndarray,
    torque_nm: np.ndarray,
    sample_s: float,
) -> WheelWeights:
    """Each wheel's role and noise per sample taken every ``sample_s`` [s], from the friction
    it uses and the sign of its net torque (brake minus drive) [N m]."""
    slip = abs(speed_mps) * (used_friction / cfg.slip_stiffness + cfg.rolling_slip)
    samples = max(1.0, cfg.slip_correlation_s / sample_s)
    small = slip <= SLIP_BOUND_SIGMAS * cfg.wheel_sigma_mps
    # A violated bound says the car is somewhere between the wheel and the wheel plus about
    # its slip: the middle of that range, with a uniform spread over it, which (like a
    # measurement's slip) counts once per correlation time however often it is violated.
    spread = slip * slip * np.where(small, 1.0, 1.0 / 12.0)
    sigma = np.sqrt(cfg.wheel_sigma_mps**2 + spread * samples)
    bound = np.where(small, 0, np.sign(torque_nm) * math.copysign(1.0, speed_mps)).astype(int)
    return WheelWeights(sigma, bound, 0.5 * slip * bound)


def step(
    st: GroundSpeedState,
    cfg: GroundSpeedConfig,
    period_s: float,
    specific_force_mps2: float,
    wheel_speeds_mps: np.ndarray | None,
    weights: WheelWeights | None,
    independent_mps: float | None = None,
) -> tuple[GroundSpeedState, GroundSpeed]:
    """Predict over one period on the accelerometer's reading, then update on the wheels'
    fresh surface speeds and the independent speed where given.

    Parameters
    ----------
    st : GroundSpeedState
        State before the period.
    cfg : GroundSpeedConfig
        Tuning.
    period_s : float
        Period [s].
    specific_force_mps2 : float
        The accelerometer's reading at the period's end [m/s^2] (its mean over the period
        moves the speed).
    wheel_speeds_mps : ndarray or None
        Surface speeds r_i w_i of the wheels with a fresh sample [m/s]; None: no wheel this
        period.
    weights : WheelWeights or None
        Their roles and noise (`wheel_weights`).
    independent_mps : float, optional
        A fresh sample of an independent speed [m/s].
    """
    h = period_s
    v, bias, grade = (float(u) for u in st.x)
    (a00, a01, a02), (_, a11, a12), (_, _, a22) = st.p.tolist()
    f = 0.5 * (st.specific_force_mps2 + specific_force_mps2)
    dv = h * (f - bias - grade)
    v += dv
    # P <- F P F^T + Q with F = [[1, -h, -h], [0, 1, 0], [0, 0, 1]], written out (a 3x3 in
    # numpy costs more than the filter's arithmetic). The accelerometer's white noise,
    # integrated over the period: its density is sigma^2 / rate; the bias and the grade walk.
    q_v = h * h * cfg.accel_sigma_mps2**2 * max(1.0, 1.0 / (h * cfg.accel_rate_hz))
    a00 = a00 - 2.0 * h * (a01 + a02) + h * h * (a11 + 2.0 * a12 + a22) + q_v
    a01 = a01 - h * (a11 + a12)
    a02 = a02 - h * (a12 + a22)
    a11 += cfg.bias_walk_mps2_per_sqrt_s**2 * h
    a22 += cfg.grade_walk_mps2_per_sqrt_s**2 * h
    recent = _recent(st.recent, h, dv, cfg.independent_latency_s)
    values: list[float] = []
    sigmas: list[float] = []
    bounds: list[int] = []
    offsets: list[float] = []
    if wheel_speeds_mps is not None and weights is not None:
        values += np.asarray(wheel_speeds_mps, dtype=float).tolist()
        sigmas += np.asarray(weights.sigma_mps, dtype=float).tolist()
        bounds += np.asarray(weights.bound, dtype=int).tolist()
        offsets += np.asarray(weights.offset_mps, dtype=float).tolist()
    if independent_mps is not None:
        values.append(independent_mps + _change_since(recent, cfg.independent_latency_s))
        sigmas.append(cfg.independent_sigma_mps)
        bounds.append(0)
        offsets.append(0.0)
    for z, sd, b, off in zip(values, sigmas, bounds, offsets, strict=True):
        # Scalar updates on the speed, one measurement at a time (independent noises):
        # K = P[:, 0] / s2, P <- P - K P[0, :].
        if b * (z - v) < 0.0:
            continue  # a bound on its expected side: no information
        innov = z + off - v
        s2 = a00 + sd * sd
        k0, k1, k2 = a00 / s2, a01 / s2, a02 / s2
        v += k0 * innov
        bias += k1 * innov
        grade += k2 * innov
        a11 -= k1 * a01
        a12 -= k1 * a02
        a22 -= k2 * a02
        a00, a01, a02 = a00 - k0 * a00, a01 - k0 * a01, a02 - k0 * a02
    x = np.array([v, bias, grade])
    p = np.array([[a00, a01, a02], [a01, a11, a12], [a02, a12, a22]])
    new = GroundSpeedState(x, p, specific_force_mps2, recent)
    return new, GroundSpeed(
        speed_mps=v,
        sigma_mps=math.sqrt(max(a00, 0.0)),
        accel_mps2=specific_force_mps2 - bias - grade,
        specific_force_mps2=specific_force_mps2 - bias,
        bias_mps2=bias,
        grade_mps2=grade,
    )


def _recent(
    recent: tuple[tuple[float, float], ...], h: float, dv: float, latency_s: float
) -> tuple[tuple[float, float], ...]:
    """The history with this period appended, trimmed to the periods that cover the latency."""
    if latency_s <= 0.0:
        return ()
    out = [*recent, (h, dv)]
    # Keep the newest periods whose lengths reach the latency (the oldest of them in part).
    covered = 0.0
    keep = len(out)
    for i in range(len(out) - 1, -1, -1):
        keep = i
        covered += out[i][0]
        if covered >= latency_s:
            break
    return tuple(out[keep:])


def _change_since(recent: tuple[tuple[float, float], ...], latency_s: float) -> float:
    """The predicted speed change over the last ``latency_s`` [m/s] (the oldest period in
    part, linearly)."""
    change = 0.0
    left = latency_s
    for h, dv in reversed(recent):
        if left <= 0.0:
            break
        share = min(1.0, left / h)
        change += share * dv
        left -= h
    return change


class DerivedCheck(NamedTuple):
    """Whether a speed signal declared independent follows the wheels the way an ABS
    reference does (`looks_wheel_derived`)."""

    samples: int
    """Periods with a clear wheel slip in which the signal was compared."""
    agreeing: int
    """Of those, the periods in which it agreed with a wheel combination within quantisation."""


WHEEL_DERIVED_SAMPLES = 200
"""Periods with a clear slip before the verdict."""
WHEEL_DERIVED_FRACTION = 0.95
"""Agreeing fraction of them that makes the signal wheel-derived."""


DERIVED_SLIP_QUANTA = 5.0
"""A period tests the signal where every wheel's expected slip is at least this many quanta."""
DERIVED_SLIP_STIFFNESS = 60.0
"""Slip stiffness for the test's expected slips: stiffer than any road tyre, so that a slip
the test counts on is there."""


def check_derived(
    chk: DerivedCheck,
    signal_mps: float,
    wheel_speeds_mps: np.ndarray,
    expected_slip_mps: np.ndarray,
    quantum_mps: float,
) -> DerivedCheck:
    """One period of the test. Where every wheel slips the same way by several quanta (all
    braked, or all driven), a ground-speed sensor sits above (below) every wheel and so
    above any mean of them, while an ABS reference equals one of them or a mean (within two
    quanta). ``expected_slip_mps``: each wheel's expected slip, positive where it turns
    slower than the car (`DERIVED_SLIP_STIFFNESS`)."""
    least = DERIVED_SLIP_QUANTA * quantum_mps
    if not (np.all(expected_slip_mps >= least) or np.all(expected_slip_mps <= -least)):
        return chk
    w = np.asarray(wheel_speeds_mps, dtype=float)
    combos = [*w, float(np.mean(w)), float(np.max(w)), float(np.min(w))]
    if w.size == 4:
        combos += [float(np.mean(w[:2])), float(np.mean(w[2:]))]
    agrees = bool(np.min(np.abs(np.array(combos) - signal_mps)) <= 2.0 * quantum_mps)
    return DerivedCheck(chk.samples + 1, chk.agreeing + int(agrees))


def expected_slip_mps(speed_mps: float, road_torque_nm: np.ndarray, used: np.ndarray) -> np.ndarray:
    """Each wheel's slip for the wheel-derived test [m/s], signed as `check_derived` wants:
    positive for a wheel the road brakes (positive road torque)."""
    return abs(speed_mps) * used / DERIVED_SLIP_STIFFNESS * np.sign(road_torque_nm)


def looks_wheel_derived(chk: DerivedCheck) -> bool:
    """The verdict, once enough periods were compared."""
    return (
        chk.samples >= WHEEL_DERIVED_SAMPLES
        and chk.agreeing >= WHEEL_DERIVED_FRACTION * chk.samples
    )
