"""Sampling, holding, noise and quantisation of the sensor signals."""

import dataclasses

import numpy as np
import pytest

from sim_ecu.scenarios import NoiseModel, get_scenario
from sim_ecu.sensors import measure
from tests.conftest import truth_of


def test_no_noise_is_exact(paper_truth_1khz) -> None:
    m = measure(paper_truth_1khz, get_scenario("paper").sensors, 1000.0)
    np.testing.assert_array_equal(m.v_mps, paper_truth_1khz.x[:, 0])
    assert m.fresh_v.all() and m.fresh_wr.all()


def test_realistic_noise_statistics_and_quantisation(paper_truth_1khz) -> None:
    spec = get_scenario("paper").with_sensors(model=NoiseModel.REALISTIC).sensors
    m = measure(paper_truth_1khz, spec, 1000.0)
    dv = m.v_mps - paper_truth_1khz.x[:, 0]
    dw = m.wr_radps - paper_truth_1khz.x[:, 2]
    # 9001 samples: the sample standard deviation is within 3% of sigma with overwhelming
    # probability (its relative standard error is 1/sqrt(2N) = 0.75%).
    assert np.std(dv) == pytest.approx(0.1, rel=0.03)
    assert np.std(dw) == pytest.approx(0.02, rel=0.03)
    # Values are on the DBC's grid.
    np.testing.assert_allclose(
        np.round(m.wr_radps / spec.wheel_lsb_radps) * spec.wheel_lsb_radps, m.wr_radps, atol=1e-12
    )


def test_paper_noise_is_bounded_multiplicative(paper_truth_1khz) -> None:
    spec = get_scenario("paper").with_sensors(model=NoiseModel.PAPER, level=0.05).sensors
    m = measure(paper_truth_1khz, spec, 1000.0)
    ratio = m.v_mps / paper_truth_1khz.x[:, 0] - 1.0
    assert np.max(np.abs(ratio)) <= 0.05 + 1e-12 and np.std(ratio) == pytest.approx(
        0.05 / np.sqrt(3), rel=0.05
    )


def test_slower_signals_are_held_between_their_samples(paper_truth_1khz) -> None:
    spec = dataclasses.replace(get_scenario("paper").sensors, speed_rate_hz=100.0)
    m = measure(paper_truth_1khz, spec, 1000.0)
    assert m.fresh_v.sum() == pytest.approx(m.t_s.size / 10, abs=1)
    assert np.all(m.v_mps[1:10] == m.v_mps[0])
    with pytest.raises(ValueError, match="divide"):
        measure(paper_truth_1khz, dataclasses.replace(spec, speed_rate_hz=300.0), 1000.0)


def test_noise_is_deterministic_for_a_seed() -> None:
    truth = truth_of("ice", 1000.0)
    spec = get_scenario("ice").with_sensors(model=NoiseModel.REALISTIC).sensors
    a, b = measure(truth, spec, 1000.0), measure(truth, spec, 1000.0)
    np.testing.assert_array_equal(a.v_mps, b.v_mps)
    c = measure(truth, dataclasses.replace(spec, seed=2), 1000.0)
    assert not np.array_equal(a.v_mps, c.v_mps)
