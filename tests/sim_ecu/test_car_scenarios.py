"""The whole-car scenarios drive the car where they say they do."""

from __future__ import annotations

import numpy as np
import pytest

from sim_ecu.car import FRONT_CORNERS, LEFT_CORNERS, REAR_CORNERS, RIGHT_CORNERS
from sim_ecu.car_scenarios import (
    CAR_SCENARIOS,
    DRY_XI,
    SNOW_XI,
    WET_XI,
    get_car_scenario,
)
from sim_ecu.scenarios import SCENARIOS
from tests.conftest import car_truth_of

G_MPS2 = 9.81
"""Gravity of the default car, to state accelerations in g."""


def _window(t: np.ndarray, start_s: float, end_s: float) -> np.ndarray:
    return (t >= start_s) & (t < end_s)


def test_registry_names_and_no_clash_with_the_one_corner_scenarios() -> None:
    assert set(CAR_SCENARIOS) == {"car-normal", "car-split-mu", "car-hard-braking"}
    assert not set(CAR_SCENARIOS) & set(SCENARIOS)
    with pytest.raises(ValueError, match="car-normal"):
        get_car_scenario("car-moon")


def test_normal_driving_accelerates_and_brakes_at_005_to_02_g_on_dry_then_wet() -> None:
    t = car_truth_of("car-normal")
    a_g = t.a_mps2 / G_MPS2
    assert 15.0 <= t.v_mps[0] <= 20.0 and 20.0 <= t.t_s[-1] <= 30.0
    # Planned phases (held level after a 0.5 s torque ramp): the level reached is the
    # planned acceleration to within 0.02 g (slip, the grade's ramps and the speed's drift
    # are not in the plan).
    for (start, end), planned in (
        ((2.5, 4.5), 0.15),
        ((7.0, 9.5), -0.12),
        ((12.5, 15.0), 0.05),
        ((17.5, 20.0), -0.10),
    ):
        m = _window(t.t_s, start, end)
        assert np.all(np.abs(a_g[m] - planned) < 0.02), (start, planned)
    assert 0.05 <= np.max(a_g) <= 0.2 and -0.2 <= np.min(a_g) <= -0.05
    # Dry, then wet; the rear axle meets the wet road a wheelbase later.
    assert np.all(t.xi[t.t_s < 10.9] == DRY_XI) and np.all(t.xi[t.t_s > 11.3] == WET_XI)
    front_wet = t.t_s[np.argmax(t.xi[:, 0] == WET_XI)]
    rear_wet = t.t_s[np.argmax(t.xi[:, 2] == WET_XI)]
    lag = t.scenario.params.wheelbase_m / np.interp(front_wet, t.t_s, t.v_mps)
    # Planned at the scenario's planned speed, about 1% below the actual one (the plan leaves
    # out the torque ramps): 2 ms, and 1 ms of sampling.
    assert rear_wet - front_wet == pytest.approx(lag, abs=3e-3)
    # Grades of +2% and -1.5%.
    assert np.max(np.tan(t.grade_rad)) == pytest.approx(0.02, rel=1e-9)
    assert np.min(np.tan(t.grade_rad)) == pytest.approx(-0.015, rel=1e-9)
    # Normal driving stays at low slip: well below the force peak's (about 1 m/s at 0.3 g).
    assert np.max(np.abs(t.slip_velocity_mps)) < 1.5


def test_split_mu_the_snow_side_slips_more_braking_and_driving() -> None:
    t = car_truth_of("car-split-mu")
    left, right = list(LEFT_CORNERS), list(RIGHT_CORNERS)
    assert np.all(t.xi[:, left] == DRY_XI) and np.all(t.xi[:, right] == SNOW_XI)
    gentle = _window(t.t_s, 2.5, 4.5)
    harder = _window(t.t_s, 7.0, 9.0)
    driving = _window(t.t_s, 11.5, 13.5)
    a_g = t.a_mps2 / G_MPS2
    assert np.all(np.abs(a_g[gentle] + 0.06) < 0.01)
    assert np.all(np.abs(a_g[harder] + 0.13) < 0.01)
    assert np.all(np.abs(a_g[driving] - 0.03) < 0.01)
    vr = t.slip_velocity_mps
    for m in (gentle, harder):
        assert np.all(vr[m][:, right] > vr[m][:, left])
    # Harder braking takes the snow-side front tyre past 1 m/s of slip, the dry side stays
    # below 0.2 m/s; neither wheel locks.
    assert np.min(vr[harder, 1]) > 1.0 and np.max(vr[harder, 0]) < 0.2
    assert np.min(t.hub_speed_radps) > 40.0
    # Driving: only the front wheels are driven; the snow side slips more.
    assert np.all(vr[driving, 1] < vr[driving, 0]) and np.all(vr[driving, 0] < 0.0)


def test_hard_braking_enters_the_sliding_regime_of_the_front_tyres_on_every_surface() -> None:
    t = car_truth_of("car-hard-braking")
    front, rear = list(FRONT_CORNERS), list(REAR_CORNERS)
    for i, xi in enumerate((DRY_XI, WET_XI, SNOW_XI)):
        m = _window(t.t_s, 2.5 * i, 2.5 * (i + 1))
        assert np.all(t.xi[m & (t.t_s > 2.5 * i + 0.2)] == xi)
        # Several m/s of slip on the front wheels: far past the force peak, which lies
        # below 1 m/s; the rear, with 30% of the brake torque, slips less.
        assert np.max(t.slip_velocity_mps[m][:, front]) > 3.0
        assert np.max(t.slip_velocity_mps[m][:, rear]) < np.max(t.slip_velocity_mps[m][:, front])
    # Near lock, not locked: the brake is released before a front hub stops, and the brake
    # never turns a wheel backwards.
    assert 0.0 < np.min(t.hub_speed_radps) < 0.6 * np.max(t.hub_speed_radps)
    peaks = [np.min(t.a_mps2[_window(t.t_s, 2.5 * i, 2.5 * (i + 1))]) / G_MPS2 for i in range(3)]
    assert peaks[0] < -0.45 and peaks[0] < peaks[1] < peaks[2] < -0.15
