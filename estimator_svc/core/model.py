"""Quarter-vehicle model of Rath et al. (2014), physical and state-space forms.

States ``x = [v, ww, wr, th, z]`` (index with `State`): vehicle speed v [m/s],
hub angular speed ww [rad/s], ring angular speed wr [rad/s], ring-hub twist th
[rad], LuGre bristle state z [m]. Input: brake torque Tb [N m]. Outputs:
``y = [v, wr]``. Unknown: the road adhesion coefficient xi(t) [-].

Physical equations (2)-(4)::

    vr     = v - r wr
    h(vr)  = mu_c + (mu_s - mu_c) exp(-sqrt(|vr / vs|))
    dz     = vr - sigma0 xi |vr| z / h(vr) - kappa r |wr| z
    Fx     = FN (sigma0 z + sigma1 dz + sigma2 vr)
    m dv   = -Fx - Cav v^2 - sigma_v m g v
    Jw dww = Kt th + Ct (wr - ww) - Tb
    Jr dwr = r Fx - Kt th - Ct (wr - ww)
    dth    = wr - ww

State-space form (5)-(9)::

    dx = Ap x + Bp(x, Tb) + Ep f3(x, t),     y = Cp x
    f1 = Cav v^2,   f2 = kappa r |wr| z,   f3 = xi |v - r wr| z / h(v - r wr)

Coordinates that separate the unknown input (11): for a sliding output row
``c`` with ``c Ep != 0`` the map ``x_bar = T x`` has ``x_bar[0] = c x`` and
rows ``N`` with ``N Ep = 0``, so f3 drives only the first coordinate.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from enum import IntEnum
from typing import overload

import numpy as np

from . import _num
from .params import QuarterVehicleParams


class State(IntEnum):
    """Index of each component of the state vector."""

    V = 0
    WW = 1
    WR = 2
    TH = 3
    Z = 4


N_STATES = len(State)


class Output(IntEnum):
    """Index of each measured output."""

    V = 0
    WR = 1


@overload
def stribeck(
    vr_mps: float, p: QuarterVehicleParams, velocity_mps: float | None = None
) -> float: ...
@overload
def stribeck(
    vr_mps: np.ndarray, p: QuarterVehicleParams, velocity_mps: float | np.ndarray | None = None
) -> np.ndarray: ...
def stribeck(
    vr_mps: _num.Num, p: QuarterVehicleParams, velocity_mps: float | np.ndarray | None = None
) -> _num.Num:
    """Stribeck curve h(vr) [-] of the LuGre model (4).

    Parameters
    ----------
    vr_mps : float or ndarray
        Slip velocity v - r wr [m/s].
    p : QuarterVehicleParams
        Model parameters.
    velocity_mps : float or ndarray, optional
        Stribeck velocity in place of ``p``'s (an estimate of it, or one per slip
        velocity) [m/s].
    """
    vs = p.stribeck_velocity_mps if velocity_mps is None else velocity_mps
    ratio = abs(vr_mps) / vs
    return p.coulomb_friction + (p.static_friction - p.coulomb_friction) * _num.exp(
        -_num.sqrt(ratio)
    )


def physical_rhs(
    x: np.ndarray, brake_torque_nm: float, xi: float, p: QuarterVehicleParams
) -> np.ndarray:
    """Time derivative of the state from the physical equations (2)-(4).

    Parameters
    ----------
    x : ndarray, shape (5,)
        State vector [v, ww, wr, th, z].
    brake_torque_nm : float
        Brake torque Tb on the hub [N m].
    xi : float
        Road adhesion coefficient [-].
    p : QuarterVehicleParams
        Model parameters.
    """
    v, ww, wr, th, z = (float(c) for c in x)
    r = p.wheel_radius_m
    vr = v - r * wr
    h = stribeck(vr, p)
    dz = (
        vr
        - p.lugre_stiffness_per_m * xi * abs(vr) * z / h
        - p.load_distribution_per_m * r * abs(wr) * z
    )
    fx = p.normal_load_n * (
        p.lugre_stiffness_per_m * z + p.lugre_damping_s_per_m * dz + p.lugre_viscous_s_per_m * vr
    )
    twist_torque = p.torsional_stiffness_nm_per_rad * th + p.torsional_damping_nms_per_rad * (
        wr - ww
    )
    dv = (
        -fx
        - p.air_drag_kg_per_m * v * v
        - p.rolling_resistance_s_per_m * p.mass_kg * p.gravity_mps2 * v
    ) / p.mass_kg
    dww = (twist_torque - brake_torque_nm) / p.hub_inertia_kgm2
    dwr = (r * fx - twist_torque) / p.ring_inertia_kgm2
    return np.array([dv, dww, dwr, wr - ww, dz])


class ModelKind(enum.Enum):
    """Which form of the wheel (and of the vehicle speed) the observer's model uses."""

    FULL = "full"
    """The paper's five states: hub and ring joined by the torsional spring."""
    RIGID = "rigid"
    """Three states [v, w, z]: one rigid wheel, J = Jw + Jr, twist quasi-static."""
    CORNER = "corner"
    """The rigid wheel as one corner of a car: ``dv = a_x`` with the car's acceleration a_x
    measured (an input), instead of this wheel's own force decelerating a quarter car. The
    unknown input then drives only the wheel and the bristle state."""


@dataclass(frozen=True)
class ModelIndex:
    """Positions of the physical quantities in a model's state vector."""

    v: int
    wheel: int
    """The measured wheel speed (ring speed in the full model)."""
    hub: int
    """Where the brake torque acts (hub in the full model)."""
    z: int


FULL_INDEX = ModelIndex(v=State.V, wheel=State.WR, hub=State.WW, z=State.Z)
RIGID_INDEX = ModelIndex(v=0, wheel=1, hub=1, z=2)


@dataclass(frozen=True)
class StateSpace:
    """Linear part and input directions of the state-space form (5)-(9).

    ``dx = A x + brake_dir Tb + drag_dir v^2 + f2_dir |w| z + e f3``,
    ``y = c x``. For `ModelKind.FULL` these are Ap, Bp and Ep of the paper with
    f2 = kappa r |wr| z written out; for `ModelKind.RIGID` the same model with
    Kt -> infinity (hub and ring as one body of inertia Jw + Jr).

    Attributes
    ----------
    kind : ModelKind
        Full or rigid-wheel model.
    a : ndarray, shape (n, n)
        Ap.
    e : ndarray, shape (n,)
        Ep, the direction in which the unknown input f3 enters.
    c : ndarray, shape (2, n)
        Cp, selecting the outputs [v, w].
    brake_dir, drag_dir, f2_dir : ndarray, shape (n,)
        Directions of Tb [N m], the auxiliary input and |w| z [rad m/s] in Bp. The auxiliary
        input is v^2 [m^2/s^2] (air drag) for `ModelKind.FULL` and `ModelKind.RIGID`, and the
        car's acceleration a_x [m/s^2] for `ModelKind.CORNER`.
    index : ModelIndex
        Positions of v, the measured wheel speed, the braked body and z.
    params : QuarterVehicleParams
        The parameters the matrices were built from.
    """

    kind: ModelKind
    a: np.ndarray
    e: np.ndarray
    c: np.ndarray
    brake_dir: np.ndarray
    drag_dir: np.ndarray
    f2_dir: np.ndarray
    index: ModelIndex
    params: QuarterVehicleParams

    @property
    def n(self) -> int:
        """Number of states."""
        return int(self.a.shape[0])

    @property
    def e1(self) -> float:
        """E1 = sigma1 sigma0 g [1/s]: the unknown input's gain on dv of the quarter car, and the
        scale of the injection nu = E1 f3 for every model (the corner model's dv carries no
        unknown input, but its scaled sliding output does)."""
        p = self.params
        return p.lugre_damping_s_per_m * p.lugre_stiffness_per_m * p.gravity_mps2

    @property
    def accel_input(self) -> bool:
        """Whether the auxiliary input is the car's acceleration (else v^2, the air drag)."""
        return self.kind is ModelKind.CORNER

    @property
    def wheel_inertia_kgm2(self) -> float:
        """Inertia of the body whose speed is measured [kg m^2]."""
        if self.kind is ModelKind.FULL:
            return self.params.ring_inertia_kgm2
        return self.params.wheel_inertia_kgm2

    def nonlinear_input(
        self, x: np.ndarray, brake_torque_nm: float, accel_mps2: float = 0.0
    ) -> np.ndarray:
        """Bp(x, Tb) of (5) for one state vector (with the car's acceleration [m/s^2] as the
        auxiliary input of the corner model)."""
        i = self.index
        v, w, z = float(x[i.v]), float(x[i.wheel]), float(x[i.z])
        aux = accel_mps2 if self.accel_input else v * v
        return self.brake_dir * brake_torque_nm + self.drag_dir * aux + self.f2_dir * (abs(w) * z)

    def rhs(
        self, x: np.ndarray, brake_torque_nm: float, xi: float, accel_mps2: float = 0.0
    ) -> np.ndarray:
        """Time derivative of the state from the state-space form (5)."""
        i = self.index
        p = self.params
        vr = float(x[i.v] - p.wheel_radius_m * x[i.wheel])
        f3 = xi * abs(vr) * float(x[i.z]) / stribeck(vr, p)
        return self.a @ x + self.nonlinear_input(x, brake_torque_nm, accel_mps2) + self.e * f3


def state_space(p: QuarterVehicleParams, kind: ModelKind = ModelKind.FULL) -> StateSpace:
    """Build Ap, Bp and Ep of (5)-(9) (or of the rigid-wheel model) from the parameters."""
    g, r, fn, m = p.gravity_mps2, p.wheel_radius_m, p.normal_load_n, p.mass_kg
    s0, s1, s2 = p.lugre_stiffness_per_m, p.lugre_damping_s_per_m, p.lugre_viscous_s_per_m
    s12 = s1 + s2
    kr = p.load_distribution_per_m * r
    a11 = -(s12 * g + p.rolling_resistance_s_per_m * g)
    a13 = s12 * g * r
    if kind is ModelKind.FULL:
        ct, kt = p.torsional_damping_nms_per_rad, p.torsional_stiffness_nm_per_rad
        jw, jr = p.hub_inertia_kgm2, p.ring_inertia_kgm2
        a31 = s12 * r * fn / jr
        a33 = -(ct + s12 * fn * r * r) / jr
        a = np.array(
            [
                [a11, 0.0, a13, 0.0, -s0 * g],
                [0.0, -ct / jw, ct / jw, kt / jw, 0.0],
                [a31, ct / jr, a33, -kt / jr, r * fn * s0 / jr],
                [0.0, -1.0, 1.0, 0.0, 0.0],
                [1.0, 0.0, -r, 0.0, 0.0],
            ]
        )
        e = np.array([s1 * s0 * g, 0.0, -r * fn * s1 * s0 / jr, 0.0, -s0])
        index = FULL_INDEX
        j_wheel, j_hub = jr, jw
    else:
        j = p.wheel_inertia_kgm2
        a = np.array(
            [
                [a11, a13, -s0 * g],
                [s12 * r * fn / j, -s12 * fn * r * r / j, r * fn * s0 / j],
                [1.0, -r, 0.0],
            ]
        )
        e = np.array([s1 * s0 * g, -r * fn * s1 * s0 / j, -s0])
        if kind is ModelKind.CORNER:
            # dv = a_x: the car's speed follows its measured acceleration, not this wheel's
            # force; the wheel and the bristle state keep the rigid model's equations.
            a[0] = 0.0
            e[0] = 0.0
        index = RIGID_INDEX
        j_wheel, j_hub = j, j
    n = a.shape[0]
    brake_dir = np.zeros(n)
    brake_dir[index.hub] = -1.0 / j_hub
    drag_dir = np.zeros(n)
    f2_dir = np.zeros(n)
    if kind is ModelKind.CORNER:
        drag_dir[index.v] = 1.0
    else:
        drag_dir[index.v] = -p.air_drag_kg_per_m / m
        f2_dir[index.v] = s1 * fn * kr / m
    f2_dir[index.wheel] = -r * s1 * fn * kr / j_wheel
    f2_dir[index.z] = -kr
    c = np.zeros((len(Output), n))
    c[Output.V, index.v] = 1.0
    c[Output.WR, index.wheel] = 1.0
    return StateSpace(kind, a, e, c, brake_dir, drag_dir, f2_dir, index, p)


def rigid_twist_rad(
    p: QuarterVehicleParams, brake_torque_nm: _num.Num, friction_force_n: _num.Num
) -> _num.Num:
    """Quasi-static ring-hub twist of the rigid-wheel model [rad].

    With hub and ring at one angular acceleration a = (r Fx - Tb) / J, the hub
    equation gives Kt th = Tb + Jw a = (Jr Tb + Jw r Fx) / J.
    """
    j = p.wheel_inertia_kgm2
    return (
        p.ring_inertia_kgm2 * brake_torque_nm
        + p.hub_inertia_kgm2 * p.wheel_radius_m * friction_force_n
    ) / (j * p.torsional_stiffness_nm_per_rad)


def separating_transform(e: np.ndarray, sliding_row: np.ndarray) -> np.ndarray:
    """Transformation T of (11) for a sliding output ``s = sliding_row @ x``.

    Row 0 of T is ``sliding_row``; the other rows are the unit rows of the
    remaining states minus the multiple of ``sliding_row`` that cancels the
    unknown-input direction, so ``T @ e = [sliding_row @ e, 0, 0, 0, 0]``.

    Parameters
    ----------
    e : ndarray, shape (n,)
        Unknown-input direction Ep.
    sliding_row : ndarray, shape (n,)
        Output row whose error is driven to zero by the sliding mode; it must
        select a single state (a scaled unit row) with ``sliding_row @ e != 0``.
    """
    n = e.shape[0]
    gain = float(sliding_row @ e)
    if gain == 0.0:
        raise ValueError("the sliding output does not see the unknown input (c E = 0)")
    pivots = np.flatnonzero(sliding_row)
    if pivots.size != 1:
        raise ValueError("the sliding output must select a single state")
    others = [i for i in range(n) if i != int(pivots[0])]
    t = np.zeros((n, n))
    t[0] = sliding_row
    for row, i in enumerate(others, start=1):
        t[row, i] = 1.0
        t[row] -= (e[i] / gain) * sliding_row
    return t
