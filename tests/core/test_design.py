"""Discretisation and gain design of the HOSM observer."""

import numpy as np
import pytest
from scipy.integrate import quad_vec
from scipy.linalg import expm

from estimator_svc.core.design import (
    DesignError,
    SlidingOutput,
    _hold_matrices,
    build_design,
)
from estimator_svc.core.model import ModelKind
from estimator_svc.core.params import paper_parameters

RATES_HZ = (1000.0, 500.0, 200.0, 100.0)


def test_hold_matrices_match_quadrature() -> None:
    a = np.array([[-3.0, 1.0, 0.0], [0.5, -20.0, 2.0], [0.0, -1.0, -0.1]])
    h = 0.01
    phi, g1, g2 = _hold_matrices(a, h)
    np.testing.assert_allclose(phi, expm(a * h), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(g1, quad_vec(lambda s: expm(a * s), 0, h)[0], rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(
        g2, quad_vec(lambda s: expm(a * s) * (h - s) / h, 0, h)[0], rtol=1e-10, atol=1e-15
    )


@pytest.mark.parametrize("rate_hz", RATES_HZ)
@pytest.mark.parametrize(
    ("kind", "sliding"),
    [
        (ModelKind.RIGID, SlidingOutput.WHEEL_SPEED),
        (ModelKind.RIGID, SlidingOutput.VEHICLE_SPEED),
        (ModelKind.FULL, SlidingOutput.VEHICLE_SPEED),
        (ModelKind.CORNER, SlidingOutput.WHEEL_SPEED),
    ],
)
def test_design_holds_condition_21_and_is_stable_at_every_rate(
    rate_hz: float, kind: ModelKind, sliding: SlidingOutput
) -> None:
    d = build_design(paper_parameters(), 1.0 / rate_hz, sliding, kind)
    assert d.check21.holds
    assert np.all(d.check21.closed_loop_eigenvalues.real < 0.0)
    # The discretised closed-loop linear part is stable on the whole wheel-speed grid, and
    # so is the sampled zero dynamics of the sliding channel.
    for phi in d.phi_table[::50]:
        assert np.max(np.abs(np.linalg.eigvals(phi))) < 1.0
    assert d.max_sampled_zero < 1.0
    text = d.describe()
    assert "closed-loop eigenvalues" in text and "holds" in text


def test_ring_speed_sliding_on_the_full_model_is_refused_at_1_khz() -> None:
    # The torsional spring takes up a held ring injection within the step: the sampled
    # channel has a zero near -2.45 and holding the ring speed diverges.
    with pytest.raises(DesignError, match="zero"):
        build_design(paper_parameters(), 1e-3, SlidingOutput.WHEEL_SPEED, ModelKind.FULL)


def test_explicit_euler_would_be_unstable_where_the_zoh_is_not() -> None:
    d = build_design(paper_parameters(), 1e-3, SlidingOutput.VEHICLE_SPEED, ModelKind.FULL)
    a = d.ss.a
    # MODEL.md: explicit Euler on Ap is unstable above h ~ 0.45 ms.
    assert np.max(np.abs(np.linalg.eigvals(np.eye(5) + 1e-3 * a))) > 1.0
    assert np.max(np.abs(np.linalg.eigvals(expm(a * 1e-3)))) < 1.0


def test_invalid_period_is_rejected() -> None:
    with pytest.raises(DesignError, match="period"):
        build_design(paper_parameters(), 0.0)
