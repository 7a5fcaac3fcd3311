"""What the sensors report: sampling, holding, noise and quantisation.

The plant is sampled on the observer's grid; each signal has its own rate
(an integer divisor of the observer rate) and between its samples the last
value is held, with a flag saying whether a sample is fresh. Noise models:

* ``none``: exact values;
* ``paper``: each output sample multiplied by (1 + U(-level, level)),
  independently (the paper's +/-5% test); brake torque exact;
* ``realistic``: Gaussian noise (speed 0.1 m/s, wheel 0.02 rad/s) then
  rounding to the DBC's resolution; brake torque rounded only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .plant import PlantState
from .scenarios import (
    REALISTIC_SPEED_SIGMA_MPS,
    REALISTIC_WHEEL_SIGMA_RADPS,
    NoiseModel,
    SensorSpec,
    Truth,
)


@dataclass(frozen=True)
class Measurements:
    """Sensor signals on the observer's grid (held between their own samples).

    Attributes
    ----------
    t_s : ndarray (K,)
        Observer step times [s].
    v_mps, wr_radps, tb_nm : ndarray (K,)
        Held measurements.
    fresh_v, fresh_wr, fresh_tb : ndarray of bool (K,)
        Whether each signal has a new sample at the step.
    """

    t_s: np.ndarray
    v_mps: np.ndarray
    wr_radps: np.ndarray
    tb_nm: np.ndarray
    fresh_v: np.ndarray
    fresh_wr: np.ndarray
    fresh_tb: np.ndarray


def _divisor(observer_rate_hz: float, signal_rate_hz: float, name: str) -> int:
    """Observer steps per sample of a signal.

    Signals faster than the observer are taken every step.
    """
    if signal_rate_hz >= observer_rate_hz:
        return 1
    ratio = observer_rate_hz / signal_rate_hz
    if abs(ratio - round(ratio)) > 1e-9:
        raise ValueError(
            f"{name} rate {signal_rate_hz:g} Hz must divide "
            f"the observer rate {observer_rate_hz:g} Hz"
        )
    return int(round(ratio))


def _hold(values: np.ndarray, every: int) -> tuple[np.ndarray, np.ndarray]:
    """Hold every ``every``-th value; return held values and freshness flags."""
    idx = (np.arange(values.shape[0]) // every) * every
    fresh = np.arange(values.shape[0]) % every == 0
    return values[idx], fresh


def measure(truth: Truth, spec: SensorSpec, observer_rate_hz: float) -> Measurements:
    """Sample, hold, corrupt and quantise the plant outputs for an observer at a given rate.

    Parameters
    ----------
    truth : Truth
        The plant trajectory sampled at the observer rate.
    spec : SensorSpec
        Noise model and rates.
    observer_rate_hz : float
        Observer rate [Hz]; must equal the rate at which ``truth`` was sampled.
    """
    dt = float(truth.t_s[1] - truth.t_s[0])
    if not math.isclose(dt * observer_rate_hz, 1.0, rel_tol=1e-6):
        raise ValueError("truth must be sampled at the observer rate")
    rng = np.random.default_rng(spec.seed)
    v = truth.x[:, PlantState.V].copy()
    w = truth.x[:, PlantState.WR].copy()
    tb = truth.x[:, PlantState.TB].copy()
    n = v.shape[0]
    if spec.model is NoiseModel.PAPER:
        v = v * (1.0 + rng.uniform(-spec.level, spec.level, n))
        w = w * (1.0 + rng.uniform(-spec.level, spec.level, n))
    elif spec.model is NoiseModel.REALISTIC:
        v = v + rng.normal(0.0, REALISTIC_SPEED_SIGMA_MPS, n)
        w = w + rng.normal(0.0, REALISTIC_WHEEL_SIGMA_RADPS, n)
        v = np.round(v / spec.speed_lsb_mps) * spec.speed_lsb_mps
        w = np.round(w / spec.wheel_lsb_radps) * spec.wheel_lsb_radps
        tb = np.round(tb / spec.brake_lsb_nm) * spec.brake_lsb_nm
    v, fv = _hold(v, _divisor(observer_rate_hz, spec.speed_rate_hz, "speed"))
    w, fw = _hold(w, _divisor(observer_rate_hz, spec.wheel_rate_hz, "wheel speed"))
    tb, fb = _hold(tb, _divisor(observer_rate_hz, spec.brake_rate_hz, "brake torque"))
    return Measurements(truth.t_s, v, w, tb, fv, fw, fb)


def sensor_sigmas(
    spec: SensorSpec, typical_speed_mps: float, typical_wheel_radps: float
) -> tuple[float, float]:
    """Standard deviations of the speed and wheel signals under a noise model.

    For the estimator's design.

    Parameters
    ----------
    spec : SensorSpec
        Noise model.
    typical_speed_mps, typical_wheel_radps : float
        Signal levels at which multiplicative noise is expressed [m/s], [rad/s].
    """
    if spec.model is NoiseModel.PAPER:
        k = spec.level / math.sqrt(3.0)
        return k * typical_speed_mps, k * typical_wheel_radps
    if spec.model is NoiseModel.REALISTIC:
        return (
            math.hypot(REALISTIC_SPEED_SIGMA_MPS, spec.speed_lsb_mps / math.sqrt(12.0)),
            math.hypot(REALISTIC_WHEEL_SIGMA_RADPS, spec.wheel_lsb_radps / math.sqrt(12.0)),
        )
    return REALISTIC_SPEED_SIGMA_MPS, REALISTIC_WHEEL_SIGMA_RADPS
