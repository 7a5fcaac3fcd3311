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
     (`sta`): the error is held at exactly zero inside the
     discrete sliding set, with no numerical chattering;
   * ``EXPLICIT_STA``: forward-Euler STA on the error at t_{k-1};
   * ``SMO``: first-order sliding mode, nu = -rho sign(e) at t_{k-1};

4. ``x_hat_k = x_free + g nu``.

When the sliding output has no fresh sample, the step holds the injection
at the STA's integral state and does not update it: the observer predicts
rather than tracking a stale value. Once e = de/dt = 0 the injection equals
the equivalent value E1 f3 (30), so ``f3_hat = nu / E1``.

The step is computed by `_observer_kernel.observer_step`, with the design's step table
(`design.ObserverDesign.step_table`) interpolated at the mean wheel speed of the step.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import _num
from .design import ObserverDesign, SlidingOutput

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


def sliding_measurement(design: ObserverDesign, m: Measurement) -> _num.FloatOrArray:
    """The measured sliding output s in m/s (v, or the scaled wheel speed)."""
    if design.sliding is SlidingOutput.VEHICLE_SPEED:
        return m.v_mps
    return design.sliding_scale * m.wr_radps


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
