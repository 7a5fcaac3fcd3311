"""Design-time work for the HOSM observer: coordinates, discretisation, gains.

Everything here runs once, when the observer is built, never in the loop.

Sliding output. The paper slides on the vehicle speed (28). The unknown input
also drives the wheel speed, with gain -r FN sigma1 sigma0 / J (about 1.1e6
against 687 on v for the ring), and the f3-free measured combination left for
the reduced-order observer differs: sliding on v leaves ``w + (r m / J) v``
(v's noise enters it multiplied by r m / J, 1645 for the ring), sliding on w
leaves ``v + (J / (r m)) w``. Both are offered. The wheel speed is scaled to
``s = -(J / (r m)) w`` [m/s] so that ``c Ep = E1`` in both cases and one set
of STA gains fits either.

Model structure. With the full five-state model, sliding on the ring speed is
not realisable at some periods: a held injection on the ring is mostly taken
up by the torsional spring within the step (at 1 ms only 3% of it reaches the
ring speed) and the zero dynamics of the sampled system have a zero at -2.45,
so forcing the sampled ring speed to its measurement diverges. The
rigid-wheel model (Kt -> infinity) has no such mode. `build_design` computes
the sampled zero dynamics at both ends of the wheel-speed range and refuses a
design whose zeros leave the unit circle.

Linear part. The f2 = kappa r |wr| z terms of Bp are linear in z for a given
wheel speed, so they are moved into the linear part, ``A(w) = Ap + w d e_z^T``
with w = |wr| taken from the measurement. The observer's linear dynamics
including the output injection L are discretised exactly (zero-order hold)
on a grid of w and interpolated, with the measured inputs (brake torque and
the measured combination fed through L) ramping linearly between samples (a
first-order hold) and the injection held. The discrete observer is then
stable at every period at which the continuous one is, explicit Euler's
h < 0.45 ms limit does not apply, the f2 coupling (up to ~175 1/s) carries no
first-order error, and a fast output injection does not lag its input by
half a step.

Output injection L (the paper's H22, with H11 = H12 = H21 = 0). H22 is the
steady-state Kalman gain of the reduced-order pair (A22, C22) from the
continuous Riccati equation, with measurement noise from the sensor spec and
process noise from the model's torque and speed uncertainty. Condition (21)
is then checked by solving Riccati equation (24) for P2 at both ends of the
wheel-speed range (a common P2 proves (21) over the whole range, since A22 is
affine in w).

STA gains. The matched perturbation's derivative bound delta grows with slip
(measured on the plant: about 120 m/s^3 below 0.2 m/s of slip, up to 1300
m/s^3 at 5 to 12 m/s on a dry road). The gains are scheduled on the
observer's slip speed with a fast-attack, slow-release filter, and at every
value of the schedule they satisfy the STA conditions of `sta` with a factor
two of margin. The paper's fixed K1 = 1, K2 = 25 cover delta up to 3.5 only.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass
from typing import overload

import numpy as np
import scipy.linalg

from . import _num
from .model import ModelKind, Output, StateSpace, separating_transform, state_space
from .params import QuarterVehicleParams
from .sta import StaGains, design_sta_gains, sta_robustness_margin


class SlidingOutput(enum.Enum):
    """Which measured output the sliding mode acts on."""

    VEHICLE_SPEED = "vehicle-speed"
    WHEEL_SPEED = "wheel-speed"


WHEEL_SPEED_GRID_STEP_RADPS = 1.0
"""Spacing of the wheel-speed grid of the discretised linear part [rad/s].

Linear interpolation error of the transition matrix on this grid is below
(step^2 / 8) (h kappa r)^2, about 4e-7 at 1 kHz and 4e-5 at 100 Hz."""

WHEEL_SPEED_GRID_MAX_RADPS = 400.0
"""Largest wheel speed of the grid [rad/s] (120 m/s at r = 0.3 m); larger speeds clamp."""


@dataclass(frozen=True)
class NoiseSpec:
    """What the observer is told about its sensors and its model.

    Parameters
    ----------
    speed_sigma_mps : float
        Standard deviation of the vehicle speed measurement [m/s].
    wheel_sigma_radps : float
        Standard deviation of the wheel (ring) speed measurement [rad/s].
    torque_sigma_nm : float
        Uncertainty of the brake torque and of the unmodelled torques, as white
        noise spectral density per second [N m].
    bristle_sigma_m_per_s : float
        Uncertainty of the bristle dynamics dz [m/s], as above.
    accel_sigma_mps2 : float
        Uncertainty of the car's measured acceleration, as above [m/s^2]; only the corner
        model (whose speed follows that acceleration) uses it.
    """

    speed_sigma_mps: float
    wheel_sigma_radps: float
    torque_sigma_nm: float
    bristle_sigma_m_per_s: float
    accel_sigma_mps2: float

    def __post_init__(self) -> None:
        for name in (
            "speed_sigma_mps",
            "wheel_sigma_radps",
            "torque_sigma_nm",
            "bristle_sigma_m_per_s",
            "accel_sigma_mps2",
        ):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"noise {name} must be finite and > 0, got {value!r}")


@dataclass(frozen=True)
class GainSchedule:
    """Scheduling of the STA gains on the slip speed.

    The perturbation bound is ``delta(vr) = delta0 + delta_slope * min(|vr|, vr_cap)``
    and the gains follow `sta.design_sta_gains`.

    Parameters
    ----------
    delta0_mps3 : float
        Bound at zero slip [m/s^3].
    delta_slope_mps3_per_mps : float
        Growth of the bound with slip speed [m/s^3 per m/s].
    vr_cap_mps : float
        Slip speed above which the bound stays constant [m/s].
    zeta1_per_s : float
        Linear growth bound of the perturbation in the sliding error [1/s].
    release_time_s : float
        Time constant with which the scheduled slip decays after a peak [s].
    """

    delta0_mps3: float
    delta_slope_mps3_per_mps: float
    vr_cap_mps: float
    zeta1_per_s: float
    release_time_s: float

    def __post_init__(self) -> None:
        for name in ("delta0_mps3", "vr_cap_mps", "release_time_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"gain schedule {name} must be > 0, got {getattr(self, name)!r}")
        for name in ("delta_slope_mps3_per_mps", "zeta1_per_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"gain schedule {name} must be >= 0, got {getattr(self, name)!r}")

    @overload
    def delta(self, vr_abs_mps: float) -> float: ...
    @overload
    def delta(self, vr_abs_mps: np.ndarray) -> np.ndarray: ...
    def delta(self, vr_abs_mps: _num.FloatOrArray) -> _num.FloatOrArray:
        """Perturbation derivative bound at a slip speed, elementwise [m/s^3]."""
        return self.delta0_mps3 + self.delta_slope_mps3_per_mps * _num.minimum(
            vr_abs_mps, self.vr_cap_mps
        )

    def gains(self, vr_abs_mps: float) -> StaGains:
        """STA gains at a slip speed."""
        return design_sta_gains(self.delta(vr_abs_mps), self.zeta1_per_s)


def default_noise_spec() -> NoiseSpec:
    """Sensor noise of a production gateway (MODEL.md) and a modest model uncertainty."""
    return NoiseSpec(
        speed_sigma_mps=0.1,
        wheel_sigma_radps=0.02,
        torque_sigma_nm=2.0,
        bristle_sigma_m_per_s=1e-4,
        accel_sigma_mps2=0.05,
    )


def declared_noise(speed_sigma_mps: float, wheel_sigma_radps: float) -> NoiseSpec:
    """The noise of the speed sensors as a user declares it, with the default model
    uncertainty (`default_noise_spec`) for the torque and the bristle rate."""
    base = default_noise_spec()
    return NoiseSpec(
        speed_sigma_mps=speed_sigma_mps,
        wheel_sigma_radps=wheel_sigma_radps,
        torque_sigma_nm=base.torque_sigma_nm,
        bristle_sigma_m_per_s=base.bristle_sigma_m_per_s,
        accel_sigma_mps2=base.accel_sigma_mps2,
    )


def default_gain_schedule() -> GainSchedule:
    """Envelope of the perturbation derivative measured on the plant, times about 1.5.

    Measured max |d(E1 f3)/dt| (sim_ecu plant, hard braking, 0.1 ms step):
    ~125 m/s^3 below 0.2 m/s of slip on every surface, 600 at 0.5-1 m/s and
    1340 at 5-12 m/s on dry asphalt; less on wetter surfaces.
    """
    return GainSchedule(
        delta0_mps3=200.0,
        delta_slope_mps3_per_mps=600.0,
        vr_cap_mps=3.5,
        zeta1_per_s=50.0,
        release_time_s=0.5,
    )


@dataclass(frozen=True)
class ReducedOrderCheck:
    """Result of the check of condition (21) on the reduced-order error dynamics."""

    lipschitz: float
    """l2 used in (21) [1/s]."""
    p2: np.ndarray
    """Solution of the Riccati equation (24) at the first vertex."""
    max_eig_lhs: float
    """Largest eigenvalue of the left side of (21) over the vertices (< 0 required)."""
    min_singular_distance: float
    """min over w of sigma_min(A22 - H22 - j w I) over the vertices (> l2 required)."""
    closed_loop_eigenvalues: np.ndarray
    """Eigenvalues of A22 - H22 at the first vertex."""

    @property
    def holds(self) -> bool:
        """Whether condition (21) is satisfied at every vertex."""
        return self.max_eig_lhs < 0.0 and self.min_singular_distance > self.lipschitz


class DesignError(ValueError):
    """The requested observer cannot be built (the message says why)."""


@dataclass(frozen=True)
class ObserverDesign:
    """Everything the observer step needs, computed once.

    Attributes
    ----------
    params : QuarterVehicleParams
        Model parameters.
    ss : StateSpace
        The state-space form the observer uses (full or rigid wheel).
    period_s : float
        Observer period h [s].
    sliding : SlidingOutput
        The output the sliding mode acts on.
    sliding_row : ndarray, shape (n,)
        c with s = c x [m/s]; c Ep = E1.
    sliding_scale : float
        Factor from the measured sliding output (v [m/s] or w [rad/s]) to s [m/s].
    other_coeff : float
        alpha in ``o_bar = o - alpha s``, the f3-free measured combination.
    innovation_row : ndarray, shape (n,)
        o_bar as a function of the state: the innovation is ``o_bar_meas - innovation_row @ x``.
    reacquire_dir : ndarray, shape (n,)
        Direction that changes o_bar by one unit and leaves s unchanged.
    transform : ndarray, shape (n, n)
        T of (11).
    l_gain : ndarray, shape (n,)
        Output injection of o_bar's innovation in original coordinates.
    injection_dir : ndarray, shape (n,)
        Ep / E1, the direction of the STA injection.
    omega_grid_step : float
        Spacing of the wheel-speed grid [rad/s].
    step_table : ndarray, shape (n_grid, n, n + 7)
        One observer step on the wheel-speed grid, packed as
        ``[Phi | Gamma1 B | Gamma2 B | g]`` with B = [brake_dir, drag_dir, L]:
        Phi, Gamma1, Gamma2 from `_hold_matrices` for the closed-loop linear
        part (inputs held plus ramped), g = Gamma1 Ep / E1 the injection's
        effect over one step. x_free = M[:, :n+6] @ [x, Tb, v^2, o_bar, dTb, 0, do_bar].
    step_table_diff : ndarray, shape (n_grid, n, n + 7)
        Forward differences of step_table along the grid (for interpolation).
    schedule : GainSchedule
        STA gain schedule.
    noise : NoiseSpec
        Noise the design assumed.
    check21 : ReducedOrderCheck
        The check of condition (21).
    max_sampled_zero : float
        Largest modulus of the zeros of the sampled sliding channel (< 1 required).
    other_error_var : float
        Steady variance of the reduced-order estimate of the other output, from
        the Kalman design (v [m^2/s^2] or w [rad^2/s^2]).
    other_error_time_s : float
        Correlation time of that error: the slowest closed-loop time constant [s].
    self_gain : tuple of float
        (g0, g1) with A_bar_11(w) = g0 + g1 w: how the sliding coordinate feeds
        back on itself in the model [1/s, 1/s per rad/s].
    """

    params: QuarterVehicleParams
    ss: StateSpace
    period_s: float
    sliding: SlidingOutput
    sliding_row: np.ndarray
    sliding_scale: float
    other_coeff: float
    innovation_row: np.ndarray
    reacquire_dir: np.ndarray
    transform: np.ndarray
    l_gain: np.ndarray
    injection_dir: np.ndarray
    omega_grid_step: float
    step_table: np.ndarray
    step_table_diff: np.ndarray
    schedule: GainSchedule
    noise: NoiseSpec
    check21: ReducedOrderCheck
    max_sampled_zero: float
    other_error_var: float
    other_error_time_s: float
    self_gain: tuple[float, float]

    @property
    def e1(self) -> float:
        """E1 = sigma1 sigma0 g [1/s]."""
        return self.ss.e1

    @property
    def phi_table(self) -> np.ndarray:
        """Transition matrices Phi(w) on the grid, shape (n_grid, n, n)."""
        return self.step_table[:, :, : self.ss.n]

    @property
    def injection_table(self) -> np.ndarray:
        """Injection columns g(w) = Gamma1(w) Ep / E1 on the grid, shape (n_grid, n)."""
        return self.step_table[:, :, -1]

    @functools.cached_property
    def sliding_index(self) -> int:
        """Position of the state the sliding output measures."""
        i = self.ss.index
        return i.v if self.sliding is SlidingOutput.VEHICLE_SPEED else i.wheel

    @property
    def sliding_noise_mps(self) -> float:
        """Noise of the measured sliding output in its scaled units [m/s]."""
        if self.sliding is SlidingOutput.VEHICLE_SPEED:
            return self.noise.speed_sigma_mps
        return abs(self.sliding_scale) * self.noise.wheel_sigma_radps

    def describe(self) -> str:
        """Human-readable summary of the design (gains, eigenvalues, condition (21))."""
        c = self.check21
        eig = ", ".join(f"{z.real:.4g}{z.imag:+.4g}j" for z in c.closed_loop_eigenvalues)
        g_low = self.schedule.gains(0.0)
        cap = self.schedule.vr_cap_mps
        g_high = self.schedule.gains(cap)
        zeta1 = self.schedule.zeta1_per_s
        return "\n".join(
            [
                f"model: {self.ss.kind.value}, sliding output: {self.sliding.value}, "
                f"period {self.period_s * 1e3:.4g} ms",
                f"L (per unit of o_bar innovation): {np.array2string(self.l_gain, precision=4)}",
                f"closed-loop eigenvalues of A22 - H22: {eig}",
                "steady error of the other output's estimate: "
                + (
                    f"{math.sqrt(self.other_error_var):.3g} m/s (vehicle speed)"
                    if self.sliding is SlidingOutput.WHEEL_SPEED
                    else f"{math.sqrt(self.other_error_var):.3g} rad/s (wheel speed)"
                )
                + f" std, correlation time {self.other_error_time_s:.3g} s",
                f"condition (21): l2 = {c.lipschitz:.4g}, max eig of (21) = {c.max_eig_lhs:.4g}, "
                f"min sigma_min(A22 - H22 - jwI) = {c.min_singular_distance:.4g}: "
                f"{'holds' if c.holds else 'FAILS'}",
                f"largest zero of the sampled sliding channel: {self.max_sampled_zero:.6f}",
                f"STA gains at zero slip: K1 = {g_low.k1:.4g}, K2 = {g_low.k2:.4g}, "
                f"K3 = {g_low.k3:.4g} "
                f"(margin {sta_robustness_margin(g_low, self.schedule.delta(0.0), zeta1):.3f}); "
                f"at {cap:g} m/s and above: K1 = {g_high.k1:.4g}, K2 = {g_high.k2:.4g} "
                f"(margin {sta_robustness_margin(g_high, self.schedule.delta(cap), zeta1):.3f})",
            ]
        )


def linear_part(ss: StateSpace, wheel_speed_abs_radps: float) -> np.ndarray:
    """A(w) = Ap + w d e_z^T: the linear part with the f2 terms at wheel speed w."""
    a = ss.a.copy()
    a[:, ss.index.z] += wheel_speed_abs_radps * ss.f2_dir
    return a


def sliding_row(ss: StateSpace, sliding: SlidingOutput) -> tuple[np.ndarray, float, Output]:
    """Sliding row c (with c Ep = E1), the scale from the measurement, and the other output."""
    p = ss.params
    row = np.zeros(ss.n)
    if sliding is SlidingOutput.VEHICLE_SPEED:
        if ss.accel_input:
            raise DesignError(
                "the corner model's vehicle speed follows the measured acceleration and carries "
                "no unknown input: slide on the wheel speed"
            )
        row[ss.index.v] = 1.0
        return row, 1.0, Output.WR
    scale = -ss.wheel_inertia_kgm2 / (p.wheel_radius_m * p.mass_kg)
    row[ss.index.wheel] = scale
    return row, scale, Output.V


def _hold_matrices(a: np.ndarray, step_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact hold matrices of dx = A x + u(t) over one step, from one augmented expm.

    Returns (Phi, Gamma1, Gamma2) with, for u ramping linearly from u_k to u_k+1,
    ``x_k+1 = Phi x_k + Gamma1 u_k + Gamma2 (u_k+1 - u_k)``:
    Phi = e^(A h), Gamma1 = int_0^h e^(A s) ds, Gamma2 = (1/h) int_0^h e^(A s) (h - s) ds.
    """
    n = a.shape[0]
    m = np.zeros((3 * n, 3 * n))
    m[:n, :n] = a * step_s
    m[:n, n : 2 * n] = np.eye(n) * step_s
    m[n : 2 * n, 2 * n :] = np.eye(n)
    em = scipy.linalg.expm(m)
    return em[:n, :n], em[:n, n : 2 * n], em[:n, 2 * n :]


def _reduced(
    ss: StateSpace, t: np.ndarray, omega: float, other: Output
) -> tuple[np.ndarray, np.ndarray, float]:
    """A22, C22 of the transformed system at wheel speed omega.

    Also alpha, of o = alpha s + C22 x2.
    """
    t_inv = np.linalg.inv(t)
    a_bar = t @ linear_part(ss, omega) @ t_inv
    c_bar = ss.c[other] @ t_inv
    return a_bar[1:, 1:], c_bar[1:], float(c_bar[0])


def _lipschitz_l2(ss: StateSpace, t: np.ndarray, max_speed_mps: float) -> float:
    """Lipschitz constant of the remaining nonlinearity (drag, f1) in x_bar2 coordinates."""
    if ss.accel_input:
        return 0.0  # the acceleration is an input: no term is left that depends on the state
    t_inv = np.linalg.inv(t)
    grad = np.zeros((ss.n, ss.n))
    grad[:, ss.index.v] = 2.0 * max_speed_mps * ss.drag_dir
    g_bar = (t @ grad @ t_inv)[1:, 1:]
    return float(np.linalg.norm(g_bar, 2))


def _min_singular_distance(a_cl: np.ndarray) -> float:
    """min over w >= 0 of sigma_min(A - j w I).

    Evaluated on a log grid that includes the modal frequencies.
    """
    eig = np.linalg.eigvals(a_cl)
    grid = np.concatenate([[0.0], np.logspace(-3, 5, 801), np.abs(eig.imag)])
    eye = np.eye(a_cl.shape[0])
    return min(float(np.linalg.svd(a_cl - 1j * w * eye, compute_uv=False)[-1]) for w in grid)


RICCATI_EPS = 1e-3
"""epsilon of Riccati equation (24)."""

MAX_SPEED_MPS = 70.0
"""Largest vehicle speed for the Lipschitz bound of the drag term [m/s]."""


def _solve_riccati_24(a_cl: np.ndarray, l2: float) -> np.ndarray:
    """P2 solving P A + A^T P + l2^2 P P + (1 + eps) I = 0 via the stable Hamiltonian subspace."""
    n = a_cl.shape[0]
    ham = np.block([[a_cl, (l2 * l2) * np.eye(n)], [-(1.0 + RICCATI_EPS) * np.eye(n), -a_cl.T]])
    w, v = np.linalg.eig(ham)
    stable = v[:, w.real < 0.0]
    if stable.shape[1] != n:
        raise DesignError("Riccati equation (24) has no stabilising solution: condition (21) fails")
    p2 = np.real(stable[n:] @ np.linalg.inv(stable[:n]))
    return 0.5 * (p2 + p2.T)


def check_condition_21(
    ss: StateSpace, t: np.ndarray, h22: np.ndarray, other: Output, omegas: tuple[float, ...]
) -> ReducedOrderCheck:
    """Check (21) at each vertex of the wheel-speed range with one P2 from (24) at the first.

    A22 is affine in the wheel speed, so one P2 that satisfies (21) at both
    ends satisfies it on the whole interval (the left side of (21) is affine
    in A22 for fixed P2).
    """
    l2 = _lipschitz_l2(ss, t, MAX_SPEED_MPS)
    worst_eig = -math.inf
    worst_dist = math.inf
    p2: np.ndarray | None = None
    eig0: np.ndarray | None = None
    for omega in omegas:
        a22, c22, _ = _reduced(ss, t, omega, other)
        a_cl = a22 - np.outer(h22, c22)
        if p2 is None:
            p2 = _solve_riccati_24(a_cl, l2)
            eig0 = np.linalg.eigvals(a_cl)
        lhs = p2 @ a_cl + a_cl.T @ p2 + (l2 * l2) * p2 @ p2 + np.eye(a_cl.shape[0])
        worst_eig = max(worst_eig, float(np.max(np.linalg.eigvalsh(0.5 * (lhs + lhs.T)))))
        worst_dist = min(worst_dist, _min_singular_distance(a_cl))
    assert p2 is not None and eig0 is not None
    return ReducedOrderCheck(l2, p2, worst_eig, worst_dist, eig0)


def _process_noise(ss: StateSpace, t: np.ndarray, noise: NoiseSpec) -> np.ndarray:
    """Process noise spectral density of x_bar2 from torque and bristle uncertainty."""
    i = ss.index
    g = np.zeros((ss.n, 4 if ss.accel_input else 3))
    # Torque uncertainty on the braked body and on the measured wheel body
    # (the same body in the rigid model), and bristle-rate uncertainty on z; for the corner
    # model, the uncertainty of the acceleration its speed follows.
    g[i.hub, 0] = -noise.torque_sigma_nm * ss.brake_dir[i.hub]
    g[i.wheel, 1] = noise.torque_sigma_nm / ss.wheel_inertia_kgm2
    g[i.z, 2] = noise.bristle_sigma_m_per_s
    if ss.accel_input:
        g[i.v, 3] = noise.accel_sigma_mps2
    gb = (t @ g)[1:]
    # A small floor keeps the Riccati solution well posed in unexcited directions.
    return gb @ gb.T + 1e-12 * np.eye(ss.n - 1)


def design_output_injection(
    ss: StateSpace, t: np.ndarray, other: Output, noise: NoiseSpec, rate_hz: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """H22 as the steady Kalman gain of (A22, C22).

    Returns H22, L in original coordinates, and the steady variance of the
    estimate of the other output (the Kalman covariance projected on C22).
    """
    a22, c22, _ = _reduced(ss, t, NOMINAL_WHEEL_SPEED_RADPS, other)
    # The innovation of o_bar is e_o - alpha e_s; in the sliding mode e_s = 0, so
    # it carries the other sensor's noise only.
    sigma_o2 = noise.speed_sigma_mps**2 if other is Output.V else noise.wheel_sigma_radps**2
    # White measurement noise of variance sigma^2 sampled at f has spectral density sigma^2 / f.
    r = np.array([[sigma_o2 / rate_hz]])
    q = _process_noise(ss, t, noise)
    pk = scipy.linalg.solve_continuous_are(a22.T, c22[:, None], q, r)
    h22 = (pk @ c22) / r[0, 0]
    l_orig = np.linalg.inv(t) @ np.concatenate([[0.0], h22])
    return h22, l_orig, float(c22 @ pk @ c22)


NOMINAL_WHEEL_SPEED_RADPS = 80.0
"""Wheel speed at which H22 is designed [rad/s] (about 86 km/h)."""


def _self_gain(ss: StateSpace, t: np.ndarray) -> tuple[float, float]:
    """A_bar_11 of T A(w) T^-1 as g0 + g1 w."""
    t_inv = np.linalg.inv(t)
    g0 = float((t @ linear_part(ss, 0.0) @ t_inv)[0, 0])
    g1 = float((t @ linear_part(ss, 1.0) @ t_inv)[0, 0]) - g0
    return g0, g1


def sampled_zero_dynamics(phi: np.ndarray, g: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Eigenvalues of the sampled observer when the injection holds c x at zero every step.

    With ``x+ = Phi x + g nu`` and nu chosen so that ``c x+ = 0``, the
    remaining dynamics are ``x+ = (I - g c / (c g)) Phi x``: one eigenvalue is
    zero, the others are the zeros of the sampled channel from nu to s.
    """
    gamma = float(row @ g)
    if gamma <= 0.0:
        return np.array([math.inf])
    return np.linalg.eigvals((np.eye(phi.shape[0]) - np.outer(g, row) / gamma) @ phi)


def build_design(
    params: QuarterVehicleParams,
    period_s: float,
    sliding: SlidingOutput = SlidingOutput.WHEEL_SPEED,
    kind: ModelKind = ModelKind.RIGID,
    noise: NoiseSpec | None = None,
    schedule: GainSchedule | None = None,
    measurement_rate_hz: float | None = None,
) -> ObserverDesign:
    """Build the observer design for a model, period and sliding output.

    Parameters
    ----------
    params : QuarterVehicleParams
        Model parameters the observer assumes.
    period_s : float
        Observer period h [s].
    sliding : SlidingOutput
        Output the sliding mode acts on.
    kind : ModelKind
        Full five-state model or rigid-wheel model.
    noise : NoiseSpec, optional
        Sensor and model noise for the L design; `default_noise_spec` if omitted.
    schedule : GainSchedule, optional
        STA gain schedule; `default_gain_schedule` if omitted.
    measurement_rate_hz : float, optional
        Rate of independent measurement samples, for the noise density in the L
        design [Hz]; 1 / period_s if omitted (sub-stepped observers pass the
        slower sample rate).

    Raises
    ------
    DesignError
        If (24) has no stabilising solution, (21) fails, or the sampled
        sliding channel has a zero outside the unit circle.
    """
    if not (period_s > 0.0 and math.isfinite(period_s)):
        raise DesignError(f"observer period must be > 0, got {period_s!r}")
    noise = noise if noise is not None else default_noise_spec()
    schedule = schedule if schedule is not None else default_gain_schedule()
    ss = state_space(params, kind)
    row, scale, other = sliding_row(ss, sliding)
    t = separating_transform(ss.e, row)
    rate = measurement_rate_hz if measurement_rate_hz is not None else 1.0 / period_s
    h22, l_orig, other_var = design_output_injection(ss, t, other, noise, rate)
    _, c22, alpha = _reduced(ss, t, 0.0, other)
    check = check_condition_21(ss, t, h22, other, (0.0, WHEEL_SPEED_GRID_MAX_RADPS))
    if not check.holds:
        raise DesignError(
            f"condition (21) fails: max eigenvalue {check.max_eig_lhs:.3g}, "
            f"sigma_min distance {check.min_singular_distance:.3g} <= l2 {check.lipschitz:.3g}"
        )
    # o_bar innovation = o_bar_meas - C22 (N x); as a row acting on x: C22 @ T[1:].
    innov_row = c22 @ t[1:]
    n_grid = int(round(WHEEL_SPEED_GRID_MAX_RADPS / WHEEL_SPEED_GRID_STEP_RADPS)) + 1
    phi = np.empty((n_grid, ss.n, ss.n))
    gam = np.empty((n_grid, ss.n, ss.n))
    ramp = np.empty((n_grid, ss.n, ss.n))
    for i in range(n_grid):
        a_cl = linear_part(ss, i * WHEEL_SPEED_GRID_STEP_RADPS) - np.outer(l_orig, innov_row)
        phi[i], gam[i], ramp[i] = _hold_matrices(a_cl, period_s)
    injection_dir = ss.e / ss.e1
    inj = gam @ injection_dir
    max_zero = max(
        float(np.max(np.abs(sampled_zero_dynamics(phi[i], inj[i], row))))
        for i in (0, n_grid // 4, n_grid - 1)
    )
    if not max_zero < 1.0:
        raise DesignError(
            f"the {kind.value} model sampled at {period_s * 1e3:.4g} ms has a zero at "
            f"|z| = {max_zero:.3g} "
            f"in its {sliding.value} channel: holding that output to its samples diverges; "
            "use the rigid-wheel model or slide on the vehicle speed"
        )
    inputs = np.column_stack([ss.brake_dir, ss.drag_dir, l_orig])
    table = np.concatenate([phi, gam @ inputs, ramp @ inputs, inj[:, :, None]], axis=2)
    diff = np.zeros_like(table)
    diff[:-1] = table[1:] - table[:-1]
    return ObserverDesign(
        params=params,
        ss=ss,
        period_s=period_s,
        sliding=sliding,
        sliding_row=row,
        sliding_scale=scale,
        other_coeff=alpha,
        innovation_row=innov_row,
        reacquire_dir=np.linalg.inv(t) @ np.concatenate([[0.0], c22 / float(c22 @ c22)]),
        transform=t,
        l_gain=l_orig,
        injection_dir=injection_dir,
        omega_grid_step=WHEEL_SPEED_GRID_STEP_RADPS,
        step_table=table,
        step_table_diff=diff,
        schedule=schedule,
        noise=noise,
        check21=check,
        max_sampled_zero=max_zero,
        other_error_var=other_var,
        other_error_time_s=float(1.0 / np.min(np.abs(check.closed_loop_eigenvalues.real))),
        self_gain=_self_gain(ss, t),
    )
