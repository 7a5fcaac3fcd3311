"""The simulated whole car: four torsional-tyre corners with LuGre friction on one body.

One longitudinal vehicle speed ``v`` is shared by the corners FL, FR, RL, RR
(index ``i``); each corner has the quarter car's torsional tyre and LuGre
bristle, its own road adhesion ``xi_i(t)``, its own brake actuator and its own
normal load. The driven axle's wheels share one drive torque. No lateral or
yaw motion: a split-mu road's yaw moment is not modelled.

State ``q = [v, td, ww_i, wr_i, th_i, z_i, tb_i]`` (``i`` = FL, FR, RL, RR)::

    vr_i   = v - r_i wr_i
    h_i    = mu_c + (mu_s - mu_c) exp(-sqrt(|vr_i| / vs))
    dz_i   = vr_i - sigma0 xi_i(t) |vr_i| z_i / h_i - kappa r_i |wr_i| z_i
    mu_i   = sigma0 z_i + sigma1 dz_i + sigma2 vr_i       (force per unit normal load)
    Fz_i   = s_i M g cos(theta) + c_i (a + g sin(theta) + D / M)
    Fx_i   = Fz_i mu_i
    M dv   = M a = -sum_i Fx_i - D - R - M g sin(theta)
    Jw dww_i = Kt th_i + Ct (wr_i - ww_i) - tb_i tanh(ww_i / w_brake) + d_i td
    Jr dwr_i = r_i Fx_i - Kt th_i - Ct (wr_i - ww_i)
    dth_i  = wr_i - ww_i
    dtb_i  = (b_i Tb_cmd(t) - tb_i) / tau_brake
    dtd    = (Td_cmd(t) - td) / tau_drive

with ``theta(t)`` the road grade (uphill positive), ``D = Cav v |v|`` the air
drag, ``R = c_rr M g cos(theta) tanh(v / v_roll)`` the rolling resistance,
``s_i`` the static load shares (front share / 2 on each front wheel),
``c_i = -/+ M h_cg / (2 L)`` (front / rear) the load transfer per unit of
longitudinal specific force, ``b_i`` the brake split (front share / 2 on each
front wheel) and ``d_i`` the drive split (equal over the driven axle's wheels).

Load transfer: the moment of the body's inertia, of gravity's component along
the road and of the air drag (taken to act at the centre of gravity's height)
about the contact patches moves load from the front to the rear axle;
``sum_i Fz_i = M g cos(theta)`` always. The acceleration appears on both sides
(the forces depend on the loads, the loads on the acceleration); since each
``mu_i`` depends only on the state, the loop is solved in closed form::

    a = -(sum_i F0_i mu_i + D + R + M g sin(theta)) / (M + sum_i c_i mu_i),
    F0_i = s_i M g cos(theta) + c_i (g sin(theta) + D / M).

Integration: the quarter car's two-stage SDIRK (Alexander 1977, L-stable,
stiffly accurate, second order), solved by simplified Newton on a
finite-difference Jacobian that is reused over several steps and refreshed
when the iteration slows down or fails; a step that still fails is split in
halves. The right-hand side is evaluated on Python floats, corner by corner:
on four-element arrays numpy's per-call overhead costs several times the
arithmetic.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields, replace
from enum import IntEnum
from typing import NamedTuple

import numpy as np

from .plant import BRAKE_DIRECTION_SPEED_RADPS, SDIRK_GAMMA, PlantParams, default_plant_params

CORNERS = ("FL", "FR", "RL", "RR")
"""Corner names in the order of every per-corner array."""

N_CORNERS = len(CORNERS)
FRONT_CORNERS = (0, 1)
REAR_CORNERS = (2, 3)
LEFT_CORNERS = (0, 2)
RIGHT_CORNERS = (1, 3)

ROLLING_SPEED_SCALE_MPS = 0.1
"""Speed scale of the rolling resistance's regularisation tanh(v / scale) [m/s]: it vanishes
at standstill instead of pushing the car backwards."""

DEFAULT_CAR_STEP_S = 1e-4
"""Integrator step [s]; the cross-check against Radau holds at this step."""

NEWTON_TOL = 1e-10
"""Newton stops when its estimated remaining error is below this, relative to each state's
scale (plus its size): far below the step's truncation error."""
NEWTON_MAX_ITER = 8
NEWTON_SLOW_ITER = 4
"""A step whose stages needed more iterations than this refreshes the Jacobian for the next."""
JACOBIAN_MAX_AGE_STEPS = 50
"""The Jacobian is refreshed at least this often [steps]: 5 ms at the default step, short
against the change of the stiff terms (a wheel locking takes tens of ms); an iteration that
slows down or fails refreshes it sooner."""
FD_RELATIVE_STEP = 1.5e-8
"""Finite-difference step of the Jacobian relative to each state's scale (about sqrt(eps))."""
MAX_STEP_HALVINGS = 10
"""A step whose Newton iteration fails is split in halves at most this deep (1/1024 of it)."""


class DrivenAxle(enum.Enum):
    """Which wheels the drive torque reaches."""

    FRONT = "front"
    REAR = "rear"
    ALL = "all"


class BodyState(IntEnum):
    """Index of the body's states in the car state."""

    V = 0
    """Vehicle speed [m/s]."""
    TD = 1
    """Drive torque at the driven wheels, total, after the drivetrain lag [N m]."""


class CornerState(IntEnum):
    """Row of each corner state in `corner_view` (columns are the corners)."""

    WW = 0
    """Hub angular speed [rad/s]."""
    WR = 1
    """Ring (tread) angular speed [rad/s]."""
    TH = 2
    """Twist ring - hub [rad]."""
    Z = 3
    """LuGre bristle deflection [m]."""
    TB = 4
    """Brake torque after the actuator lag [N m]."""


N_BODY_STATES = len(BodyState)
N_CAR_STATES = N_BODY_STATES + len(CornerState) * N_CORNERS


def state_index(state: CornerState, corner: int) -> int:
    """Index of one corner's state in the car state vector."""
    return N_BODY_STATES + int(state) * N_CORNERS + corner


def corner_view(q: np.ndarray) -> np.ndarray:
    """The corner states of a car state (or of a (K, N) trajectory) as [..., state, corner]."""
    return q[..., N_BODY_STATES:].reshape(*q.shape[:-1], len(CornerState), N_CORNERS)


# Newton convergence and finite differences are judged on each state relative to these scales.
STATE_SCALE = np.concatenate(
    [[1.0, 1.0], np.repeat([1.0, 1.0, 1e-4, 1e-4, 1.0], N_CORNERS)]
).astype(float)
"""Typical size of each state (m/s, N m, rad/s, rad/s, rad, m, N m)."""


@dataclass(frozen=True)
class TyreParams:
    """One corner's tyre and wheel (the quarter car's fields of the same names).

    Parameters
    ----------
    radius_m : float
        Rolling radius [m].
    hub_inertia_kgm2, ring_inertia_kgm2 : float
        Hub and ring inertia [kg m^2].
    ct_nms_per_rad : float
        Torsional damping [N m s/rad].
    kt_nm_per_rad : float
        Torsional stiffness [N m/rad].
    sigma0_per_m : float
        LuGre bristle stiffness [1/m].
    sigma1_s_per_m : float
        LuGre bristle damping [s/m].
    sigma2_s_per_m : float
        Viscous friction [s/m].
    mu_coulomb, mu_static : float
        Coulomb and static friction levels [-].
    kappa_per_m : float
        Load distribution constant [1/m].
    stribeck_mps : float
        Stribeck velocity [m/s].
    """

    radius_m: float
    hub_inertia_kgm2: float
    ring_inertia_kgm2: float
    ct_nms_per_rad: float
    kt_nm_per_rad: float
    sigma0_per_m: float
    sigma1_s_per_m: float
    sigma2_s_per_m: float
    mu_coulomb: float
    mu_static: float
    kappa_per_m: float
    stribeck_mps: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"tyre parameter {f.name} must be finite and > 0, got {value!r}")
        if self.mu_static < self.mu_coulomb:
            raise ValueError("tyre parameter mu_static must be >= mu_coulomb")

    @classmethod
    def from_plant(cls, params: PlantParams) -> TyreParams:
        """The tyre of a quarter-car parameter set."""
        return cls(**{f.name: getattr(params, f.name) for f in fields(cls)})


@dataclass(frozen=True)
class Gearbox:
    """Gear ratios and the shift schedule, for the engine torque and gear the bus reports.

    The plant is driven by the torque at the wheels; the gearbox only maps it to the engine.

    Parameters
    ----------
    ratios : tuple of float
        Gear ratios, first gear first [-].
    final_drive_ratio : float
        Final drive ratio [-].
    efficiency : float
        Drivetrain efficiency, in (0, 1] [-].
    upshift_speeds_mps : tuple of float
        Vehicle speed above which gear n + 1 is engaged, one per upshift, increasing [m/s].
    downshift_hysteresis_mps : float
        A downshift happens this far below the upshift speed [m/s].
    """

    ratios: tuple[float, ...]
    final_drive_ratio: float
    efficiency: float
    upshift_speeds_mps: tuple[float, ...]
    downshift_hysteresis_mps: float

    def __post_init__(self) -> None:
        if not self.ratios or any(not (math.isfinite(x) and x > 0.0) for x in self.ratios):
            raise ValueError("gear ratios must be finite and > 0")
        if len(self.upshift_speeds_mps) != len(self.ratios) - 1:
            raise ValueError("one upshift speed per gear above the first is needed")
        if list(self.upshift_speeds_mps) != sorted(self.upshift_speeds_mps):
            raise ValueError("upshift speeds must increase")
        if not (math.isfinite(self.final_drive_ratio) and self.final_drive_ratio > 0.0):
            raise ValueError("final drive ratio must be finite and > 0")
        if not 0.0 < self.efficiency <= 1.0:
            raise ValueError("drivetrain efficiency must be in (0, 1]")
        hysteresis = self.downshift_hysteresis_mps
        if not (math.isfinite(hysteresis) and hysteresis >= 0.0):
            raise ValueError("downshift hysteresis must be finite and >= 0")

    def gears(self, speed_mps: np.ndarray) -> np.ndarray:
        """Engaged gear (1 = first) along a speed trajectory, with the shift hysteresis."""
        gear = 1
        out = np.empty(len(speed_mps), dtype=np.int64)
        up = self.upshift_speeds_mps
        for k, v in enumerate(speed_mps.tolist()):
            while gear <= len(up) and v > up[gear - 1]:
                gear += 1
            while gear > 1 and v < up[gear - 2] - self.downshift_hysteresis_mps:
                gear -= 1
            out[k] = gear
        return out

    def engine_torque_nm(self, wheel_torque_nm: np.ndarray, gear: np.ndarray) -> np.ndarray:
        """Engine torque for a total wheel torque [N m]: losses are drawn from the engine when
        it drives and from the wheels when they drive it."""
        ratio = np.asarray(self.ratios)[gear - 1] * self.final_drive_ratio
        loss = np.where(wheel_torque_nm >= 0.0, 1.0 / self.efficiency, self.efficiency)
        return wheel_torque_nm * loss / ratio


@dataclass(frozen=True)
class CarParams:
    """Physical parameters of the simulated car (all SI).

    Parameters
    ----------
    mass_kg : float
        Vehicle mass [kg].
    gravity_mps2 : float
        Gravitational acceleration [m/s^2].
    wheelbase_m : float
        Wheelbase L [m].
    cg_height_m : float
        Height of the centre of gravity h_cg [m].
    front_static_share : float
        Share of the weight on the front axle at rest on a level road, in (0, 1) [-].
    drag_kg_per_m : float
        Air drag Cav = rho Cd A / 2 of the whole car [kg/m].
    rolling_coefficient : float
        Rolling resistance per unit normal load [-].
    driven_axle : DrivenAxle
        The wheels the drive torque reaches (split equally between them).
    brake_front_share : float
        Share of the brake torque command on the front axle, in [0, 1] [-].
    brake_lag_s : float
        Time constant of each brake actuator [s].
    drive_lag_s : float
        Time constant of the drivetrain's torque response [s].
    tyres : tuple of 4 TyreParams
        Tyre of each corner, FL, FR, RL, RR.
    gearbox : Gearbox
        Ratios and shift schedule (engine torque and gear on the bus).
    """

    mass_kg: float
    gravity_mps2: float
    wheelbase_m: float
    cg_height_m: float
    front_static_share: float
    drag_kg_per_m: float
    rolling_coefficient: float
    driven_axle: DrivenAxle
    brake_front_share: float
    brake_lag_s: float
    drive_lag_s: float
    tyres: tuple[TyreParams, TyreParams, TyreParams, TyreParams]
    gearbox: Gearbox

    def __post_init__(self) -> None:
        for name in (
            "mass_kg",
            "gravity_mps2",
            "wheelbase_m",
            "cg_height_m",
            "brake_lag_s",
            "drive_lag_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"car parameter {name} must be finite and > 0, got {value!r}")
        for name in ("drag_kg_per_m", "rolling_coefficient"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"car parameter {name} must be finite and >= 0, got {value!r}")
        if not 0.0 < self.front_static_share < 1.0:
            raise ValueError("car parameter front_static_share must be in (0, 1)")
        if not 0.0 <= self.brake_front_share <= 1.0:
            raise ValueError("car parameter brake_front_share must be in [0, 1]")
        if not isinstance(self.driven_axle, DrivenAxle):
            raise ValueError(f"driven_axle must be a DrivenAxle, got {self.driven_axle!r}")
        if len(self.tyres) != N_CORNERS or not all(isinstance(t, TyreParams) for t in self.tyres):
            raise ValueError("tyres must be four TyreParams, FL, FR, RL, RR")

    @property
    def radius_m(self) -> np.ndarray:
        """Rolling radius of each corner [m], shape (4,)."""
        return np.array([t.radius_m for t in self.tyres])

    @property
    def static_load_share(self) -> np.ndarray:
        """Share of the weight on each corner at rest on a level road [-], shape (4,)."""
        f = self.front_static_share
        return np.array([f, f, 1.0 - f, 1.0 - f]) / 2.0

    @property
    def load_transfer_kg(self) -> np.ndarray:
        """Load gained by each corner per unit of longitudinal specific force c_i [N/(m/s^2)]:
        the front loses what the rear gains."""
        half = self.mass_kg * self.cg_height_m / (2.0 * self.wheelbase_m)
        return np.array([-half, -half, half, half])

    @property
    def brake_share(self) -> np.ndarray:
        """Share of the brake torque command on each corner [-], shape (4,)."""
        f = self.brake_front_share
        return np.array([f, f, 1.0 - f, 1.0 - f]) / 2.0

    @property
    def drive_share(self) -> np.ndarray:
        """Share of the drive torque on each corner [-], shape (4,)."""
        if self.driven_axle is DrivenAxle.FRONT:
            return np.array([0.5, 0.5, 0.0, 0.0])
        if self.driven_axle is DrivenAxle.REAR:
            return np.array([0.0, 0.0, 0.5, 0.5])
        return np.full(N_CORNERS, 0.25)

    @property
    def driven(self) -> np.ndarray:
        """Whether each corner is driven, shape (4,)."""
        return self.drive_share > 0.0

    def with_changes(self, **changes: object) -> CarParams:
        """A copy with the given fields replaced (validated again)."""
        return replace(self, **changes)  # type: ignore[arg-type]

    def with_tyre(self, corner: int, **changes: float) -> CarParams:
        """A copy with some tyre fields of one corner replaced."""
        tyres = list(self.tyres)
        tyres[corner] = replace(tyres[corner], **changes)
        return replace(self, tyres=tuple(tyres))  # type: ignore[arg-type]


def default_gearbox() -> Gearbox:
    """A six-speed gearbox of a mid-size car."""
    return Gearbox(
        ratios=(3.6, 2.1, 1.4, 1.05, 0.85, 0.7),
        final_drive_ratio=3.7,
        efficiency=0.92,
        upshift_speeds_mps=(5.0, 9.0, 13.0, 18.0, 24.0),
        downshift_hysteresis_mps=1.5,
    )


def default_car_params() -> CarParams:
    """A mid-size front-wheel-drive car on the paper's tyre (Rath et al. 2014, section 4.1).

    1700 kg, wheelbase 2.85 m, centre of gravity 0.55 m high, 60% of the weight on the
    front axle, Cd A = 0.29 x 2.3 m^2 in air of 1.2 kg/m^3, rolling resistance 0.012, 70%
    of the braking on the front axle, brake actuators of 20 ms and a drivetrain of 100 ms.
    """
    tyre = TyreParams.from_plant(default_plant_params())
    return CarParams(
        mass_kg=1700.0,
        gravity_mps2=9.81,
        wheelbase_m=2.85,
        cg_height_m=0.55,
        front_static_share=0.6,
        drag_kg_per_m=0.5 * 1.2 * 0.29 * 2.3,
        rolling_coefficient=0.012,
        driven_axle=DrivenAxle.FRONT,
        brake_front_share=0.7,
        brake_lag_s=0.02,
        drive_lag_s=0.1,
        tyres=(tyre, tyre, tyre, tyre),
        gearbox=default_gearbox(),
    )


class CarInputs(NamedTuple):
    """What drives the car over one step.

    Attributes
    ----------
    brake_cmd_nm : float
        Brake torque command, total over the four wheels [N m].
    drive_cmd_nm : float
        Drive torque command at the driven wheels, total [N m].
    xi : tuple of 4 float
        Road adhesion under each corner [-].
    grade_rad : float
        Road grade, uphill positive [rad].
    """

    brake_cmd_nm: float
    drive_cmd_nm: float
    xi: tuple[float, float, float, float]
    grade_rad: float


@dataclass(frozen=True)
class CarForces:
    """Derived physical quantities at one car state.

    Attributes
    ----------
    accel_mps2 : float
        Longitudinal acceleration dv/dt [m/s^2].
    normal_load_n, friction_force_n, mu, slip_velocity_mps : ndarray (4,)
        Per corner: normal load [N], longitudinal tyre force (positive braking) [N],
        force per unit load [-] and slip velocity v - r wr [m/s].
    """

    accel_mps2: float
    normal_load_n: np.ndarray
    friction_force_n: np.ndarray
    mu: np.ndarray
    slip_velocity_mps: np.ndarray


class _CornerConstants(NamedTuple):
    """One corner's constants as plain floats, for the scalar right-hand side."""

    radius_m: float
    mu_coulomb: float
    mu_span: float
    """mu_static - mu_coulomb."""
    inv_stribeck_s_per_m: float
    sigma0_per_m: float
    sigma1_s_per_m: float
    sigma2_s_per_m: float
    kappa_r: float
    """kappa r [-]."""
    kt_nm_per_rad: float
    ct_nms_per_rad: float
    inv_hub_inertia: float
    inv_ring_inertia: float
    static_load_n: float
    load_transfer_kg: float
    brake_share: float
    drive_share: float


# Offsets of the corner states in the state vector (corner i is at offset + i).
_WW = state_index(CornerState.WW, 0)
_WR = state_index(CornerState.WR, 0)
_TH = state_index(CornerState.TH, 0)
_Z = state_index(CornerState.Z, 0)
_TB = state_index(CornerState.TB, 0)


class CarPlant:
    """Right-hand side and forces of the car.

    Parameters
    ----------
    params : CarParams
        Physical parameters.
    """

    def __init__(self, params: CarParams) -> None:
        self.params = params
        self._corner = tuple(
            _CornerConstants(
                radius_m=t.radius_m,
                mu_coulomb=t.mu_coulomb,
                mu_span=t.mu_static - t.mu_coulomb,
                inv_stribeck_s_per_m=1.0 / t.stribeck_mps,
                sigma0_per_m=t.sigma0_per_m,
                sigma1_s_per_m=t.sigma1_s_per_m,
                sigma2_s_per_m=t.sigma2_s_per_m,
                kappa_r=t.kappa_per_m * t.radius_m,
                kt_nm_per_rad=t.kt_nm_per_rad,
                ct_nms_per_rad=t.ct_nms_per_rad,
                inv_hub_inertia=1.0 / t.hub_inertia_kgm2,
                inv_ring_inertia=1.0 / t.ring_inertia_kgm2,
                static_load_n=float(load),
                load_transfer_kg=float(transfer),
                brake_share=float(brake),
                drive_share=float(drive),
            )
            for t, load, transfer, brake, drive in zip(
                params.tyres,
                params.static_load_share * params.mass_kg * params.gravity_mps2,
                params.load_transfer_kg,
                params.brake_share,
                params.drive_share,
                strict=True,
            )
        )

    def _evaluate(
        self, y: list[float], u: CarInputs
    ) -> tuple[list[float], float, list[float], list[float], list[float]]:
        """Derivatives, acceleration, per-corner normal loads, mu and slip velocities."""
        p = self.params
        m, g = p.mass_kg, p.gravity_mps2
        v, td = y[BodyState.V], y[BodyState.TD]
        cos_t, sin_t = math.cos(u.grade_rad), math.sin(u.grade_rad)
        drag = p.drag_kg_per_m * v * abs(v)
        roll = p.rolling_coefficient * m * g * cos_t * math.tanh(v / ROLLING_SPEED_SCALE_MPS)
        pitch = g * sin_t + drag / m
        num = drag + roll + m * g * sin_t
        den = m
        mus = [0.0] * N_CORNERS
        dzs = [0.0] * N_CORNERS
        vrs = [0.0] * N_CORNERS
        # First pass: each corner's force per unit load, and the closed-form acceleration.
        for i, c in enumerate(self._corner):
            r, muc, dmu, inv_vs, s0, s1, s2, kr, _, _, _, _, fz_static, transfer, _, _ = c
            wr = y[_WR + i]
            z = y[_Z + i]
            vr = v - r * wr
            avr = abs(vr)
            h = muc + dmu * math.exp(-math.sqrt(avr * inv_vs))
            dz = vr - (s0 * u.xi[i] * avr / h + kr * abs(wr)) * z
            mu = s0 * z + s1 * dz + s2 * vr
            num += (fz_static * cos_t + transfer * pitch) * mu
            den += transfer * mu
            mus[i], dzs[i], vrs[i] = mu, dz, vr
        a = -num / den
        out = [0.0] * N_CAR_STATES
        out[BodyState.V] = a
        out[BodyState.TD] = (u.drive_cmd_nm - td) / p.drive_lag_s
        fzs = [0.0] * N_CORNERS
        inv_brake_lag = 1.0 / p.brake_lag_s
        # Second pass: the loads at that acceleration, and the wheels.
        for i, c in enumerate(self._corner):
            r, _, _, _, _, _, _, _, kt, ct, inv_jw, inv_jr, fz_static, transfer, brake, drive = c
            ww, wr, th, tb = y[_WW + i], y[_WR + i], y[_TH + i], y[_TB + i]
            fz = fz_static * cos_t + transfer * (a + pitch)
            twist = kt * th + ct * (wr - ww)
            out[_WW + i] = (
                twist - tb * math.tanh(ww / BRAKE_DIRECTION_SPEED_RADPS) + drive * td
            ) * inv_jw
            out[_WR + i] = (r * fz * mus[i] - twist) * inv_jr
            out[_TH + i] = wr - ww
            out[_Z + i] = dzs[i]
            out[_TB + i] = (brake * u.brake_cmd_nm - tb) * inv_brake_lag
            fzs[i] = fz
        return out, a, fzs, mus, vrs

    def derivatives(self, y: list[float], u: CarInputs) -> list[float]:
        """Time derivative of a car state given as a list of floats (the integrator's path)."""
        return self._evaluate(y, u)[0]

    def rhs(self, q: np.ndarray, u: CarInputs) -> np.ndarray:
        """Time derivative of the car state."""
        return np.array(self._evaluate(q.tolist(), u)[0])

    def forces(self, q: np.ndarray, u: CarInputs) -> CarForces:
        """Acceleration and per-corner forces at a car state."""
        _, a, fz, mu, vr = self._evaluate(q.tolist(), u)
        fz_a, mu_a = np.array(fz), np.array(mu)
        return CarForces(a, fz_a, fz_a * mu_a, mu_a, np.array(vr))

    def jacobian(self, q: np.ndarray, u: CarInputs) -> np.ndarray:
        """Forward-difference Jacobian d rhs / d q, shape (22, 22)."""
        return self._jacobian(q.tolist(), u, self.derivatives(q.tolist(), u))

    def _jacobian(self, y: list[float], u: CarInputs, f0: list[float]) -> np.ndarray:
        base = np.array(f0)
        jac = np.empty((N_CAR_STATES, N_CAR_STATES))
        for j in range(N_CAR_STATES):
            step = FD_RELATIVE_STEP * max(abs(y[j]), float(STATE_SCALE[j]))
            yp = list(y)
            yp[j] += step
            jac[:, j] = (np.array(self.derivatives(yp, u)) - base) / step
        return jac


class CarIntegrator:
    """SDIRK2 steps of the car with a reused simplified-Newton iteration matrix.

    Parameters
    ----------
    plant : CarPlant
        The car.
    """

    def __init__(self, plant: CarPlant) -> None:
        self.plant = plant
        self._jac: np.ndarray | None = None
        self._jac_age = 0
        self._inv: np.ndarray | None = None
        self._inv_step_s = 0.0
        self._refresh_next = True
        self.jacobian_evaluations = 0
        """How many Jacobians the integrator has computed."""
        self.step_splits = 0
        """How many steps it has split because Newton failed."""

    def step(self, q: np.ndarray, step_s: float, u: CarInputs) -> np.ndarray:
        """Advance the car state by one step with the inputs held over it.

        Parameters
        ----------
        q : ndarray, shape (22,)
            Car state at the start of the step.
        step_s : float
            Step length [s].
        u : CarInputs
            Inputs over the step.

        Raises
        ------
        FloatingPointError
            If the step cannot be completed even at the smallest split.
        """
        return self._step(q, step_s, u, 0)

    def _step(self, q: np.ndarray, step_s: float, u: CarInputs, depth: int) -> np.ndarray:
        for _ in range(2):
            if self._refresh_next or self._jac_age >= JACOBIAN_MAX_AGE_STEPS:
                self._refresh(q, u)
            result = self._try_step(q, step_s, u)
            if result is not None:
                self._jac_age += 1
                return result
            if self._jac_age == 0:
                break  # a fresh Jacobian did not help: split the step
            self._refresh_next = True
        if depth >= MAX_STEP_HALVINGS:
            raise FloatingPointError(f"car step of {step_s:.3g} s did not converge at state {q}")
        self.step_splits += 1
        half = 0.5 * step_s
        mid = self._step(q, half, u, depth + 1)
        return self._step(mid, half, u, depth + 1)

    def _refresh(self, q: np.ndarray, u: CarInputs) -> None:
        y = q.tolist()
        self._jac = self.plant._jacobian(y, u, self.plant.derivatives(y, u))
        self.jacobian_evaluations += 1
        self._jac_age = 0
        self._inv = None
        self._refresh_next = False

    def _iteration_inv(self, gh: float) -> np.ndarray:
        if self._inv is None or self._inv_step_s != gh:
            assert self._jac is not None
            self._inv = np.linalg.inv(np.eye(N_CAR_STATES) - gh * self._jac)
            self._inv_step_s = gh
        return self._inv

    def _try_step(self, q: np.ndarray, step_s: float, u: CarInputs) -> np.ndarray | None:
        gh = SDIRK_GAMMA * step_s
        inv = self._iteration_inv(gh)
        # Newton's updates are measured relative to each state's scale plus its size.
        weight = 1.0 / (STATE_SCALE + np.abs(q))
        k1 = self._solve_stage(q, q, gh, inv, weight, u)
        if k1 is None:
            return None
        base2 = q + (1.0 - SDIRK_GAMMA) * step_s * k1
        k2 = self._solve_stage(base2, base2 + gh * k1, gh, inv, weight, u)
        if k2 is None:
            return None
        # Stiffly accurate: the solution is the last stage value.
        return base2 + gh * k2

    def _solve_stage(
        self,
        base: np.ndarray,
        guess: np.ndarray,
        gh: float,
        inv: np.ndarray,
        weight: np.ndarray,
        u: CarInputs,
    ) -> np.ndarray | None:
        """Solve Y = base + gh f(Y) by simplified Newton; the stage slope f(Y), or None."""
        y = guess.copy()
        previous = math.inf
        derivatives = self.plant.derivatives
        for iteration in range(NEWTON_MAX_ITER):
            f = np.array(derivatives(y.tolist(), u))
            delta = inv @ (base - y + gh * f)
            y += delta
            size = float(np.max(np.abs(delta * weight)))
            if not math.isfinite(size):
                return None
            rate = size / previous
            if rate >= 1.0:
                return None  # diverging
            # Stop on the remaining error the contraction rate predicts (Hairer & Wanner).
            if size < NEWTON_TOL or (iteration > 0 and rate / (1.0 - rate) * size < NEWTON_TOL):
                if iteration >= NEWTON_SLOW_ITER:
                    self._refresh_next = True
                return (y - base) / gh
            previous = size
        return None


def car_initial_state(params: CarParams, speed_mps: float, drive_torque_nm: float) -> np.ndarray:
    """Rolling start: every wheel at v / r, no twist, no bristle deflection, no brake torque.

    Parameters
    ----------
    params : CarParams
        The car.
    speed_mps : float
        Vehicle speed [m/s].
    drive_torque_nm : float
        Drive torque already at the driven wheels (the command at the start) [N m].
    """
    q = np.zeros(N_CAR_STATES)
    q[BodyState.V] = speed_mps
    q[BodyState.TD] = drive_torque_nm
    view = corner_view(q)
    view[CornerState.WW] = speed_mps / params.radius_m
    view[CornerState.WR] = speed_mps / params.radius_m
    return q


def resistance_force_n(params: CarParams, speed_mps: float, grade_rad: float) -> float:
    """Air drag, rolling resistance and grade force at a steady speed [N]."""
    m, g = params.mass_kg, params.gravity_mps2
    return (
        params.drag_kg_per_m * speed_mps * abs(speed_mps)
        + params.rolling_coefficient
        * m
        * g
        * math.cos(grade_rad)
        * math.tanh(speed_mps / ROLLING_SPEED_SCALE_MPS)
        + m * g * math.sin(grade_rad)
    )


def cruise_torque_nm(params: CarParams, speed_mps: float, grade_rad: float) -> float:
    """Drive torque at the driven wheels that holds a steady speed [N m].

    At a steady speed the non-driven wheels carry no force and each driven wheel's force is
    its share of the torque over its radius: the shares' forces add up to the resistances.
    """
    force_per_torque = float(np.sum(params.drive_share / params.radius_m))
    return resistance_force_n(params, speed_mps, grade_rad) / force_per_torque
