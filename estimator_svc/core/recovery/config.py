"""Tuning of the xi recovery, and the classes of road surface it publishes."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

Z90 = 1.6448536269514722
"""Two-sided 90% quantile of the standard normal: the band is xi +/- Z90 std."""

VALID_HALF_WIDTH = 0.165
"""Widest 90% band of a valid estimate, as a fraction of xi either side (``[estimator]
valid_half_width``)."""

STRIBECK_LOW_MPS = 5.0
STRIBECK_HIGH_MPS = 15.0
"""Where a tyre's Stribeck velocity lies unless the configuration says otherwise: identified
passenger-car tyre sets give about 6.6 m/s, Canudas de Wit and Tsiotras (1999) use 12.5."""


class Recovery(enum.Enum):
    """How xi is recovered from the injection."""

    POINTWISE = "pointwise"
    INTEGRAL_KF = "integral-kf"


class SurfaceClass(enum.IntEnum):
    """Road surface classes published with the estimate (values are the DBC codes)."""

    UNKNOWN = 0
    DRY = 1
    WET = 2
    SNOW = 3
    ICE = 4


# Class boundaries are the geometric means of neighbouring reference xi values
# (dry 1, wet 2.5, snow 4, ice 8).
SURFACE_BOUNDS = (
    (math.sqrt(1.0 * 2.5), SurfaceClass.DRY),
    (math.sqrt(2.5 * 4.0), SurfaceClass.WET),
    (math.sqrt(4.0 * 8.0), SurfaceClass.SNOW),
)


def classify_surface(xi: float, valid: bool) -> SurfaceClass:
    """Surface class of a published estimate (UNKNOWN unless valid)."""
    if not valid or not math.isfinite(xi):
        return SurfaceClass.UNKNOWN
    for bound, cls in SURFACE_BOUNDS:
        if xi < bound:
            return cls
    return SurfaceClass.ICE


@dataclass(frozen=True)
class RecoveryConfig:
    """Tuning of the xi recovery; every threshold carries its unit.

    Parameters
    ----------
    kind : Recovery
        Pointwise (31) or the integral Kalman filter.
    smoothing_s : float
        Time constant of the first-order smoothing of nu, vr and z [s].
    block_s : float
        Time between Kalman updates [s] (rounded to whole observer steps, at least one).
    min_slip_mps : float
        |vr| below which xi is not observable [m/s].
    min_bristle_m : float
        |z| below which xi is not observable [m].
    xi_prior : float
        Prior mean of xi [-].
    xi_prior_std : float
        Prior standard deviation of xi [-].
    xi_random_walk_per_sqrt_s : float
        Random-walk intensity of xi while observable [1/sqrt(s)].
    xi_unobserved_walk_per_sqrt_s : float
        Random-walk intensity of xi while not observable (the road may change
        unseen) [1/sqrt(s)].
    max_lag_fraction : float
        Largest difference between the smoothed slip and its lag-free estimate,
        as a fraction of the slip, for xi to count as observable [-].
    f3_relative_noise : float
        Relative error of one block's f3 increment beyond the measurement noise [-].
    xi_relative_floor : float
        Relative standard deviation added to the published band for model error [-].
    valid_relative_std : float
        Largest relative standard deviation of a published (valid) estimate [-].
    stribeck_range_mps : tuple of float
        Where the tyre's Stribeck velocity may lie [m/s]. The band carries the bias of any
        value in it against the model's; (v, v) with the model's v takes it as known.
    cusum_drift : float
        CUSUM reference value k, in standard deviations of the innovation.
    cusum_threshold : float
        CUSUM alarm threshold H, in standard deviations.
    xi_jump_std : float
        Standard deviation added to xi when a surface change is detected [-].
    min_noise_fraction : float
        Floor of the adaptive measurement noise as a fraction of its design value [-].
    """

    kind: Recovery
    smoothing_s: float
    block_s: float
    min_slip_mps: float
    min_bristle_m: float
    xi_prior: float
    xi_prior_std: float
    xi_random_walk_per_sqrt_s: float
    xi_unobserved_walk_per_sqrt_s: float
    max_lag_fraction: float
    f3_relative_noise: float
    xi_relative_floor: float
    valid_relative_std: float
    cusum_drift: float
    cusum_threshold: float
    xi_jump_std: float
    min_noise_fraction: float
    stribeck_range_mps: tuple[float, float] = (STRIBECK_LOW_MPS, STRIBECK_HIGH_MPS)

    def __post_init__(self) -> None:
        positive = (
            "smoothing_s",
            "min_slip_mps",
            "min_bristle_m",
            "xi_prior",
            "xi_prior_std",
            "valid_relative_std",
            "cusum_threshold",
            "xi_jump_std",
            "min_noise_fraction",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"recovery {name} must be finite and > 0, got {value!r}")
        for name in (
            "xi_random_walk_per_sqrt_s",
            "xi_unobserved_walk_per_sqrt_s",
            "max_lag_fraction",
            "f3_relative_noise",
            "xi_relative_floor",
            "cusum_drift",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"recovery {name} must be finite and >= 0, got {value!r}")
        if not (math.isfinite(self.block_s) and self.block_s > 0.0):
            raise ValueError(f"recovery block_s must be finite and > 0, got {self.block_s!r}")
        lo, hi = self.stribeck_range_mps
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= hi):
            raise ValueError(
                f"recovery stribeck_range_mps must be finite with 0 < low <= high, "
                f"got {self.stribeck_range_mps!r}"
            )


def default_recovery_config(kind: Recovery = Recovery.INTEGRAL_KF) -> RecoveryConfig:
    """Defaults used by the service and the benchmark."""
    return RecoveryConfig(
        kind=kind,
        smoothing_s=0.01,
        block_s=0.01,
        min_slip_mps=0.03,
        min_bristle_m=5e-5,
        xi_prior=2.5,
        xi_prior_std=2.0,
        xi_random_walk_per_sqrt_s=0.02,
        xi_unobserved_walk_per_sqrt_s=0.5,
        max_lag_fraction=0.25,
        f3_relative_noise=0.02,
        # Model error beyond the Stribeck velocity's (which has a term of its own).
        xi_relative_floor=0.02,
        valid_relative_std=VALID_HALF_WIDTH / Z90,
        cusum_drift=1.0,
        cusum_threshold=12.0,
        xi_jump_std=2.0,
        min_noise_fraction=0.05,
    )
