"""Cramer-Rao bounds on a short two-plateau scenario."""

import numpy as np
import pytest

from estimator_svc.analysis.crlb import causal_bounds, causal_sensitivities, plateau_bounds
from sim_ecu.scenarios import NoiseModel, RoadSegment, Scenario, default_sensors, run_plant


def _short() -> Scenario:
    """1.2 s: snow, then dry from 0.6 s, braking at 150 N m from 0.2 s."""
    return Scenario(
        "short",
        "",
        1.2,
        25.0,
        (RoadSegment(0.0, 4.0, "snow"), RoadSegment(0.6, 1.0, "dry")),
        ((0.0, 0.0), (0.2, 150.0)),
        default_sensors(),
    )


def test_bounds_are_ordered_and_scale_with_noise() -> None:
    sc = _short()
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


def test_the_causal_bound_lies_between_the_per_plateau_ones() -> None:
    sc = _short()
    spec = sc.with_sensors(model=NoiseModel.REALISTIC).sensors
    per = plateau_bounds(sc, run_plant(sc, 1000.0), spec, 1000.0)
    sens = causal_sensitivities(sc)
    causal = causal_bounds(sens, spec, 1000.0)
    known_before = causal_bounds(sens, spec, 1000.0, earlier_known=True)
    for p, c, k in zip(per, causal, known_before, strict=True):
        # All the data since the start, the initial speed and bristle state unknown: less
        # than forgetting them at the plateau's start, more than knowing its state there.
        # 1%: on the first plateau the two unknown-state bounds coincide but for how the
        # speed is perturbed (the speed alone for the per-plateau bound, the rolling car
        # with its wheels for the causal one); they differ by 0.07% here.
        assert p.known_state <= c <= p.unknown_speed * 1.01
        # Knowing the earlier plateaus' xi can only help.
        assert k <= c * (1.0 + 1e-9)
    # On the first plateau nothing earlier exists: both causal bounds are the same.
    assert known_before[0] == causal[0]


def test_a_tyre_unknown_within_its_spread_costs_information_and_a_known_one_none() -> None:
    sc = _short()
    spec = sc.with_sensors(model=NoiseModel.REALISTIC).sensors
    sens = causal_sensitivities(sc, tyre=True)
    causal = causal_bounds(sens, spec, 1000.0)
    spread = causal_bounds(sens, spec, 1000.0, tyre_prior_sd=(0.029, 2.9))
    pinned = causal_bounds(sens, spec, 1000.0, tyre_prior_sd=(1e-9, 1e-9))
    for c, u, k in zip(causal, spread, pinned, strict=True):
        # More unknowns can only lose information; the prior keeps the loss finite.
        assert c * (1.0 - 1e-9) <= u < np.inf
        # A prior a billion times tighter than the data's own information on the tyre is
        # knowing it: the same bound to well within the finite differences' 1e-6.
        assert abs(k - c) <= 1e-6 * c
    # Snow's friction is strongly excited at 150 N m: the Stribeck velocity, which moves
    # xi's effect on the force by a few percent, matters most where slip is lowest (dry).
    assert spread[1] > causal[1] * (1.0 + 1e-3)


def test_a_tyre_prior_needs_the_tyre_sensitivities() -> None:
    sc = _short()
    spec = sc.with_sensors(model=NoiseModel.REALISTIC).sensors
    sens = causal_sensitivities(sc)
    with pytest.raises(ValueError, match="tyre=True"):
        causal_bounds(sens, spec, 1000.0, tyre_prior_sd=(0.03, 3.0))
