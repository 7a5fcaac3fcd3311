"""The generalised STA: implicit and explicit discrete steps, gain conditions."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator_svc.core._observer_kernel import explicit_sta, implicit_sta
from estimator_svc.core.sta import (
    StaGains,
    design_sta_gains,
    sta_hinf_norm,
    sta_robustness_margin,
)

H = 1e-3
DELTA = 50.0  # bound on the derivative of the disturbance below [m/s^3]


def disturbance(t: float) -> float:
    """A matched disturbance with |d/dt| <= 40 < DELTA: 3 + 2 sin(20 t)."""
    return 3.0 + 2.0 * math.sin(20.0 * t)


def run(
    implicit: bool, steps: int = 3000, e0: float = 0.5, delta: float = DELTA
) -> tuple[np.ndarray, np.ndarray]:
    """de/dt = nu + disturbance, integrated exactly over each step with nu held."""
    g = design_sta_gains(delta, 0.0)
    e, w = e0, 0.0
    es, nus = [], []
    for k in range(steps):
        t = k * H
        # The disturbance's integral over the step (exact for this test plant).
        d_int = 3.0 * H - (math.cos(20.0 * (t + H)) - math.cos(20.0 * t)) * 2.0 / 20.0
        if implicit:
            e_free = e + d_int
            e, nu, w, _ = implicit_sta(e_free, w, H, H, g.k1, g.k2, g.k3)
        else:
            nu, w = explicit_sta(e, w, H, g.k1, g.k2, g.k3)
            e = e + H * nu + d_int
        es.append(e)
        nus.append(nu)
    return np.array(es), np.array(nus)


def test_implicit_step_reaches_zero_in_finite_time_and_holds_it_exactly() -> None:
    e, nu = run(implicit=True)
    # Finite time: from some step on the error is exactly zero (not merely small), and
    # that step comes within 0.5 s from e0 = 0.5 m/s.
    hit = int(np.flatnonzero(e != 0.0)[-1]) + 1
    assert hit < 500
    assert np.all(e[hit:] == 0.0)
    # and the injection is the discrete equivalent value: minus the disturbance's mean over
    # the step, so within h * max|d'| / 2 = 0.02 of -disturbance(t).
    t = (np.arange(e.size) + 0.5) * H
    np.testing.assert_allclose(
        nu[hit + 1 :], -np.array([disturbance(x) for x in t[hit + 1 :]]), atol=0.021
    )


def test_explicit_step_chatters_where_implicit_does_not() -> None:
    # Gains sized for hard braking (perturbation derivative bound 2000 m/s^3): explicit
    # Euler's limit cycle grows with the gains, the implicit step's sliding set with them.
    e_imp, nu_imp = run(implicit=True, delta=2000.0)
    e_exp, nu_exp = run(implicit=False, delta=2000.0)
    tail = slice(1000, None)
    # Explicit Euler keeps a limit cycle around zero: the error never settles at 0 ...
    assert np.all(np.abs(e_exp[tail]) > 0.0)
    assert np.max(np.abs(e_exp[tail])) > 1e-6
    # ... and its injection moves far more per step than the disturbance explains:
    # the disturbance's own total variation over the tail is about 40 per second.
    tv_exp = np.sum(np.abs(np.diff(nu_exp[tail]))) / (e_exp[tail].size * H)
    tv_imp = np.sum(np.abs(np.diff(nu_imp[tail]))) / (e_imp[tail].size * H)
    assert tv_imp < 30.0 and tv_exp > 10.0 * tv_imp


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    e_free=st.floats(-10.0, 10.0),
    w=st.floats(-100.0, 100.0),
    gamma=st.floats(1e-5, 1e-2),
    k1=st.floats(0.1, 500.0),
    k2=st.floats(1.0, 1e5),
    k3=st.floats(0.0, 500.0),
)
def test_implicit_step_solves_its_own_equation(
    e_free: float, w: float, gamma: float, k1: float, k2: float, k3: float
) -> None:
    e, nu, w_next, s = implicit_sta(e_free, w, gamma, H, k1, k2, k3)
    # nu is the law evaluated at e_next with the selected s in Sign(e_next) ...
    law = -k1 * math.sqrt(abs(e)) * s - k3 * e + w_next
    assert nu == pytest.approx(law, rel=1e-9, abs=1e-9 * (1.0 + abs(nu)))
    # ... and e_next is where that injection takes the error.
    assert e == pytest.approx(e_free + gamma * nu, rel=1e-9, abs=1e-12)
    assert -1.0 <= s <= 1.0
    assert e == 0.0 or s == math.copysign(1.0, e)


def test_hinf_norm_matches_a_frequency_sweep() -> None:
    for k1, k2 in ((1.0, 25.0), (7.0, 25.0), (35.4, 400.0), (0.5, 0.1)):
        w = np.logspace(-3, 4, 200001)
        sweep = np.max(1.0 / np.abs(-2.0 * w * w + 1j * k1 * w + k2))
        assert sta_hinf_norm(k1, k2) == pytest.approx(sweep, rel=1e-4)


def test_paper_gains_fail_the_condition_and_designed_gains_meet_it() -> None:
    # Rath et al.: K1 = 1, K2 = 25 for zeta2 = 10.68. By the bounded-real condition they
    # cover a perturbation derivative of 1 / ||G||_inf = 3.5 only.
    assert sta_robustness_margin(StaGains(1.0, 25.0, 0.31), 10.68, 0.1) < 0.0
    assert 1.0 / sta_hinf_norm(1.0, 25.0) == pytest.approx(3.53, abs=0.01)
    for delta in (10.68, 200.0, 2300.0):
        g = design_sta_gains(delta, 50.0)
        # Designed with a factor two: delta ||G||_inf is about 0.51.
        assert sta_robustness_margin(g, delta, 50.0) == pytest.approx(0.488, abs=0.01)


def test_gain_validation() -> None:
    with pytest.raises(ValueError, match="k2"):
        StaGains(1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="k1"):
        StaGains(-1.0, 1.0, 0.0)
