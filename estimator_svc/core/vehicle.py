"""The car around the estimated corners: loads, torques, and one observer design for all.

Each corner is a rigid wheel of rolling radius r_i under a normal load F_z,i, with a net
torque T_i = brake - drive (signed: a drive torque accelerates the wheel)::

    J dw_i = r_i F_x,i - T_i,    F_x,i = F_z,i mu_i(z_i, v - r_i w_i)

Normal loads move with the longitudinal specific force f (what an accelerometer reads, the
road grade's share of gravity included) [m/s^2]::

    F_z,i = share_i M g -/+ M f h_cg / (2 L)       (front -, rear +)

One observer design serves every corner, at a nominal radius r0 and load F_z0 (the model's
``wheel_radius_m`` and ``mass_kg`` g). Corner i maps onto it exactly by speed and torque:
with w' = w_i r_i / r0 the slip v - r0 w' and the bristle dynamics are the corner's own, and
with k_i = (r_i / r0)^2 F_z,i / F_z0 the torque::

    T'_i = r_i / (r0 k_i) T_i - (1 - 1 / k_i) J (r_i / r0) dw_i/dt

gives the nominal wheel the corner's acceleration per unit of friction. The wheel's own
angular acceleration is taken as the car's, dw_i/dt = a_x / r_i (it differs only while the
slip changes fast); the estimate of xi is then per unit of the corner's own load.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import GRAVITY_MPS2, QuarterVehicleParams

CORNERS = ("FL", "FR", "RL", "RR")
"""Corner names, in the order of their codes in the estimate frame (front left = 0)."""
FRONT = np.array([True, True, False, False])
"""Which corners (in `CORNERS` order) are on the front axle."""


@dataclass(frozen=True)
class CornerParams:
    """What differs between the corners of one car.

    Parameters
    ----------
    wheel_radius_m : float
        Rolling radius r_i [m].
    load_share : float
        Share of the car's weight this wheel carries at rest [-].
    brake_gain : float
        Factor on this corner's brake input (a total or an axle's brake split, a pressure
        gain that differs front and rear) [-].
    """

    wheel_radius_m: float
    load_share: float
    brake_gain: float

    def __post_init__(self) -> None:
        for name in ("wheel_radius_m", "load_share", "brake_gain"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"corner {name} must be finite and > 0, got {value!r}")


@dataclass(frozen=True)
class VehicleParams:
    """The whole car, as far as its corners' loads and torques need it.

    Parameters
    ----------
    mass_kg : float
        The car's mass M [kg].
    wheelbase_m : float
        Wheelbase L [m].
    cg_height_m : float
        Height of the centre of gravity h_cg [m].
    corners : tuple of CornerParams
        Per corner, in `CORNERS` order.
    driven : tuple of bool
        Which corners the drive torque reaches, in `CORNERS` order.
    rolling_resistance : float
        Rolling resistance coefficient c_rr (force c_rr M g) [-].
    air_drag_kg_per_m : float
        The car's air drag 0.5 rho Cd A [kg/m].
    """

    mass_kg: float
    wheelbase_m: float
    cg_height_m: float
    corners: tuple[CornerParams, CornerParams, CornerParams, CornerParams]
    driven: tuple[bool, bool, bool, bool]
    rolling_resistance: float
    air_drag_kg_per_m: float

    def __post_init__(self) -> None:
        for name in ("mass_kg", "wheelbase_m", "cg_height_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"vehicle {name} must be finite and > 0, got {value!r}")
        for name in ("rolling_resistance", "air_drag_kg_per_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"vehicle {name} must be finite and >= 0, got {value!r}")
        if len(self.corners) != len(CORNERS) or len(self.driven) != len(CORNERS):
            raise ValueError("a vehicle has four corners")
        if not any(self.driven):
            raise ValueError("at least one corner must be driven")
        total = sum(c.load_share for c in self.corners)
        if not math.isclose(total, 1.0, abs_tol=1e-6):
            raise ValueError(f"the corners' load shares must add up to 1, got {total:g}")

    @property
    def radius_m(self) -> np.ndarray:
        return np.array([c.wheel_radius_m for c in self.corners])

    @property
    def static_load_n(self) -> np.ndarray:
        """F_z,i at rest on a level road [N]."""
        return np.array([c.load_share for c in self.corners]) * self.mass_kg * GRAVITY_MPS2

    @property
    def brake_gain(self) -> np.ndarray:
        return np.array([c.brake_gain for c in self.corners])

    @property
    def driven_mask(self) -> np.ndarray:
        return np.array(self.driven, dtype=bool)


def normal_loads_n(vp: VehicleParams, specific_force_mps2: float) -> np.ndarray:
    """F_z,i under the longitudinal specific force f [m/s^2] (accelerating: f > 0, the front
    unloads) [N]; never below 5% of the static load (a wheel in the air is not modelled)."""
    shift = vp.mass_kg * specific_force_mps2 * vp.cg_height_m / (2.0 * vp.wheelbase_m)
    static = vp.static_load_n
    return np.maximum(static + np.where(FRONT, -shift, shift), 0.05 * static)


def drive_torque_from_forces_nm(
    vp: VehicleParams,
    specific_force_mps2: float,
    speed_mps: float,
    brake_nm: np.ndarray,
) -> float:
    """The total drive torque at the driven wheels that the force balance implies [N m], for
    a car with no drive torque on its bus: the tyres' total force M f + drag + rolling
    resistance, plus what the brakes take, times the driven wheels' radius."""
    r = vp.radius_m
    resist = vp.air_drag_kg_per_m * speed_mps * abs(speed_mps) + (
        vp.rolling_resistance * vp.mass_kg * GRAVITY_MPS2 * math.copysign(1.0, speed_mps)
    )
    force = vp.mass_kg * specific_force_mps2 + resist + float(np.sum(brake_nm / r))
    return force * float(np.mean(r[vp.driven_mask]))


def net_torques_nm(vp: VehicleParams, brake_nm: np.ndarray, drive_total_nm: float) -> np.ndarray:
    """T_i = brake - drive per corner [N m]: the drive torque split equally over the driven
    corners."""
    driven = vp.driven_mask
    drive = np.where(driven, drive_total_nm / float(np.count_nonzero(driven)), 0.0)
    return brake_nm - drive


@dataclass(frozen=True)
class CornerMap:
    """How each corner maps onto the one observer design (see the module docstring)."""

    radius_ratio: np.ndarray
    """r_i / r0 [-]."""
    nominal_load_n: float
    """F_z0 = the model's mass times g [N]."""
    wheel_inertia_kgm2: float
    """J of the model's rigid wheel [kg m^2]."""
    nominal_radius_m: float

    @classmethod
    def of(cls, vp: VehicleParams, model: QuarterVehicleParams) -> CornerMap:
        return cls(
            radius_ratio=vp.radius_m / model.wheel_radius_m,
            nominal_load_n=model.normal_load_n,
            wheel_inertia_kgm2=model.wheel_inertia_kgm2,
            nominal_radius_m=model.wheel_radius_m,
        )

    def wheel(self, wheel_radps: np.ndarray) -> np.ndarray:
        """w' = w_i r_i / r0 [rad/s]."""
        return wheel_radps * self.radius_ratio

    def torque(
        self,
        torque_nm: np.ndarray,
        load_n: np.ndarray,
        accel_mps2: float,
        wheel_accel_radps2: np.ndarray | None = None,
    ) -> np.ndarray:
        """T'_i for the nominal wheel [N m]. The wheel's inertia does not scale with its load:
        the part of it the mapping moves is J (1 - 1/k) dw'/dt, with dw'/dt the mapped wheel's
        measured angular acceleration where given (a wheel whose slip grows or heals turns
        much faster or slower than the car), else the car's a_x / r0."""
        k = self.radius_ratio * self.radius_ratio * load_n / self.nominal_load_n
        spin = (
            accel_mps2 / self.nominal_radius_m
            if wheel_accel_radps2 is None
            else wheel_accel_radps2 * self.radius_ratio
        )
        inertia = (1.0 - 1.0 / k) * self.wheel_inertia_kgm2 * spin
        return self.radius_ratio / k * torque_nm - inertia


def used_friction(
    vp: VehicleParams,
    torque_nm: np.ndarray,
    load_n: np.ndarray,
    accel_mps2: float,
    j_kgm2: float,
    wheel_accel_radps2: np.ndarray | None = None,
) -> np.ndarray:
    """|F_x,i| / F_z,i, the friction each tyre is using [-]: F_x,i = (T_i + J dw_i/dt) / r_i
    from the wheel's equation, with dw_i/dt the wheel's measured angular acceleration where
    given, else the car's a_x / r_i."""
    return np.abs(road_torque_nm(vp, torque_nm, accel_mps2, j_kgm2, wheel_accel_radps2)) / (
        vp.radius_m * load_n
    )


def used_friction_from_accel(
    vp: VehicleParams,
    torque_nm: np.ndarray,
    load_n: np.ndarray,
    specific_force_mps2: float,
    speed_mps: float,
) -> np.ndarray:
    """|F_x,i| / F_z,i with the tyres' total force from the accelerometer, M f plus the drag
    and the rolling resistance, shared among the corners as their net torques (brake minus
    drive) are [-]: the torque signals' scale drops out (a brake torque reading 30% high does
    not move it). Zero where the torques sum to nothing."""
    resist = vp.air_drag_kg_per_m * speed_mps * abs(speed_mps) + (
        vp.rolling_resistance * vp.mass_kg * GRAVITY_MPS2 * math.copysign(1.0, speed_mps)
    )
    total = vp.mass_kg * specific_force_mps2 + resist
    net = float(np.sum(torque_nm))
    if abs(net) < 1e-9:
        return np.zeros_like(load_n)
    return np.abs(total * torque_nm / net) / load_n


def road_torque_nm(
    vp: VehicleParams,
    torque_nm: np.ndarray,
    accel_mps2: float,
    j_kgm2: float,
    wheel_accel_radps2: np.ndarray | None = None,
) -> np.ndarray:
    """The torque the road exerts on each wheel, F_x,i r_i = T_i + J dw_i/dt [N m] (positive:
    it brakes the car, the wheel turning slower than the car's speed; negative: traction)."""
    spin = accel_mps2 / vp.radius_m if wheel_accel_radps2 is None else wheel_accel_radps2
    return torque_nm + j_kgm2 * spin
