"""Generalised super-twisting algorithm (STA): discrete steps and gain conditions.

The steps below are computed by `_observer_kernel.implicit_sta` and `explicit_sta`; this
module designs the gains.

The paper's robust term (13), for a sliding error e [m/s]::

    nu = -K1 |e|^(1/2) sign(e) - K3 e + w,      dw/dt = -K2 sign(e)

Over one step of length h the observer's sliding error responds to the
injection as ``e_next = e_free + gamma * nu``, where ``e_free`` is the error
the step would reach with no injection and ``gamma > 0`` is the injection's
gain on the error over the step (``gamma = h`` for a pure integrator; the
observer computes it from the zero-order hold of its linear part).

Explicit (forward-Euler) step: the sign and the root are taken at the error
at the start of the step. It chatters: once the error is near zero, each step
overshoots by about gamma * h * K2.

Implicit (backward-Euler) step, Brogliato, Polyakov, Efimov (IEEE TAC 2020):
the law is evaluated at ``e_next`` with the set-valued sign, giving with
``b = e_free + gamma * w``::

    (1 + gamma K3) e_next + gamma K1 |e_next|^(1/2) s = b - gamma h K2 s,
    s in Sign(e_next)

* ``|b| <= gamma h K2``: e_next = 0, s = b / (gamma h K2) (the discrete
  sliding set: the error is held at zero exactly and nu is the discrete
  equivalent injection);
* otherwise s = sign(b) and t = |e_next|^(1/2) is the positive root of
  ``(1 + gamma K3) t^2 + gamma K1 t - (|b| - gamma h K2) = 0``.

Gain conditions (Moreno and Osorio's linear framework for the STA): with
``zeta = [|e|^(1/2) sign(e), w]`` the unperturbed STA reads
``dzeta/dt = |zeta1|^-1 (A zeta + B rho~)`` with A = [[-K1/2, 1/2], [-K2, 0]],
B = [0, 1]^T and the perturbation derivative entering as ``rho~ = |zeta1| rho``,
``|rho| <= delta``. By the S-procedure a quadratic Lyapunov function exists
iff A is Hurwitz and ``delta * ||G||_inf < 1`` with
``G(s) = 1 / (2 s^2 + K1 s + K2)`` (the bounded-real lemma). The linear term
K3 e dominates a perturbation growing like ``zeta1 |e|`` when K3 > zeta1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import _num


@dataclass(frozen=True)
class StaGains:
    """Gains of the generalised STA (13).

    Parameters
    ----------
    k1 : float
        Gain of the square-root term [(m/s)^(1/2)/s].
    k2 : float
        Gain of the integral (sign) term [m/s^3].
    k3 : float
        Gain of the linear term [1/s].
    """

    k1: float
    k2: float
    k3: float

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "k3"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f"STA gain {name} must be finite and >= 0, got {value!r}")
        if self.k2 <= 0.0:
            raise ValueError(f"STA gain k2 must be > 0, got {self.k2!r}")


def sta_hinf_norm(k1: float, k2: float) -> float:
    """H-infinity norm of G(s) = 1 / (2 s^2 + K1 s + K2), the STA's perturbation channel."""
    if k1 <= 0.0 or k2 <= 0.0:
        return math.inf
    # |G(jw)|^-2 = (K2 - 2 w^2)^2 + K1^2 w^2, minimised at w^2 = (4 K2 - K1^2) / 8 if positive.
    w2 = (4.0 * k2 - k1 * k1) / 8.0
    if w2 <= 0.0:
        return 1.0 / k2
    return 1.0 / math.sqrt((k2 - 2.0 * w2) ** 2 + k1 * k1 * w2)


def sta_robustness_margin(gains: StaGains, delta: float, zeta1: float = 0.0) -> float:
    """Margin of the STA gain conditions; the conditions hold iff the result is > 0.

    Returns ``min(1 - delta ||G||_inf, (K3 - zeta1) / max(K3, 1))``: the first
    term is the bounded-real condition for a perturbation whose derivative is
    bounded by ``delta`` [m/s^3], the second the dominance of a linearly
    growing perturbation ``|rho1| <= zeta1 |e|`` [1/s] by the linear term.

    Parameters
    ----------
    gains : StaGains
        The gains to check.
    delta : float
        Bound on the derivative of the matched perturbation [m/s^3].
    zeta1 : float
        Linear growth bound of the perturbation in the error [1/s].
    """
    bounded_real = 1.0 - delta * sta_hinf_norm(gains.k1, gains.k2)
    linear = (gains.k3 - zeta1) / max(gains.k3, 1.0) if zeta1 > 0.0 else 1.0
    return min(bounded_real, linear)


# Gains scale with the perturbation bound delta as K1 = c1 sqrt(delta),
# K2 = c2 delta: the bounded-real condition is then independent of delta.
# c2 = 2 and c1 = 2.5 give delta ||G||_inf = 0.5 (a factor two of margin) and
# G well damped (4 K2 - K1^2 = 1.75 delta > 0, the resonance is shallow).
STA_C1 = 2.5
STA_C2 = 2.0


def scheduled_gains(
    delta: _num.FloatOrArray, zeta1: float
) -> tuple[_num.FloatOrArray, _num.FloatOrArray, float]:
    """(K1, K2, K3) = (c1 sqrt(delta), c2 delta, 2 zeta1), elementwise: the loop's form of
    `design_sta_gains`, without the validation a frozen record costs per step."""
    return STA_C1 * _num.sqrt(delta), STA_C2 * delta, 2.0 * zeta1


def design_sta_gains(delta: float, zeta1: float) -> StaGains:
    """STA gains meeting the conditions with a factor two of margin.

    Parameters
    ----------
    delta : float
        Bound on the derivative of the matched perturbation [m/s^3].
    zeta1 : float
        Linear growth bound of the perturbation [1/s].
    """
    if delta <= 0.0 or not math.isfinite(delta):
        raise ValueError(f"perturbation bound delta must be finite and > 0, got {delta!r}")
    k1, k2, k3 = scheduled_gains(delta, zeta1)
    return StaGains(k1=float(k1), k2=float(k2), k3=k3)
