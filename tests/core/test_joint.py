"""The joint filter beside the observer: how the two estimates become one, and its config."""

from pathlib import Path

import numpy as np
import pytest

from estimator_svc.core import ekf
from estimator_svc.core import estimator as est_mod
from estimator_svc.core import recovery as rec
from estimator_svc.core.design import declared_noise
from estimator_svc.core.estimator import EstimatorKind
from estimator_svc.core.model import ModelKind
from estimator_svc.runtime import config as config_mod
from estimator_svc.runtime.service import build_estimator


def _observer(xi: float, lo: float, hi: float, valid: bool) -> rec.Estimate:
    return rec.Estimate(xi, lo, hi, 0.5 / xi, 1e-4, True, valid, (hi - lo) / (2 * 1.645 * xi))


def _joint(xi: float, lo: float, hi: float, valid: bool) -> ekf.EkfOutput:
    one = np.array
    return ekf.EkfOutput(
        one([xi]), one([lo]), one([hi]), one([0.05]), one([valid]), one([0.05]), one([0.5 / xi])
    )


def test_the_observer_s_valid_band_is_published_first() -> None:
    out = est_mod.fuse(_observer(2.0, 1.9, 2.1, True), _joint(2.05, 1.8, 2.3, True), True)
    assert (out.xi, out.xi_lo, out.xi_hi, out.valid) == (2.0, 1.9, 2.1, True)
    out = est_mod.fuse(_observer(2.0, 1.5, 2.5, True), _joint(2.05, 1.9, 2.2, True), True)
    assert (out.xi, out.xi_lo, out.xi_hi, out.valid) == (2.0, 1.5, 2.5, True)


def test_a_valid_band_stands_alone_where_the_other_is_not_valid() -> None:
    out = est_mod.fuse(_observer(2.0, 0.5, 8.0, False), _joint(2.05, 1.9, 2.2, True), True)
    assert (out.xi, out.valid) == (2.05, True)
    out = est_mod.fuse(_observer(2.0, 1.9, 2.1, True), _joint(2.05, 1.0, 4.0, False), True)
    assert (out.xi, out.valid) == (2.0, True)


def test_bands_that_exclude_each_other_are_not_valid() -> None:
    # One of the two fails to hold xi, and nothing says which.
    out = est_mod.fuse(_observer(2.0, 1.9, 2.1, True), _joint(2.5, 2.3, 2.7, True), True)
    assert out.valid is False
    out = est_mod.fuse(_observer(2.0, 1.9, 2.1, True), _joint(3.0, 2.3, 4.0, False), True)
    assert out.valid is False


def test_a_batch_is_fused_trace_by_trace() -> None:
    o = rec.Estimate(
        np.array([2.0, 2.0]),
        np.array([1.9, 1.9]),
        np.array([2.1, 2.1]),
        np.array([0.25, 0.25]),
        np.zeros(2),
        np.ones(2, bool),
        np.ones(2, bool),
        np.array([0.03, 0.03]),
    )
    e = ekf.EkfOutput(
        *(np.array(v) for v in ([2.0, 2.6], [1.95, 2.4], [2.05, 2.8], [0.01] * 2)),
        np.ones(2, bool),
        np.zeros(2),
        np.array([0.25, 0.2]),
    )
    out = est_mod.fuse(o, e, False)
    np.testing.assert_array_equal(out.valid, [True, False])
    np.testing.assert_array_equal(out.xi_lo, [1.9, 1.9])


def test_the_joint_filter_takes_the_configured_noise_width_and_tyre() -> None:
    cfg = config_mod.load(
        overrides={
            "estimator": {
                "xi_filter": "joint",
                "valid_half_width": 0.2,
                "stribeck_range_mps": [6.0, 9.0],
            }
        }
    )
    joint = build_estimator(cfg).config.joint
    assert joint is not None
    assert joint.valid_half_width == pytest.approx(0.2)
    assert joint.stribeck_range_mps == (6.0, 9.0)
    assert joint.speed_sigma_mps == cfg.estimator.speed_sigma_mps
    # By default one corner has it and a car (whose corner model it lacks) has not.
    assert build_estimator(config_mod.load()).config.joint is not None
    car = config_mod.load(Path(__file__).parents[2] / "config" / "car.toml")
    assert car.estimator.xi_filter == "observer"
    assert build_estimator(car).config.joint is None


def test_the_joint_filter_is_refused_for_a_car_and_its_corner_model() -> None:
    with pytest.raises(config_mod.ConfigError, match="estimator.xi_filter"):
        config_mod.load(overrides={"estimator": {"xi_filter": "joint", "corners": ["FL", "FR"]}})
    corner = est_mod.default_config(
        EstimatorKind.IMPLICIT_STA, 1000.0, declared_noise(0.05, 0.02), ModelKind.CORNER
    )
    with pytest.raises(ValueError, match="quarter car"):
        est_mod.with_joint(corner)


def test_the_service_estimator_with_the_joint_filter_publishes_an_honest_band() -> None:
    from estimator_svc.analysis.offline import build, run_estimator
    from estimator_svc.core.params import paper_parameters
    from sim_ecu.scenarios import run_plant
    from sim_ecu.sensors import measure

    from .test_ekf import _snow_then_wet

    sc = _snow_then_wet()
    truth = run_plant(sc, 1000.0)
    m = measure(truth, sc.sensors, 1000.0)
    est = build(
        EstimatorKind.IMPLICIT_STA,
        1000.0,
        declared_noise(0.05, 0.02),
        paper_parameters(),
        joint=True,
    )
    run = run_estimator(est, m.t_s, m.v_mps, m.wr_radps, m.tb_nm, m.fresh_wr)
    t = truth.t_s
    for t0, t1, xi in ((0.0, 2.0, 4.0), (2.0, 4.0, 2.5)):
        sel = (t >= t0) & (t < t1)
        valid = run.valid[sel]
        inside = (run.xi_lo[sel] <= xi) & (xi <= run.xi_hi[sel])
        # Measured: valid on 92% and 94% of the two plateaus (the observer alone: 84% and
        # 91%), the band holding xi in 98% and 93% of the valid samples; 0.7 leaves room
        # for the noise's draw, and 90% is the pooled coverage the band promises.
        assert valid.mean() >= 0.7
        assert inside[valid].mean() >= 0.9
