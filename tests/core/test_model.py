"""The state-space form (5)-(9) against the physical equations (2)-(4)."""

import numpy as np
import pytest

from estimator_svc.core.design import SlidingOutput, sliding_row
from estimator_svc.core.model import (
    ModelKind,
    physical_rhs,
    separating_transform,
    state_space,
    stribeck,
)
from estimator_svc.core.params import paper_parameters


def _random_states(n: int) -> np.ndarray:
    rng = np.random.default_rng(7)
    v = rng.uniform(1.0, 40.0, n)
    wr = v / 0.3 * rng.uniform(0.0, 1.2, n)
    ww = wr + rng.normal(0.0, 0.5, n)
    th = rng.normal(0.0, 5e-4, n)
    z = rng.normal(0.0, 1e-3, n)
    return np.column_stack([v, ww, wr, th, z])


def test_state_space_equals_physics() -> None:
    p = paper_parameters()
    ss = state_space(p)
    rng = np.random.default_rng(8)
    for x in _random_states(500):
        tb, xi = rng.uniform(0.0, 1500.0), rng.uniform(0.5, 10.0)
        ref = physical_rhs(x, tb, xi, p)
        # Same arithmetic regrouped: agreement to a few ulps of the largest term.
        scale = np.maximum(np.abs(ref), 1e-9 * np.max(np.abs(ref)) + 1e-12)
        np.testing.assert_array_less(np.abs(ss.rhs(x, tb, xi) - ref) / scale, 1e-9)


def _rigid_physics(x: np.ndarray, tb: float, xi: float) -> np.ndarray:
    """Rigid wheel written from the physical equations, independently of state_space."""
    p = paper_parameters()
    v, w, z = x
    vr = v - p.wheel_radius_m * w
    h = stribeck(vr, p)
    dz = (
        vr
        - p.lugre_stiffness_per_m * xi * abs(vr) * z / h
        - p.load_distribution_per_m * p.wheel_radius_m * abs(w) * z
    )
    fx = p.normal_load_n * (
        p.lugre_stiffness_per_m * z + p.lugre_damping_s_per_m * dz + p.lugre_viscous_s_per_m * vr
    )
    dv = (
        -fx
        - p.air_drag_kg_per_m * v * v
        - p.rolling_resistance_s_per_m * p.mass_kg * p.gravity_mps2 * v
    ) / p.mass_kg
    dw = (p.wheel_radius_m * fx - tb) / p.wheel_inertia_kgm2
    return np.array([dv, dw, dz])


def test_rigid_state_space_equals_rigid_physics() -> None:
    ss = state_space(paper_parameters(), ModelKind.RIGID)
    rng = np.random.default_rng(9)
    for x5 in _random_states(300):
        x = x5[[0, 2, 4]]
        tb, xi = rng.uniform(0.0, 1500.0), rng.uniform(0.5, 10.0)
        ref = _rigid_physics(x, tb, xi)
        scale = np.maximum(np.abs(ref), 1e-9 * np.max(np.abs(ref)) + 1e-12)
        np.testing.assert_array_less(np.abs(ss.rhs(x, tb, xi) - ref) / scale, 1e-9)


def test_corner_state_space_follows_the_measured_acceleration() -> None:
    # The corner model is the rigid wheel with dv = a_x: the wheel and bristle rows equal the
    # rigid physics, the speed row is the acceleration.
    ss = state_space(paper_parameters(), ModelKind.CORNER)
    rng = np.random.default_rng(10)
    for x5 in _random_states(300):
        x = x5[[0, 2, 4]]
        tb, xi, ax = rng.uniform(-800.0, 1500.0), rng.uniform(0.5, 10.0), rng.uniform(-9, 3)
        ref = _rigid_physics(x, tb, xi)
        ref[0] = ax
        scale = np.maximum(np.abs(ref), 1e-9 * np.max(np.abs(ref)) + 1e-12)
        np.testing.assert_array_less(np.abs(ss.rhs(x, tb, xi, ax) - ref) / scale, 1e-9)


def test_the_corner_model_cannot_slide_on_the_vehicle_speed() -> None:
    from estimator_svc.core.design import DesignError

    with pytest.raises(DesignError, match="wheel speed"):
        sliding_row(state_space(paper_parameters(), ModelKind.CORNER), SlidingOutput.VEHICLE_SPEED)


@pytest.mark.parametrize(
    ("kind", "sliding"),
    [
        (k, s)
        for k in ModelKind
        for s in SlidingOutput
        if not (k is ModelKind.CORNER and s is SlidingOutput.VEHICLE_SPEED)  # refused: above
    ],
)
def test_transform_confines_the_unknown_input_to_the_sliding_coordinate(
    kind: ModelKind, sliding: SlidingOutput
) -> None:
    ss = state_space(paper_parameters(), kind)
    row, _, _ = sliding_row(ss, sliding)
    t = separating_transform(ss.e, row)
    te = t @ ss.e
    # T Ep = [E1, 0, ..., 0] (11), and the scaling makes c Ep = E1 for both outputs.
    assert te[0] == pytest.approx(ss.e1, rel=1e-12)
    np.testing.assert_allclose(te[1:], 0.0, atol=1e-9 * ss.e1)
    assert np.linalg.matrix_rank(t) == ss.n


def test_paper_eigenvalues_match_model_md() -> None:
    eig = np.linalg.eigvals(state_space(paper_parameters()).a)
    # MODEL.md: -2092 +/- 3809j, -150 +/- 144j and about -0.05 (printed to 3-4 digits).
    torsion = eig[np.argmax(np.abs(eig))]
    assert abs(torsion.real + 2092) < 1.0 and abs(abs(torsion.imag) - 3809) < 1.0
    assert np.min(np.abs(eig)) == pytest.approx(0.05, abs=0.005)
