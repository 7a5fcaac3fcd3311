"""Constants the recovery takes from the observer design, computed once."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..params import QuarterVehicleParams

MU_MAX = 2.0
"""Largest friction coefficient a tyre on a road reaches [-] (racing slicks on dry asphalt
approach 1.8): xi is never estimated below the value that would give more."""
XI_MAX = 40.0
"""Largest xi the estimate takes [-]: a friction level of h / 40, below 0.013 with the paper's
tyre, is glare ice at its wettest (ice is about xi = 8)."""

NOISE_ESTIMATE_TIME_S = 0.5
"""Time constant of the online noise estimates (wheel speed, slip and bristle moments) [s]."""


@dataclass(frozen=True)
class RecoveryContext:
    """Constants the recovery takes from the observer design (see `estimator.build_estimator`)."""

    params: QuarterVehicleParams
    period_s: float
    e1: float
    smoothing_s: float
    """Effective smoothing time constant of vr and z [s]."""
    dvr_ds: float
    """a: how a sliding-output error moves vr_hat in the sliding mode [-]."""
    dz_ds: float
    """b: how a sliding-output error moves z_hat in the sliding mode [s]."""
    sliding_sigma_mps: float
    """Declared noise of the sliding output [m/s]."""
    vr_slow_sigma_mps: float
    """Steady standard deviation of the slow (reduced-order) part of the slip error [m/s]."""
    vr_slow_time_s: float
    """Correlation time of that error [s]."""
    self_gain: tuple[float, float]
    """(g0, g1): A_bar_11(w) = g0 + g1 |w| [1/s]."""
    correction_smoothing_s: float
    """Time constant of the smoother of s in the integral's correction term [s]."""
    r_design: float
    """Design variance of one block mean of the integrated injection [m^2]."""
    block_steps: int
    """Observer steps per Kalman update."""
    xi_min: float = field(init=False)
    """Smallest physical xi [-]: the friction h(vr) / xi can reach at most `MU_MAX`."""
    smooth_gain: float = field(init=False)
    """Gain per step of the first-order smoothing of vr, z and the regressor [-]."""
    correction_gain: float = field(init=False)
    """Gain per step of the smoother of s in the correction term [-]."""
    noise_gain: float = field(init=False)
    """Gain per step of the running noise moments [-]."""
    hp_gain: float = field(init=False)
    """`_hp_gain` of ``smooth_gain``: white noise's variance per unit of its high-passed part."""

    def __post_init__(self) -> None:
        # Constants of every step, computed once (the single-corner step is timed in us).
        h = self.period_s
        a = h / (self.smoothing_s + h)
        object.__setattr__(self, "smooth_gain", a)
        object.__setattr__(self, "correction_gain", h / (self.correction_smoothing_s + h))
        object.__setattr__(self, "noise_gain", h / (NOISE_ESTIMATE_TIME_S + h))
        object.__setattr__(self, "hp_gain", _hp_gain(a))
        object.__setattr__(self, "xi_min", self.params.static_friction / MU_MAX)


def _hp_gain(a: float) -> float:
    """1 / var(x - (2 F - F^2) x) for unit white noise x and F a first-order filter of gain a.

    The residual's impulse response is delta - (2 F - F^2); its energy is computed from
    the filters' geometric series: F has energy a^2 / (1 - r^2) with r = 1 - a.
    """
    r = 1.0 - a
    f1 = a * a / (1.0 - r * r)  # sum f_k^2
    # F^2 has impulse response a^2 (k + 1) r^k; its energy and cross terms in closed form.
    f2 = a**4 * (1.0 + r * r) / (1.0 - r * r) ** 3
    c01 = a  # <delta, F> = f_0 = a
    c02 = a * a  # <delta, F^2> = a^2
    c12 = a**3 / (1.0 - r * r) ** 2  # <F, F^2> = sum a r^k a^2 (k + 1) r^k
    energy = 1.0 - 4.0 * c01 + 2.0 * c02 + 4.0 * f1 - 4.0 * c12 + f2
    return 1.0 / energy
