"""The discrete HOSM observer (12)/(28) and its sliding-mode baselines.

Continuous observer (12)::

    dx_hat = A(w) x_hat + Bp'(x_hat, Tb) + L (o_bar - C22 N x_hat) + (Ep / E1) nu

where A(w) carries the f2 terms (see `design`), Bp' is the rest of Bp (drag
and brake torque), o_bar is the f3-free measured combination and nu is the
robust injection on the sliding error ``e = c x_hat - s_meas``.

One step from t_{k-1} to t_k, taken when the measurements of t_k are in:

1. ``x_free = Phi(w) x_hat + Gamma1(w) u_{k-1} + Gamma2(w) (u_k - u_{k-1})``:
   the closed-loop linear part solved exactly with the measured inputs (brake
   torque, o_bar through L) ramping between samples and drag held;
2. the injection's effect over the step is ``g = Gamma(w) Ep / E1`` and on
   the sliding error ``gamma = c g``;
3. the injection nu is chosen by the front end:

   * ``IMPLICIT_STA``: backward-Euler STA on ``e_free = c x_free - s_k``
     (`sta.implicit_sta_step`): the error is held at exactly zero inside the
     discrete sliding set, with no numerical chattering;
   * ``EXPLICIT_STA``: forward-Euler STA on the error at t_{k-1};
   * ``SMO``: first-order sliding mode, nu = -rho sign(e) at t_{k-1};

4. ``x_hat_k = x_free + g nu``.

When the sliding output has no fresh sample, the step holds the injection
at the STA's integral state and does not update it: the observer predicts
rather than tracking a stale value. Once e = de/dt = 0 the injection equals
the equivalent value E1 f3 (30), so ``f3_hat = nu / E1``.
"""

from __future__ import annotations

import enum
import math
from typing import NamedTuple

import numpy as np

from . import _num
from .design import ObserverDesign, SlidingOutput
from .sta import explicit_sta_step, implicit_sta_step, scheduled_gains


class FrontEnd(enum.Enum):
    """The law that computes the injection nu."""

    IMPLICIT_STA = "implicit-sta"
    EXPLICIT_STA = "explicit-sta"
    SMO = "smo"


SMO_RHO0_MPS2 = 1.2
SMO_RHO_SLOPE_PER_S = 7.2
"""First-order SMO gain rho = rho0 + slope |vr| [m/s^2]: 1.2 times the envelope of
|E1 f3| measured on the plant (about 6 |vr| + 1 m/s^2). A discrete first-order SMO
needs rho close to the equivalent value: with rho h far above the perturbation per
step it locks into a period-2 cycle whose mean injection is zero."""


class Measurement(NamedTuple):
    """Measured inputs for one observer step (floats, or arrays for a batch).

    Attributes
    ----------
    v_mps : float or ndarray
        Vehicle speed [m/s].
    wr_radps : float or ndarray
        Ring (wheel) angular speed [rad/s].
    tb_nm : float or ndarray
        Brake torque [N m].
    fresh_sliding : bool or ndarray
        Whether the sliding output (v or wr) has a new sample at this step.
    ax_mps2 : float or ndarray
        The car's longitudinal acceleration [m/s^2] (the corner model's speed follows it;
        the other models do not use it).
    v_sigma_mps : float or ndarray
        Standard deviation of the vehicle speed's slow error [m/s] where the speed is itself
        an estimate (the corner model's ground speed); 0 where the design's own slow error is
        all there is.
    """

    v_mps: float | np.ndarray
    wr_radps: float | np.ndarray
    tb_nm: float | np.ndarray
    fresh_sliding: bool | np.ndarray
    ax_mps2: float | np.ndarray = 0.0
    v_sigma_mps: float | np.ndarray = 0.0


class ObserverState(NamedTuple):
    """State of the observer between steps.

    Attributes
    ----------
    x : ndarray, shape (5,) or (N, 5)
        State estimate x_hat.
    w : float or ndarray
        Integral state of the STA [m/s^2].
    slip_sched : float or ndarray
        Scheduling slip speed (fast attack, slow release) [m/s].
    last : Measurement
        Measurement of the previous step (inputs are averaged over the step).
    """

    x: np.ndarray
    w: float | np.ndarray
    slip_sched: float | np.ndarray
    last: Measurement


class StepResult(NamedTuple):
    """What one observer step reports besides its new state.

    Attributes
    ----------
    nu : float or ndarray
        Injection applied over the step [m/s^2].
    e_sliding : float or ndarray
        Sliding error at the end of the step (after the injection) [m/s].
    in_sliding_set : bool or ndarray
        Whether the implicit step ended inside the discrete sliding set.
    o_bar : float or ndarray
        The f3-free measured combination at the new instant (see `other_bar`).
    s_meas : float or ndarray
        The measured sliding output at the new instant [m/s].
    """

    nu: float | np.ndarray
    e_sliding: float | np.ndarray
    in_sliding_set: bool | np.ndarray
    o_bar: float | np.ndarray
    s_meas: float | np.ndarray


def _step_matrix(design: ObserverDesign, omega: _num.FloatOrArray) -> np.ndarray:
    """The packed step matrix [Phi | Gamma1 B | Gamma2 B | g] at wheel speed omega.

    Linear interpolation on the grid; shape (n, n + 7), or (N, n, n + 7) for a batch.
    """
    n = design.step_table.shape[0]
    pos = _num.minimum(_num.maximum(omega / design.omega_grid_step, 0.0), float(n - 1) - 1e-9)
    if isinstance(pos, float):
        i = int(pos)
        return design.step_table[i] + (pos - i) * design.step_table_diff[i]
    idx = pos.astype(np.intp)
    return design.step_table[idx] + (pos - idx)[:, None, None] * design.step_table_diff[idx]


def sliding_measurement(design: ObserverDesign, m: Measurement) -> _num.FloatOrArray:
    """The measured sliding output s in m/s (v, or the scaled wheel speed)."""
    if design.sliding is SlidingOutput.VEHICLE_SPEED:
        return m.v_mps
    return design.sliding_scale * m.wr_radps


def other_bar(
    design: ObserverDesign, m: Measurement, s_hat: _num.FloatOrArray | None = None
) -> _num.FloatOrArray:
    """The f3-free measured combination o_bar = o - alpha s.

    Where the sliding output has no fresh sample and ``s_hat`` (the observer's own
    sliding coordinate) is given, s_hat stands in for the stale sample: a fresh
    other output is not paired with an old sliding output.
    """
    s = sliding_measurement(design, m)
    if s_hat is not None:
        s = _num.where(m.fresh_sliding, s, s_hat)
    o = m.wr_radps if design.sliding is SlidingOutput.VEHICLE_SPEED else m.v_mps
    return o - design.other_coeff * s


def _component(x: np.ndarray, i: int) -> _num.FloatOrArray:
    """One state component: a float for x of shape (n,), an array (N,) for (N, n)."""
    if x.ndim == 1:
        return float(x[i])
    return x[:, i]


def initial_state(design: ObserverDesign, x0: np.ndarray, first: Measurement) -> ObserverState:
    """Observer state at start-up.

    Parameters
    ----------
    design : ObserverDesign
        The observer design.
    x0 : ndarray, shape (n,) or (N, n)
        Initial state estimate in the design's model coordinates.
    first : Measurement
        The first measurement (its inputs start the averaging).
    """
    x = np.array(x0, dtype=float)
    if x.shape[-1] != design.ss.n:
        raise ValueError(
            f"initial state has {x.shape[-1]} components, "
            f"the {design.ss.kind.value} model {design.ss.n}"
        )
    zero = 0.0 if x.ndim == 1 else np.zeros(x.shape[0])
    return ObserverState(x=x, w=zero, slip_sched=zero, last=first)


def state_from_measurement(
    design: ObserverDesign, m: Measurement, batch: int | None = None
) -> np.ndarray:
    """A start-up estimate from one measurement.

    Speeds measured, no twist, no bristle deflection.
    """
    shape = (design.ss.n,) if batch is None else (batch, design.ss.n)
    x = np.zeros(shape)
    i = design.ss.index
    x[..., i.v] = m.v_mps
    x[..., i.wheel] = m.wr_radps
    x[..., i.hub] = m.wr_radps
    return x


def step(
    state: ObserverState, meas: Measurement, design: ObserverDesign, front_end: FrontEnd
) -> tuple[ObserverState, StepResult]:
    """Advance the observer by one period with the measurement of the new instant.

    Parameters
    ----------
    state : ObserverState
        State at t_{k-1}.
    meas : Measurement
        Measurement at t_k (held values where a signal has no new sample).
    design : ObserverDesign
        Precomputed design.
    front_end : FrontEnd
        Injection law.
    """
    ss = design.ss
    idx = ss.index
    h = design.period_s
    last = state.last
    x = state.x
    omega = 0.5 * (_num.absolute(last.wr_radps) + _num.absolute(meas.wr_radps))
    m = _step_matrix(design, omega)
    n = ss.n

    # Measured inputs ramp from t_{k-1} to t_k (first-order hold); drag is held.
    v_prev = _component(x, idx.v)
    pivot = design.sliding_index
    c = float(design.sliding_row[pivot])
    s_hat = c * _component(x, pivot)
    o_prev = other_bar(design, last, s_hat)
    o_now = other_bar(design, meas, s_hat)
    do = o_now - o_prev
    # The auxiliary input: air drag on v^2, held over the step; or, for the corner model, the
    # car's acceleration, ramping like the other measured inputs.
    if ss.accel_input:
        aux, daux = last.ax_mps2, meas.ax_mps2 - last.ax_mps2
    else:
        aux, daux = v_prev * v_prev, 0.0 * v_prev
    if x.ndim == 1:
        vec = np.empty(n + 6)
        vec[:n] = x
        vec[n:] = (last.tb_nm, aux, o_prev, meas.tb_nm - last.tb_nm, daux, do)
        x_free = m[:, : n + 6] @ vec
        g = m[:, n + 6]
    else:
        cols = (last.tb_nm, aux, o_prev, meas.tb_nm - last.tb_nm, daux + 0.0 * v_prev, do)
        vec = np.concatenate([x, np.column_stack(np.broadcast_arrays(*cols))], axis=1)
        x_free = np.matmul(m[:, :, : n + 6], vec[:, :, None])[:, :, 0]
        g = m[:, :, n + 6]
    gamma = c * _component(g, pivot)
    s_meas = sliding_measurement(design, meas)

    sched = design.schedule
    k1, k2, k3 = scheduled_gains(sched.delta(state.slip_sched), sched.zeta1_per_s)
    fresh = meas.fresh_sliding

    in_set: bool | np.ndarray
    if front_end is FrontEnd.IMPLICIT_STA:
        e_free = c * _component(x_free, pivot) - s_meas
        _, nu_new, w_new, s = implicit_sta_step(e_free, state.w, gamma, h, k1, k2, k3)
        in_set = _num.absolute(s) < 1.0
        nu_hold = state.w
    else:
        e_prev = c * _component(x, pivot) - sliding_measurement(design, last)
        if front_end is FrontEnd.EXPLICIT_STA:
            nu_new, w_new = explicit_sta_step(e_prev, state.w, h, k1, k2, k3)
            nu_hold = state.w
        else:
            rho = SMO_RHO0_MPS2 + SMO_RHO_SLOPE_PER_S * state.slip_sched
            nu_new = -rho * _num.sign(e_prev)
            w_new = state.w
            nu_hold = nu_new
        in_set = False if x.ndim == 1 else np.zeros(x.shape[0], dtype=bool)
    nu = _num.where(fresh, nu_new, nu_hold)
    w = _num.where(fresh, w_new, state.w)
    x_new = x_free + (g * nu if x.ndim == 1 else g * np.asarray(nu)[:, None])
    e_sliding = c * _component(x_new, pivot) - s_meas

    vr_abs = _num.absolute(
        _component(x_new, idx.v) - ss.params.wheel_radius_m * _component(x_new, idx.wheel)
    )
    decay = math.exp(-h / sched.release_time_s)
    released = state.slip_sched * decay
    slip_sched = _num.where(vr_abs > released, vr_abs, released)
    new_state = ObserverState(x=x_new, w=w, slip_sched=slip_sched, last=meas)
    return new_state, StepResult(
        nu=nu, e_sliding=e_sliding, in_sliding_set=in_set, o_bar=o_now, s_meas=s_meas
    )
