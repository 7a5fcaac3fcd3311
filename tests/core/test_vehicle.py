"""The car around the corners: load transfer, torques, and the map onto one design."""

from __future__ import annotations

import numpy as np
import pytest

from estimator_svc.core.params import GRAVITY_MPS2, paper_parameters
from estimator_svc.core.vehicle import (
    FRONT,
    CornerMap,
    CornerParams,
    VehicleParams,
    drive_torque_from_forces_nm,
    net_torques_nm,
    normal_loads_n,
    used_friction,
)


def _car(radii: tuple[float, float, float, float] = (0.32, 0.32, 0.31, 0.31)) -> VehicleParams:
    shares = (0.3, 0.3, 0.2, 0.2)
    return VehicleParams(
        mass_kg=1700.0,
        wheelbase_m=2.85,
        cg_height_m=0.55,
        corners=tuple(CornerParams(r, s, 1.0) for r, s in zip(radii, shares, strict=True)),  # type: ignore[arg-type]
        driven=(True, True, False, False),
        rolling_resistance=0.01,
        air_drag_kg_per_m=0.35,
    )


def test_load_moves_to_the_rear_accelerating_and_to_the_front_braking() -> None:
    vp = _car()
    static = normal_loads_n(vp, 0.0)
    accel = normal_loads_n(vp, 2.0)
    brake = normal_loads_n(vp, -5.0)
    # The total is the weight whatever the acceleration (a pitch moves load, adds none).
    for loads in (static, accel, brake):
        assert loads.sum() == pytest.approx(vp.mass_kg * GRAVITY_MPS2, rel=1e-12)
    assert np.all(accel[FRONT] < static[FRONT]) and np.all(accel[~FRONT] > static[~FRONT])
    assert np.all(brake[FRONT] > static[FRONT]) and np.all(brake[~FRONT] < static[~FRONT])
    # M f h / L over the axle, half per wheel: 1700 x 2 x 0.55 / 2.85 / 2 = 328 N.
    assert static[0] - accel[0] == pytest.approx(1700 * 2 * 0.55 / 2.85 / 2, rel=1e-12)


def test_a_wheel_off_the_ground_keeps_a_floor_of_load() -> None:
    vp = _car()
    loads = normal_loads_n(vp, 30.0)  # far beyond a car's traction: the front would lift
    assert np.all(loads[FRONT] == pytest.approx(0.05 * vp.static_load_n[FRONT]))


def test_the_drive_torque_goes_to_the_driven_corners_only() -> None:
    vp = _car()
    net = net_torques_nm(vp, np.array([100.0, 100.0, 50.0, 50.0]), 400.0)
    np.testing.assert_allclose(net, [-100.0, -100.0, 50.0, 50.0])


def test_the_force_balance_gives_the_drive_torque_a_steady_cruise_needs() -> None:
    vp = _car()
    # No acceleration, no brake: the drive torque balances air drag and rolling resistance.
    v = 25.0
    expected = (0.35 * v * v + 0.01 * 1700 * GRAVITY_MPS2) * 0.32
    got = drive_torque_from_forces_nm(vp, 0.0, v, np.zeros(4))
    assert got == pytest.approx(expected, rel=1e-12)


def test_a_corner_maps_exactly_onto_the_nominal_wheel() -> None:
    # Corner i: J dw_i = r_i F_z,i mu - T_i. The nominal wheel: J dw' = r0 F_z0 mu - T'. With
    # w' = w_i r_i / r0 and the car's acceleration equal to the wheel's (a = r_i dw_i), the
    # mapped torque gives dw' = (r_i / r0) dw_i for any friction level mu.
    vp = _car()
    model = paper_parameters()
    cmap = CornerMap.of(vp, model)
    rng = np.random.default_rng(3)
    j = model.wheel_inertia_kgm2
    r, r0, fz0 = vp.radius_m, model.wheel_radius_m, model.normal_load_n
    for _ in range(100):
        mu = rng.uniform(-0.8, 0.8, 4)
        torque = rng.uniform(-1500.0, 1500.0, 4)
        load = rng.uniform(2000.0, 7000.0, 4)
        dw = (r * load * mu - torque) / j
        for i in range(4):
            a = r[i] * dw[i]
            mapped = cmap.torque(torque, load, a)[i]
            dw_nominal = (r0 * fz0 * mu[i] - mapped) / j
            assert dw_nominal == pytest.approx(r[i] / r0 * dw[i], rel=1e-9, abs=1e-9)
    np.testing.assert_allclose(cmap.wheel(np.full(4, 50.0)) * r0, 50.0 * r, rtol=1e-15)


def test_used_friction_is_the_force_over_the_load() -> None:
    vp = _car()
    load = normal_loads_n(vp, -3.0)
    j = 1.1
    mu = np.array([0.3, 0.25, 0.2, 0.1])
    # Wheels decelerating with the car at 3 m/s^2: T = r F_z mu - J dw = r F_z mu + J 3 / r.
    torque = vp.radius_m * load * mu + j * 3.0 / vp.radius_m
    np.testing.assert_allclose(used_friction(vp, torque, load, -3.0, j), mu, rtol=1e-12)


def test_load_shares_must_add_up() -> None:
    with pytest.raises(ValueError, match="add up to 1"):
        VehicleParams(
            mass_kg=1700.0,
            wheelbase_m=2.85,
            cg_height_m=0.55,
            corners=(CornerParams(0.3, 0.3, 1.0),) * 4,
            driven=(True, True, False, False),
            rolling_resistance=0.01,
            air_drag_kg_per_m=0.35,
        )
