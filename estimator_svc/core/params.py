"""Physical parameters of the quarter-vehicle, torsional-tyre and LuGre model.

Values are those of Rath et al. (2014), section 4.1, with the choices below for
what the paper leaves open:

* ``wheel_radius_m = 0.3``. The paper lists r twice (0.3 and 0.315 m). 0.3 m is
  the value consistent with its initial state (v = 30 m/s, w = 100 rad/s).
* ``stribeck_velocity_mps = 12.5``. Not given in the paper; this is the value
  of Canudas de Wit and Tsiotras (CDC 1999). Identified tyre sets give about
  6.57 m/s; `STRIBECK_VELOCITY_IDENTIFIED_MPS` is offered for sensitivity runs.
* ``air_drag_kg_per_m = 0.1``. Not given; 0.5 * rho * Cd * A / 4 for a
  passenger car (rho = 1.2, Cd = 0.3, A = 2.2 m^2) is 0.099 kg/m.
* Units the paper prints wrongly are corrected: Ct is N m s/rad, Kt N m/rad.

All quantities are SI. Nothing here has a hidden default: `paper_parameters`
is the one place where the numbers live.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

GRAVITY_MPS2 = 9.81
"""Acceleration due to gravity [m/s^2]."""

STRIBECK_VELOCITY_CDC1999_MPS = 12.5
"""Stribeck velocity of Canudas de Wit and Tsiotras (1999) [m/s]."""

STRIBECK_VELOCITY_IDENTIFIED_MPS = 6.57
"""Stribeck velocity identified on real tyre sets [m/s]; for sensitivity runs."""

XI_DRY = 1.0
XI_WET = 2.5
XI_SNOW = 4.0
XI_ICE = 8.0
"""Road adhesion coefficients xi [-] used by the paper (dry, wet, snow) and for ice."""


@dataclass(frozen=True)
class QuarterVehicleParams:
    """Parameters of the quarter vehicle with a torsional tyre and LuGre friction.

    Parameters
    ----------
    mass_kg : float
        Quarter-vehicle mass m [kg].
    gravity_mps2 : float
        Gravitational acceleration g [m/s^2].
    torsional_damping_nms_per_rad : float
        Ring-hub torsional damping Ct [N m s/rad].
    torsional_stiffness_nm_per_rad : float
        Ring-hub torsional stiffness Kt [N m/rad].
    wheel_radius_m : float
        Effective rolling radius r [m].
    hub_inertia_kgm2 : float
        Hub (rim) inertia Jw [kg m^2].
    ring_inertia_kgm2 : float
        Ring (tread) inertia Jr [kg m^2].
    rolling_resistance_s_per_m : float
        Rolling resistance sigma_v [s/m]; the force is sigma_v * m * g * v.
    lugre_stiffness_per_m : float
        Normalised LuGre bristle stiffness sigma0 [1/m].
    lugre_damping_s_per_m : float
        Normalised LuGre bristle damping sigma1 [s/m].
    lugre_viscous_s_per_m : float
        Normalised viscous friction sigma2 [s/m].
    coulomb_friction : float
        Coulomb friction level mu_c [-].
    static_friction : float
        Static friction level mu_s [-], mu_s >= mu_c.
    load_distribution_per_m : float
        Contact-patch load distribution constant kappa [1/m].
    stribeck_velocity_mps : float
        Stribeck velocity vs [m/s].
    air_drag_kg_per_m : float
        Quarter-vehicle aerodynamic drag coefficient Cav [kg/m].
    """

    mass_kg: float
    gravity_mps2: float
    torsional_damping_nms_per_rad: float
    torsional_stiffness_nm_per_rad: float
    wheel_radius_m: float
    hub_inertia_kgm2: float
    ring_inertia_kgm2: float
    rolling_resistance_s_per_m: float
    lugre_stiffness_per_m: float
    lugre_damping_s_per_m: float
    lugre_viscous_s_per_m: float
    coulomb_friction: float
    static_friction: float
    load_distribution_per_m: float
    stribeck_velocity_mps: float
    air_drag_kg_per_m: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{f.name} must be a finite number, got {value!r}")
        positive = [f.name for f in fields(self) if f.name != "air_drag_kg_per_m"]
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.air_drag_kg_per_m < 0.0:
            raise ValueError(f"air_drag_kg_per_m must be >= 0, got {self.air_drag_kg_per_m!r}")
        if self.static_friction < self.coulomb_friction:
            raise ValueError(
                "static_friction must be >= coulomb_friction, got "
                f"{self.static_friction!r} < {self.coulomb_friction!r}"
            )

    @property
    def normal_load_n(self) -> float:
        """Static normal load FN = m g [N]."""
        return self.mass_kg * self.gravity_mps2

    @property
    def wheel_inertia_kgm2(self) -> float:
        """Rigid-wheel inertia J = Jw + Jr [kg m^2]."""
        return self.hub_inertia_kgm2 + self.ring_inertia_kgm2

    def with_changes(self, **changes: float) -> QuarterVehicleParams:
        """Return a copy with the given fields replaced (validated again)."""
        return replace(self, **changes)


def paper_parameters() -> QuarterVehicleParams:
    """Return the parameters of Rath et al. (2014), section 4.1, with the choices above."""
    return QuarterVehicleParams(
        mass_kg=510.0,
        gravity_mps2=GRAVITY_MPS2,
        torsional_damping_nms_per_rad=88.0,
        torsional_stiffness_nm_per_rad=1.65e6,
        wheel_radius_m=0.3,
        hub_inertia_kgm2=1.0,
        ring_inertia_kgm2=0.093,
        rolling_resistance_s_per_m=0.005,
        lugre_stiffness_per_m=100.0,
        lugre_damping_s_per_m=0.7,
        lugre_viscous_s_per_m=0.011,
        coulomb_friction=0.35,
        static_friction=0.5,
        load_distribution_per_m=5.833,
        stribeck_velocity_mps=STRIBECK_VELOCITY_CDC1999_MPS,
        air_drag_kg_per_m=0.1,
    )
