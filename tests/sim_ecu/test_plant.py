"""The simulated vehicle: Jacobian, integrator against scipy's Radau, physical sanity."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sim_ecu.plant import PlantState, QuarterCarPlant, default_plant_params, initial_state


@pytest.mark.parametrize("xi", [1.0, 4.0, 8.0])
def test_analytic_jacobian_matches_central_differences(xi: float) -> None:
    plant = QuarterCarPlant(default_plant_params())
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = np.array(
            [
                rng.uniform(5, 35),
                rng.uniform(0, 110),
                rng.uniform(0, 110),
                rng.normal(0, 3e-4),
                rng.normal(0, 1e-3),
                rng.uniform(0, 1200),
            ]
        )
        cmd = rng.uniform(0, 1200)
        jac = plant.jacobian(q, cmd, xi)
        num = np.empty_like(jac)
        for j in range(6):
            d = 1e-6 * max(1.0, abs(q[j])) if j not in (3, 4) else 1e-9
            qp, qm = q.copy(), q.copy()
            qp[j] += d
            qm[j] -= d
            num[:, j] = (plant.rhs(qp, cmd, xi) - plant.rhs(qm, cmd, xi)) / (2 * d)
        # Central differences on a function with |.| and sqrt(|.|): agreement to 1e-5 of the
        # Jacobian's scale away from the kinks (random states are away from vr = 0 a.s.).
        np.testing.assert_allclose(jac, num, atol=1e-5 * np.max(np.abs(jac)), rtol=1e-5)


@pytest.mark.parametrize(("xi", "peak_nm"), [(1.0, 1000.0), (2.5, 420.0), (4.0, 150.0)])
def test_integrator_matches_radau_at_tight_tolerance(xi: float, peak_nm: float) -> None:
    """Fixed-step SDIRK at the default 0.1 ms step against Radau (rtol 1e-10)."""
    params = default_plant_params()
    plant = QuarterCarPlant(params)

    def cmd(t: float) -> float:
        return peak_nm * min(t / 0.5, 1.0)

    t_end = 1.0
    sol = solve_ivp(
        lambda t, y: plant.rhs(y, cmd(t), xi),
        (0.0, t_end),
        initial_state(30.0, params),
        method="Radau",
        rtol=1e-10,
        atol=1e-13,
        jac=lambda t, y: plant.jacobian(y, cmd(t), xi),
        dense_output=True,
    )
    h = 1e-4
    q = initial_state(30.0, params)
    worst = 0.0
    scale = np.array([1.0, 1.0, 1.0, 1e-4, 1e-3, 1.0])
    for k in range(int(round(t_end / h))):
        q = plant.step(q, h, cmd((k + 0.5) * h), xi)
        worst = max(worst, float(np.max(np.abs(q - sol.sol((k + 1) * h)) / scale)))
    # Second order at 0.1 ms with the command sampled at mid-step: errors below 1e-4 of
    # each state's scale (1 m/s, 1 rad/s, 1e-4 rad, 1e-3 m, 1 N m) over hard braking.
    assert worst < 1e-4


def test_brake_stops_the_wheel_but_never_spins_it_backwards() -> None:
    params = default_plant_params()
    plant = QuarterCarPlant(params)
    q = initial_state(20.0, params)
    for _ in range(20000):  # 2 s of 3000 N m on ice: the wheel locks at once
        q = plant.step(q, 1e-4, 3000.0, 8.0)
    assert abs(q[PlantState.WW]) < 0.5 and q[PlantState.WW] > -0.05
    assert q[PlantState.V] > 0.0 and np.all(np.isfinite(q))


def test_a_locking_wheel_at_a_coarse_step_is_integrated_by_splitting() -> None:
    """536 N m on ice at 8 m/s locks the wheel within 0.1 s; at a 0.2 ms step the stage's
    Newton iteration fails on the steep brake-direction term and the step is split."""
    params = default_plant_params()
    plant = QuarterCarPlant(params)
    q = initial_state(8.0, params)
    for _ in range(2500):
        q = plant.step(q, 2e-4, 536.0, 8.9)
        assert np.all(np.isfinite(q))
    assert q[PlantState.WW] < 1.0 and q[PlantState.V] > 0.0
