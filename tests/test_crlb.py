"""Cramer-Rao bounds on a short two-plateau scenario."""

import numpy as np

from estimator_svc.analysis.crlb import plateau_bounds
from sim_ecu.scenarios import NoiseModel, RoadSegment, Scenario, default_sensors, run_plant


def test_bounds_are_ordered_and_scale_with_noise() -> None:
    sc = Scenario(
        "short",
        "",
        1.2,
        25.0,
        (RoadSegment(0.0, 4.0, "snow"), RoadSegment(0.6, 1.0, "dry")),
        ((0.0, 0.0), (0.2, 150.0)),
        default_sensors(),
    )
    truth = run_plant(sc, 1000.0)
    real = plateau_bounds(sc, truth, sc.with_sensors(model=NoiseModel.REALISTIC).sensors, 1000.0)
    paper = plateau_bounds(
        sc, truth, sc.with_sensors(model=NoiseModel.PAPER, level=0.05).sensors, 1000.0
    )
    slow = plateau_bounds(sc, truth, sc.with_sensors(model=NoiseModel.REALISTIC).sensors, 100.0)
    for r, p, s in zip(real, paper, slow, strict=True):
        assert np.isfinite(r.known_state) and r.known_state > 0.0
        # A nuisance parameter can only lose information.
        assert r.unknown_speed >= r.known_state * (1.0 - 1e-9)
        # The paper's 5% noise is about ten times the sensor noise on v and 100 on wr.
        assert p.known_state > 5.0 * r.known_state
        # Ten times fewer samples of white noise: sqrt(10) = 3.16 times the bound (the
        # sensitivities are smooth, so decimation loses only the sample count).
        assert 2.9 <= s.known_state / r.known_state <= 3.4
    # Dry at low slip is much harder to identify than snow.
    assert real[1].known_state > 10.0 * real[0].known_state
