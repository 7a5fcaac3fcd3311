"""Scenarios drive the tyre where they say they do."""

import numpy as np
import pytest

from sim_ecu.plant import PlantState
from sim_ecu.scenarios import (
    CORE_SCENARIOS,
    SCENARIOS,
    RoadSegment,
    Scenario,
    default_sensors,
    get_scenario,
)
from tests.conftest import truth_of


def test_paper_scenario_stays_at_low_slip(paper_truth_1khz) -> None:
    t = paper_truth_1khz
    vr = t.slip_velocity_mps
    after_ramp = t.t_s > 0.5
    # Low slip everywhere (below 1 m/s), on each plateau clearly non-zero.
    assert np.max(np.abs(vr)) < 1.0
    for start, end in ((0.5, 3.0), (3.2, 6.0), (6.2, 9.0)):
        m = (t.t_s > start) & (t.t_s < end)
        assert np.min(vr[m]) > 0.05
    assert np.all(t.x[after_ramp, PlantState.WR] > 0.0)


def test_hard_braking_enters_the_sliding_regime_on_every_surface() -> None:
    t = truth_of("hard-braking", 1000.0)
    vr = t.slip_velocity_mps
    for start in (0.0, 2.5, 5.0):
        m = (t.t_s >= start) & (t.t_s < start + 2.5)
        # Several m/s of slip: well past the force peak, which lies below 1 m/s of slip.
        assert np.max(vr[m]) > 3.0
    assert np.min(t.x[:, PlantState.WW]) > -0.05  # the brake never reverses the wheel


@pytest.mark.parametrize("name", CORE_SCENARIOS)
def test_core_scenarios_are_listed_and_valid(name: str) -> None:
    sc = get_scenario(name)
    assert sc.road[0].start_s == 0.0 and sc.duration_s > 0.0


def test_unknown_scenario_names_the_known_ones() -> None:
    with pytest.raises(ValueError, match="paper"):
        get_scenario("moon")


def test_scenario_validation() -> None:
    with pytest.raises(ValueError, match="start at t = 0"):
        Scenario(
            "x", "", 1.0, 10.0, (RoadSegment(0.5, 1.0, "dry"),), ((0.0, 0.0),), default_sensors()
        )
    with pytest.raises(ValueError, match="xi"):
        Scenario(
            "x", "", 1.0, 10.0, (RoadSegment(0.0, -1.0, "dry"),), ((0.0, 0.0),), default_sensors()
        )
    assert set(CORE_SCENARIOS) <= set(SCENARIOS)
