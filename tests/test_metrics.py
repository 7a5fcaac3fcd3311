"""Metrics on signals whose answers are known by construction."""

import numpy as np
import pytest

from estimator_svc.analysis.metrics import plateau_metrics, run_metrics


def _signals():
    t = np.arange(0.0, 2.0, 1e-3)
    truth = np.where(t < 1.0, 4.0, 1.0)
    # Estimate: exact on the first plateau, then a first-order approach (tau 0.1 s) to the
    # new value, with a 0.05 amplitude square wave chatter at 50 Hz after 1.5 s.
    est = np.where(t < 1.0, 4.0, 1.0 + 3.0 * np.exp(-(t - 1.0) / 0.1))
    chatter = (t >= 1.5) * 0.05 * np.sign(np.sin(2 * np.pi * 50 * t))
    return t, truth, est + chatter


def test_settling_delay_and_chattering() -> None:
    t, truth, est = _signals()
    obs = np.ones_like(t, dtype=bool)
    m = plateau_metrics(t, truth, est, est - 0.1, est + 0.1, obs, obs, 1.0, 2.0, "dry", 4.0)
    # Within 10% of 1.0 once 3 exp(-s/0.1) <= 0.1: s = 0.1 ln 30 = 0.340 s (one sample of 1 ms).
    assert m.settling_s == pytest.approx(0.1 * np.log(30.0), abs=2e-3)
    # Half way from 4 to 1 (2.5): 3 exp(-s/0.1) = 1.5, s = 0.1 ln 2 = 0.0693 s.
    assert m.delay_s == pytest.approx(0.1 * np.log(2.0), abs=2e-3)
    # After settling (0.66 s span from t = 1.34 s): the exponential's remaining 0.1, then
    # from t = 1.5 s a +/-0.05 square wave at 50 Hz: one 0.05 step on, then 50 jumps of 0.1
    # in 0.5 s. (0.1 + 0.05 + 5.0) / 0.66 = 7.80 per second; 2% for the sampled edges.
    assert m.chattering_per_s == pytest.approx((0.1 + 0.05 + 5.0) / 0.66, rel=0.02)


def test_the_settling_clock_starts_once_the_observer_is_settled() -> None:
    t, truth, est = _signals()
    obs = np.ones_like(t, dtype=bool)
    # The observer converges at 1.2 s: the estimate's approach (0.340 s from the switch,
    # see above) then has 0.140 s left; without the flag the clock runs from the switch.
    settled = t >= 1.2
    m = plateau_metrics(
        t, truth, est, est - 0.1, est + 0.1, obs, obs, 1.0, 2.0, "dry", 4.0, settled
    )
    assert m.settling_s == pytest.approx(0.1 * np.log(30.0) - 0.2, abs=2e-3)
    # Settled only after the estimate is already within the band: no time at all.
    late = t >= 1.5
    m = plateau_metrics(t, truth, est, est - 0.1, est + 0.1, obs, obs, 1.0, 2.0, "dry", 4.0, late)
    assert m.settling_s == 0.0
    # The run reports where the clock started.
    run = run_metrics(
        t, truth, est, est - 0.1, est + 0.1, obs, obs, [(1.0, 2.0, "dry")], settled=settled
    )
    assert run.observer_settled_s == pytest.approx(1.2, abs=1e-9)
    assert (
        run_metrics(t, truth, est, est, est, obs, obs, [(1.0, 2.0, "dry")]).observer_settled_s
        is None
    )
    # The medians and the observable fraction do not depend on the flag.
    m0 = plateau_metrics(t, truth, est, est - 0.1, est + 0.1, obs, obs, 1.0, 2.0, "dry", 4.0)
    assert m.median_err == m0.median_err and m.observable_fraction == m0.observable_fraction


def test_errors_and_coverage() -> None:
    t = np.arange(0.0, 1.0, 1e-3)
    truth = np.full_like(t, 2.0)
    est = truth * (1.0 + 0.01 * np.sign(np.sin(40 * t)))
    obs = t > 0.5
    m = run_metrics(t, truth, est, est - 0.03, est + 0.03, obs, obs, [(0.0, 1.0, "wet")])
    p = m.plateaus[0]
    assert p.median_err == pytest.approx(0.01)
    assert p.observable_fraction == pytest.approx(
        0.499, abs=1e-9
    )  # t > 0.5 on a 1 ms grid: 499 of 1000
    assert p.coverage == 1.0 and m.coverage == 1.0
    m2 = run_metrics(t, truth, est, est - 0.01, est + 0.01, obs, obs, [(0.0, 1.0, "wet")])
    assert m2.coverage == 0.0  # the band (+/- 0.01) misses the 0.02 error everywhere
