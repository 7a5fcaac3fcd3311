"""The four-wheel car: its integrator against scipy's Radau, load transfer, the driveline's
balance at a steady speed, split mu."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sim_ecu.car import (
    FRONT_CORNERS,
    LEFT_CORNERS,
    REAR_CORNERS,
    RIGHT_CORNERS,
    STATE_SCALE,
    BodyState,
    CarInputs,
    CarIntegrator,
    CarPlant,
    CornerState,
    DrivenAxle,
    car_initial_state,
    corner_view,
    cruise_torque_nm,
    default_car_params,
    resistance_force_n,
    state_index,
)
from sim_ecu.car_scenarios import (
    DRY_XI,
    SNOW_XI,
    CarScenario,
    CarTruth,
    run_car,
    split_road,
    uniform_road,
)

RADAU_WINDOW_S = 0.75
RADAU_START_MPS = 20.0
SPLIT_XI = (DRY_XI, SNOW_XI, DRY_XI, SNOW_XI)


def _radau_inputs(t_s: float, cruise_nm: float) -> CarInputs:
    """Full throttle, then a brake ramp that locks the front wheel on snow, on split mu."""
    drive = float(np.interp(t_s, [0.0, 0.15, 0.2, 0.25], [cruise_nm, 1500.0, 1500.0, 0.0]))
    brake = float(np.interp(t_s, [0.25, 0.45], [0.0, 2000.0]))
    grade = float(np.interp(t_s, [0.0, RADAU_WINDOW_S], [0.0, 0.02]))
    return CarInputs(brake, drive, SPLIT_XI, grade)


def test_integrator_matches_radau_at_tight_tolerance() -> None:
    """Fixed-step SDIRK at 0.1 ms against Radau (rtol 1e-10) through full throttle, a brake
    ramp past the lock torque of the front wheel on snow and a grade, on split mu."""
    params = default_car_params()
    plant = CarPlant(params)
    cruise = cruise_torque_nm(params, RADAU_START_MPS, 0.0)
    q0 = car_initial_state(params, RADAU_START_MPS, cruise)
    sol = solve_ivp(
        lambda t, y: plant.rhs(y, _radau_inputs(t, cruise)),
        (0.0, RADAU_WINDOW_S),
        q0,
        method="Radau",
        rtol=1e-10,
        atol=1e-12 * STATE_SCALE,
        jac=lambda t, y: plant.jacobian(y, _radau_inputs(t, cruise)),
        dense_output=True,
    )
    assert sol.success
    h = 1e-4
    n = int(round(RADAU_WINDOW_S / h))
    integrator = CarIntegrator(plant)
    q = q0.copy()
    ours = np.empty((n, q.size))
    for k in range(n):
        q = integrator.step(q, h, _radau_inputs((k + 0.5) * h, cruise))
        ours[k] = q
    ref = sol.sol(h * np.arange(1, n + 1)).T
    # The window does what it says: the snow-side front hub stops, the dry side's does not.
    fr, fl = state_index(CornerState.WW, 1), state_index(CornerState.WW, 0)
    assert ref[-1, fr] < 1.0 and ref[-1, fl] > 40.0
    # Each state's error relative to its own range over the window (no smaller than its
    # typical scale). Second order at 0.1 ms: halving the step cuts the worst error by four,
    # so it is the scheme's truncation error, not Newton's or Radau's (Radau at rtol 1e-11
    # moves by under 1e-8 of the same scales). The largest, 2.2e-4, is the twist of the
    # snow-side front wheel at 0.4 s, where that wheel, spun up by the throttle, slows
    # through the ground speed: at vr = 0 the |vr| and sqrt(|vr|) of the friction model are
    # not smooth, and a fixed step crosses the kink. 5e-4 leaves a factor of two over it.
    scale = np.maximum(np.max(np.abs(ref), axis=0), STATE_SCALE)
    worst = np.max(np.abs(ours - ref), axis=0) / scale
    assert np.max(worst) < 5e-4, worst


def test_jacobian_matches_central_differences() -> None:
    params = default_car_params()
    plant = CarPlant(params)
    rng = np.random.default_rng(5)
    for _ in range(5):
        q = car_initial_state(params, rng.uniform(8.0, 30.0), rng.uniform(0.0, 800.0))
        view = corner_view(q)
        view[CornerState.WR] *= rng.uniform(0.8, 1.0, 4)
        view[CornerState.WW] = view[CornerState.WR] * rng.uniform(0.99, 1.01, 4)
        view[CornerState.TH] = rng.normal(0.0, 3e-4, 4)
        view[CornerState.Z] = rng.normal(0.0, 1e-3, 4)
        view[CornerState.TB] = rng.uniform(0.0, 800.0, 4)
        u = CarInputs(rng.uniform(0, 2000), rng.uniform(0, 1000), SPLIT_XI, 0.01)
        jac = plant.jacobian(q, u)
        num = np.empty_like(jac)
        for j in range(q.size):
            d = 1e-6 * STATE_SCALE[j]
            qp, qm = q.copy(), q.copy()
            qp[j] += d
            qm[j] -= d
            num[:, j] = (plant.rhs(qp, u) - plant.rhs(qm, u)) / (2 * d)
        # Forward differences at sqrt(eps) against central ones: agreement to 1e-5 of the
        # Jacobian's scale away from the kinks of |.| (random states are away from vr = 0).
        np.testing.assert_allclose(jac, num, atol=1e-5 * np.max(np.abs(jac)), rtol=1e-4)


def _scenario(name: str, duration_s: float, **kw: object) -> CarScenario:
    params = default_car_params()
    base: dict[str, object] = dict(
        name=name,
        description="",
        duration_s=duration_s,
        initial_speed_mps=20.0,
        road=(uniform_road(0.0, DRY_XI, "dry"),),
        brake_points=((0.0, 0.0),),
        drive_points=((0.0, 0.0),),
        grade_points=((0.0, 0.0),),
        params=params,
    )
    return CarScenario(**(base | kw))  # type: ignore[arg-type]


@functools.cache
def _accelerate_then_brake() -> CarTruth:
    """0.1 s cruise, 0.6 s at 1200 N m of drive torque, 0.8 s at 1500 N m of braking, on a
    3% grade."""
    params = default_car_params()
    grade = math.atan(0.03)
    cruise = cruise_torque_nm(params, 20.0, grade)
    sc = _scenario(
        "accelerate-brake",
        1.5,
        drive_points=((0.0, cruise), (0.1, cruise), (0.2, 1200.0), (0.7, 1200.0), (0.8, 0.0)),
        brake_points=((0.0, 0.0), (0.75, 0.0), (0.85, 1500.0)),
        grade_points=((0.0, grade),),
    )
    return run_car(sc, 1000.0)


def test_load_transfer_has_the_right_sign_and_size() -> None:
    t = _accelerate_then_brake()
    p = t.scenario.params
    m, g = p.mass_kg, p.gravity_mps2
    fz = t.normal_load_n
    # The four loads always carry the weight's component normal to the road.
    np.testing.assert_allclose(np.sum(fz, axis=1), m * g * np.cos(t.grade_rad), rtol=1e-12)
    # The front axle loses (M (a + g sin(grade)) + D) h / L: the body's inertia, gravity along
    # the road and the air drag at the centre of gravity's height pitch it backwards.
    drag = p.drag_kg_per_m * t.v_mps**2
    static_front = p.front_static_share * m * g * np.cos(t.grade_rad)
    transfer = (m * (t.a_mps2 + g * np.sin(t.grade_rad)) + drag) * p.cg_height_m / p.wheelbase_m
    front = np.sum(fz[:, FRONT_CORNERS], axis=1)
    # The loop of acceleration and loads is solved in closed form: equal up to rounding.
    np.testing.assert_allclose(front, static_front - transfer, rtol=1e-12)
    accelerating = (t.t_s > 0.4) & (t.t_s < 0.7)
    braking = t.t_s > 1.1
    assert np.all(t.a_mps2[accelerating] > 1.0) and np.all(t.a_mps2[braking] < -2.0)
    # Size: above 1 m/s^2 uphill the front loses at least M (1 + g sin(grade)) h / L = 420 N;
    # braking below -2 m/s^2 it gains at least M (2 - 0.29) h / L less the drag's 30 N.
    assert np.all(front[accelerating] < static_front[accelerating] - 400.0)
    assert np.all(front[braking] > static_front[braking] + 400.0)
    # Left and right stay equal on a uniform road.
    np.testing.assert_allclose(fz[:, 0], fz[:, 1], rtol=1e-12)
    np.testing.assert_allclose(
        np.sum(fz[:, REAR_CORNERS], axis=1), m * g * np.cos(t.grade_rad) - front, rtol=1e-12
    )


def test_forces_balance_the_acceleration() -> None:
    """M a = -sum Fx - drag - rolling - M g sin(grade), and the drive torque reaches the
    driven wheels only."""
    t = _accelerate_then_brake()
    p = t.scenario.params
    resist = np.array(
        [resistance_force_n(p, v, th) for v, th in zip(t.v_mps, t.grade_rad, strict=True)]
    )
    # An identity of the closed-form acceleration: equal up to rounding.
    np.testing.assert_allclose(
        p.mass_kg * t.a_mps2,
        -np.sum(t.friction_force_n, axis=1) - resist,
        atol=1e-9 * p.mass_kg * 9.81,
    )
    assert np.all(t.drive_torque_nm[:, REAR_CORNERS] == 0.0)
    np.testing.assert_allclose(t.drive_torque_nm[:, 0], t.drive_torque_nm[:, 1])
    np.testing.assert_allclose(t.mu, t.friction_force_n / t.normal_load_n, rtol=1e-12)


@pytest.mark.parametrize("axle", list(DrivenAxle))
def test_steady_cruise_drive_torque_balances_the_resistances(axle: DrivenAxle) -> None:
    params = default_car_params().with_changes(driven_axle=axle)
    grade = math.atan(0.02)
    cruise = cruise_torque_nm(params, 20.0, grade)
    sc = _scenario(
        "cruise", 1.0, drive_points=((0.0, cruise),), grade_points=((0.0, grade),), params=params
    )
    t = run_car(sc, 100.0)
    settled = t.t_s > 0.5
    # The car starts with no bristle deflection and loses about 1.5 mm/s in the first
    # milliseconds while the tyre forces build up; then the torque holds it. What is left,
    # 2e-5 m/s^2, is the drag's change with that loss of speed: 1e-4 m/s^2 is balance
    # against the 0.41 m/s^2 the resistances would decelerate the car with without it.
    assert np.max(np.abs(t.a_mps2[settled])) < 1e-4
    assert abs(t.v_mps[-1] - 20.0) < 5e-3
    free = ~params.driven
    # Non-driven wheels roll freely: well under 1 N of force (against 690 N of resistances).
    assert np.max(np.abs(t.friction_force_n[settled][:, free]), initial=0.0) < 1.0
    # The driven wheels' forces add up to the resistances (to 1e-6 here, the speed's loss).
    resist = resistance_force_n(params, 20.0, grade)
    np.testing.assert_allclose(-np.sum(t.friction_force_n[-1]), resist, rtol=1e-5)


def test_split_mu_the_low_friction_side_slips_more_under_the_same_torque() -> None:
    sc = _scenario(
        "split",
        1.2,
        road=(split_road(0.0, DRY_XI, SNOW_XI, "split"),),
        brake_points=((0.0, 0.0), (0.2, 0.0), (0.5, 500.0)),
    )
    t = run_car(sc, 1000.0)
    late = t.t_s > 0.8
    left, right = list(LEFT_CORNERS), list(RIGHT_CORNERS)
    np.testing.assert_array_equal(t.brake_torque_nm[:, left], t.brake_torque_nm[:, right])
    slip_left = t.slip_velocity_mps[late][:, left]
    slip_right = t.slip_velocity_mps[late][:, right]
    # The same torque, so the same force once settled, takes more slip on snow: five times
    # as much on the front wheels here, twice on the less loaded rear ones (at low slip the
    # bristles' speed-dependent term, not xi, sets the slip, so the ratio grows with force).
    assert np.all(slip_right > 1.5 * slip_left) and np.all(slip_left > 0.0)
    assert np.all(slip_right[:, 0] > 4.0 * slip_left[:, 0])
    np.testing.assert_array_equal(t.xi[:, left], DRY_XI)
    np.testing.assert_array_equal(t.xi[:, right], SNOW_XI)


def test_a_locking_wheel_at_a_coarse_step_is_integrated_by_splitting() -> None:
    """3000 N m on ice locks the wheels within a few ms; at a 1 ms step the first Newton
    iterations diverge and the steps are split."""
    params = default_car_params()
    plant = CarPlant(params)
    integrator = CarIntegrator(plant)
    q = car_initial_state(params, 8.0, 0.0)
    u = CarInputs(6000.0, 0.0, (8.0, 8.0, 8.0, 8.0), 0.0)
    for _ in range(300):
        q = integrator.step(q, 1e-3, u)
        assert np.all(np.isfinite(q))
    view = corner_view(q)
    assert integrator.step_splits > 0
    assert np.all(np.abs(view[CornerState.WW]) < 0.5) and np.all(view[CornerState.WW] > -0.05)
    assert q[BodyState.V] > 0.0


def test_parameter_validation() -> None:
    params = default_car_params()
    with pytest.raises(ValueError, match="front_static_share"):
        params.with_changes(front_static_share=1.2)
    with pytest.raises(ValueError, match="brake_front_share"):
        params.with_changes(brake_front_share=-0.1)
    with pytest.raises(ValueError, match="mass_kg"):
        params.with_changes(mass_kg=0.0)
    with pytest.raises(ValueError, match="tyre parameter radius_m"):
        params.with_tyre(2, radius_m=-0.3)
    with pytest.raises(ValueError, match="road must start"):
        _scenario("x", 1.0, road=(uniform_road(0.5, DRY_XI, "dry"),))
