"""The simulated vehicle: quarter car, torsional tyre, LuGre friction, brake actuator.

This is the plant the simulated ECU runs. It is deliberately written apart
from the estimator's model (`estimator_svc.core.model`): it has its own
parameter record, its own right-hand side written from the physical
equations, an analytic Jacobian, and its own integrator, so the observer is
never tested only against a copy of itself.

Plant state ``q = [v, ww, wr, th, z, tb]``::

    vr  = v - r wr
    h   = mu_c + (mu_s - mu_c) exp(-sqrt(|vr| / vs))
    dz  = vr - sigma0 xi(t) |vr| z / h - kappa r |wr| z
    Fx  = FN (sigma0 z + sigma1 dz + sigma2 vr)
    m dv   = -Fx - Cav v^2 - sigma_v m g v
    Jw dww = Kt th + Ct (wr - ww) - tb tanh(ww / w_brake)
    Jr dwr = r Fx - Kt th - Ct (wr - ww)
    dth    = wr - ww
    dtb    = (Tb_cmd(t) - tb) / tau            (first-order actuator lag)

The brake acts against the hub's rotation: ``tanh(ww / w_brake)`` with
``w_brake = 0.5 rad/s`` differs from 1 by less than 1e-5 above 3 rad/s (so it
is the paper's model wherever the wheel turns), and stops a locked wheel
instead of spinning it backwards.

Integration: two-stage singly diagonally implicit Runge-Kutta (Alexander
1977, gamma = 1 - 1/sqrt(2)): L-stable and stiffly accurate, second order,
solved with a simplified Newton iteration on the analytic Jacobian. The
torsional mode (about 4350 rad/s) and the LuGre decay (above 1e4 1/s at high
slip) are both far beyond what an explicit method can take at any useful
step; this one is stable at any step and its internal step is chosen
independently of the rate at which outputs are sampled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from enum import IntEnum

import numpy as np

BRAKE_DIRECTION_SPEED_RADPS = 0.5
"""Hub speed scale of the brake's direction regularisation [rad/s]."""

DEFAULT_INTERNAL_STEP_S = 1e-4
"""Default integrator step [s]; the cross-check against Radau holds at this step."""

SDIRK_GAMMA = 1.0 - 1.0 / math.sqrt(2.0)
NEWTON_TOL = 1e-12
"""Newton stops when the scaled update is below this (relative to state scale)."""
NEWTON_MAX_ITER = 12
MAX_STEP_HALVINGS = 10
"""A step whose Newton iteration fails is split in halves at most this deep (1/1024 of it)."""


class PlantState(IntEnum):
    """Index of each component of the plant state."""

    V = 0
    WW = 1
    WR = 2
    TH = 3
    Z = 4
    TB = 5


N_PLANT_STATES = len(PlantState)

# Newton convergence is judged on each component relative to these typical scales.
_STATE_SCALE = np.array([1.0, 1.0, 1.0, 1e-4, 1e-4, 1.0])


@dataclass(frozen=True)
class PlantParams:
    """Physical parameters of the simulated vehicle (all SI).

    Parameters
    ----------
    mass_kg : float
        Quarter-vehicle mass [kg].
    gravity_mps2 : float
        Gravitational acceleration [m/s^2].
    ct_nms_per_rad : float
        Torsional damping [N m s/rad].
    kt_nm_per_rad : float
        Torsional stiffness [N m/rad].
    radius_m : float
        Rolling radius [m].
    hub_inertia_kgm2 : float
        Hub inertia [kg m^2].
    ring_inertia_kgm2 : float
        Ring inertia [kg m^2].
    rolling_s_per_m : float
        Rolling resistance coefficient [s/m].
    sigma0_per_m : float
        LuGre bristle stiffness [1/m].
    sigma1_s_per_m : float
        LuGre bristle damping [s/m].
    sigma2_s_per_m : float
        Viscous friction [s/m].
    mu_coulomb : float
        Coulomb level [-].
    mu_static : float
        Static level [-].
    kappa_per_m : float
        Load distribution constant [1/m].
    stribeck_mps : float
        Stribeck velocity [m/s].
    drag_kg_per_m : float
        Aerodynamic drag of the quarter car [kg/m].
    actuator_lag_s : float
        Time constant of the brake actuator [s].
    """

    mass_kg: float
    gravity_mps2: float
    ct_nms_per_rad: float
    kt_nm_per_rad: float
    radius_m: float
    hub_inertia_kgm2: float
    ring_inertia_kgm2: float
    rolling_s_per_m: float
    sigma0_per_m: float
    sigma1_s_per_m: float
    sigma2_s_per_m: float
    mu_coulomb: float
    mu_static: float
    kappa_per_m: float
    stribeck_mps: float
    drag_kg_per_m: float
    actuator_lag_s: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"plant parameter {f.name} must be finite, got {value!r}")
            if f.name != "drag_kg_per_m" and value <= 0.0:
                raise ValueError(f"plant parameter {f.name} must be > 0, got {value!r}")
        if self.drag_kg_per_m < 0.0:
            raise ValueError(
                f"plant parameter drag_kg_per_m must be >= 0, got {self.drag_kg_per_m!r}"
            )
        if self.mu_static < self.mu_coulomb:
            raise ValueError("plant parameter mu_static must be >= mu_coulomb")

    @property
    def normal_load_n(self) -> float:
        """Normal load m g [N]."""
        return self.mass_kg * self.gravity_mps2

    def with_changes(self, **changes: float) -> PlantParams:
        """Return a copy with the given fields replaced (validated again)."""
        return replace(self, **changes)


def default_plant_params(actuator_lag_s: float = 0.02) -> PlantParams:
    """The paper's vehicle (Rath et al. 2014, section 4.1) with a brake actuator.

    Parameters
    ----------
    actuator_lag_s : float
        Brake actuator time constant [s]; 10 to 30 ms is typical.
    """
    return PlantParams(
        mass_kg=510.0,
        gravity_mps2=9.81,
        ct_nms_per_rad=88.0,
        kt_nm_per_rad=1.65e6,
        radius_m=0.3,
        hub_inertia_kgm2=1.0,
        ring_inertia_kgm2=0.093,
        rolling_s_per_m=0.005,
        sigma0_per_m=100.0,
        sigma1_s_per_m=0.7,
        sigma2_s_per_m=0.011,
        mu_coulomb=0.35,
        mu_static=0.5,
        kappa_per_m=5.833,
        stribeck_mps=12.5,
        drag_kg_per_m=0.1,
        actuator_lag_s=actuator_lag_s,
    )


@dataclass(frozen=True)
class PlantForces:
    """Derived physical quantities at one plant state."""

    slip_velocity_mps: float
    friction_force_n: float
    stribeck: float
    unknown_input_mps: float
    """f3 = xi |vr| z / h [m/s], the quantity the observer reconstructs."""


class QuarterCarPlant:
    """Right-hand side, Jacobian and one integrator step of the plant.

    Parameters
    ----------
    params : PlantParams
        Physical parameters.
    """

    def __init__(self, params: PlantParams) -> None:
        self.params = params

    def _slip_terms(self, vr: float) -> tuple[float, float, float]:
        """Return (h, |vr|/h, d(|vr|/h)/dvr) for a slip velocity vr [m/s]."""
        p = self.params
        s = math.sqrt(abs(vr) / p.stribeck_mps)
        decay = math.exp(-s)
        dmu = p.mu_static - p.mu_coulomb
        h = p.mu_coulomb + dmu * decay
        sgn = (vr > 0.0) - (vr < 0.0)
        # d(|vr|/h)/dvr = sign(vr) [1/h + dmu e^-s s / (2 h^2)]: finite at vr = 0.
        slope = sgn * (1.0 / h + dmu * decay * s / (2.0 * h * h))
        return h, abs(vr) / h, slope

    def forces(self, q: np.ndarray, xi: float) -> PlantForces:
        """Physical quantities at plant state ``q`` on a road with adhesion ``xi``."""
        p = self.params
        v, _, wr, _, z, _ = (float(c) for c in q)
        vr = v - p.radius_m * wr
        h, ratio, _ = self._slip_terms(vr)
        dz = vr - p.sigma0_per_m * xi * ratio * z - p.kappa_per_m * p.radius_m * abs(wr) * z
        fx = p.normal_load_n * (p.sigma0_per_m * z + p.sigma1_s_per_m * dz + p.sigma2_s_per_m * vr)
        return PlantForces(vr, fx, h, xi * ratio * z)

    def rhs(self, q: np.ndarray, brake_cmd_nm: float, xi: float) -> np.ndarray:
        """Time derivative of the plant state."""
        out, _ = self._rhs_jac(q, brake_cmd_nm, xi, need_jac=False)
        return out

    def jacobian(self, q: np.ndarray, brake_cmd_nm: float, xi: float) -> np.ndarray:
        """Analytic Jacobian d rhs / d q, shape (6, 6)."""
        _, jac = self._rhs_jac(q, brake_cmd_nm, xi, need_jac=True)
        assert jac is not None
        return jac

    def _rhs_jac(
        self, q: np.ndarray, brake_cmd_nm: float, xi: float, need_jac: bool
    ) -> tuple[np.ndarray, np.ndarray | None]:
        p = self.params
        v, ww, wr, th, z, tb = (float(c) for c in q)
        r, fn = p.radius_m, p.normal_load_n
        s0, s1, s2 = p.sigma0_per_m, p.sigma1_s_per_m, p.sigma2_s_per_m
        vr = v - r * wr
        _, ratio, slope = self._slip_terms(vr)
        krw = p.kappa_per_m * r
        dz = vr - s0 * xi * ratio * z - krw * abs(wr) * z
        fx = fn * (s0 * z + s1 * dz + s2 * vr)
        twist = p.kt_nm_per_rad * th + p.ct_nms_per_rad * (wr - ww)
        direction = math.tanh(ww / BRAKE_DIRECTION_SPEED_RADPS)
        out = np.array(
            [
                (-fx - p.drag_kg_per_m * v * v - p.rolling_s_per_m * p.mass_kg * p.gravity_mps2 * v)
                / p.mass_kg,
                (twist - tb * direction) / p.hub_inertia_kgm2,
                (r * fx - twist) / p.ring_inertia_kgm2,
                wr - ww,
                dz,
                (brake_cmd_nm - tb) / p.actuator_lag_s,
            ]
        )
        if not need_jac:
            return out, None
        sgn_wr = (wr > 0.0) - (wr < 0.0)
        # Partial derivatives of dz and Fx with respect to v, wr, z.
        ddz_dvr = 1.0 - s0 * xi * z * slope
        ddz_dv = ddz_dvr
        ddz_dwr = -r * ddz_dvr - krw * sgn_wr * z
        ddz_dz = -s0 * xi * ratio - krw * abs(wr)
        dfx_dv = fn * (s1 * ddz_dv + s2)
        dfx_dwr = fn * (s1 * ddz_dwr - s2 * r)
        dfx_dz = fn * (s0 + s1 * ddz_dz)
        kt, ct = p.kt_nm_per_rad, p.ct_nms_per_rad
        jw, jr, m = p.hub_inertia_kgm2, p.ring_inertia_kgm2, p.mass_kg
        sech2 = 1.0 - direction * direction
        jac = np.zeros((N_PLANT_STATES, N_PLANT_STATES))
        jac[0, 0] = (
            -dfx_dv - 2.0 * p.drag_kg_per_m * v - p.rolling_s_per_m * m * p.gravity_mps2
        ) / m
        jac[0, 2] = -dfx_dwr / m
        jac[0, 4] = -dfx_dz / m
        jac[1, 1] = (-ct - tb * sech2 / BRAKE_DIRECTION_SPEED_RADPS) / jw
        jac[1, 2] = ct / jw
        jac[1, 3] = kt / jw
        jac[1, 5] = -direction / jw
        jac[2, 0] = r * dfx_dv / jr
        jac[2, 1] = ct / jr
        jac[2, 2] = (r * dfx_dwr - ct) / jr
        jac[2, 3] = -kt / jr
        jac[2, 4] = r * dfx_dz / jr
        jac[3, 1] = -1.0
        jac[3, 2] = 1.0
        jac[4, 0] = ddz_dv
        jac[4, 2] = ddz_dwr
        jac[4, 4] = ddz_dz
        jac[5, 5] = -1.0 / p.actuator_lag_s
        return out, jac

    def step(self, q: np.ndarray, step_s: float, brake_cmd_nm: float, xi: float) -> np.ndarray:
        """Advance the plant state by one SDIRK step with inputs held over it.

        If the Newton iteration of a stage does not converge (a wheel locking
        under a large brake torque makes the brake's direction term very steep),
        the step is split in two halves, recursively up to `MAX_STEP_HALVINGS` times.

        Parameters
        ----------
        q : ndarray, shape (6,)
            Plant state at the start of the step.
        step_s : float
            Step length [s].
        brake_cmd_nm : float
            Brake torque command over the step [N m].
        xi : float
            Road adhesion coefficient over the step [-].

        Raises
        ------
        FloatingPointError
            If the step cannot be completed even at the smallest split.
        """
        return self._step(q, step_s, brake_cmd_nm, xi, 0)

    def _step(
        self, q: np.ndarray, step_s: float, brake_cmd_nm: float, xi: float, depth: int
    ) -> np.ndarray:
        result = self._try_step(q, step_s, brake_cmd_nm, xi)
        if result is not None:
            return result
        if depth >= MAX_STEP_HALVINGS:
            raise FloatingPointError(f"plant step of {step_s:.3g} s did not converge at state {q}")
        half = 0.5 * step_s
        mid = self._step(q, half, brake_cmd_nm, xi, depth + 1)
        return self._step(mid, half, brake_cmd_nm, xi, depth + 1)

    def _try_step(
        self, q: np.ndarray, step_s: float, brake_cmd_nm: float, xi: float
    ) -> np.ndarray | None:
        gh = SDIRK_GAMMA * step_s
        _, jac = self._rhs_jac(q, brake_cmd_nm, xi, need_jac=True)
        assert jac is not None
        iteration_inv = np.linalg.inv(np.eye(N_PLANT_STATES) - gh * jac)
        k1 = self._solve_stage(q, gh, iteration_inv, brake_cmd_nm, xi)
        if k1 is None:
            return None
        base2 = q + (1.0 - SDIRK_GAMMA) * step_s * k1
        k2 = self._solve_stage(base2, gh, iteration_inv, brake_cmd_nm, xi)
        if k2 is None:
            return None
        # Stiffly accurate: the solution is the last stage value.
        return base2 + gh * k2

    def _solve_stage(
        self, base: np.ndarray, gh: float, iteration_inv: np.ndarray, brake_cmd_nm: float, xi: float
    ) -> np.ndarray | None:
        """Solve Y = base + gh f(Y) by simplified Newton.

        Returns the stage slope f(Y), or None if it fails.
        """
        y = base.copy()
        for _ in range(NEWTON_MAX_ITER):
            f = self.rhs(y, brake_cmd_nm, xi)
            delta = iteration_inv @ (base + gh * f - y)
            if not np.all(np.isfinite(delta)):
                return None
            y += delta
            if np.max(np.abs(delta) / (_STATE_SCALE + np.abs(y))) < NEWTON_TOL:
                return (y - base) / gh
        return None


def initial_state(speed_mps: float, params: PlantParams) -> np.ndarray:
    """Free-rolling start: v = speed, ww = wr = speed / r, no twist, no bristle deflection."""
    w = speed_mps / params.radius_m
    return np.array([speed_mps, w, w, 0.0, 0.0, 0.0])
