"""The joint extended Kalman filter: its model, a surface change, a slow rate, its inputs."""

import math

import numpy as np
import pytest

from estimator_svc.core import ekf
from estimator_svc.core.model import stribeck
from estimator_svc.core.params import paper_parameters
from estimator_svc.core.recovery.config import Z90
from sim_ecu.scenarios import (
    NoiseModel,
    RoadSegment,
    Scenario,
    default_sensors,
    get_scenario,
    run_plant,
)
from sim_ecu.sensors import measure


def _snow_then_wet() -> Scenario:
    """4 s at 25 m/s, 120 N m from 0.2 s: snow (xi 4), wet (xi 2.5) from 2 s."""
    return Scenario(
        "snow-wet",
        "",
        4.0,
        25.0,
        (RoadSegment(0.0, 4.0, "snow"), RoadSegment(2.0, 2.5, "wet")),
        ((0.0, 0.0), (0.2, 120.0)),
        default_sensors(NoiseModel.REALISTIC, seed=3),
    )


def _config(rate_hz: float) -> ekf.EkfConfig:
    return ekf.EkfConfig(period_s=1.0 / rate_hz, speed_sigma_mps=0.05, wheel_sigma_radps=0.02)


def test_the_model_step_follows_the_plant_and_tells_xi_apart() -> None:
    sc = _snow_then_wet()
    truth = run_plant(sc, 1000.0)
    p = paper_parameters()
    x = truth.x
    k0 = 1000  # 1 s in: the brake is applied, snow

    def drift(xi_factor: float) -> float:
        s = np.array([x[k0, 0], x[k0, 2], x[k0, 4], math.log(4.0 * xi_factor), 0.0, 12.5])
        for k in range(k0 + 1, k0 + 801):
            s = ekf.transition(s, 0.5 * (x[k - 1, 5] + x[k, 5]), 1e-3, p)
        return abs(p.wheel_radius_m * s[1] - p.wheel_radius_m * x[k0 + 800, 2])

    # Over 0.8 s the rigid model with its exact bristle step stays within 0.5 mm/s of the
    # plant's wheel (0.1 mm/s measured; the sensor's noise is 6 mm/s a sample), while a xi
    # 8% off moves it by millimetres: the model is what the filter's information rests on.
    right = drift(1.0)
    assert right < 5e-4
    assert drift(0.92) > 5.0 * right


def test_a_surface_change_at_constant_torque_is_followed_and_the_band_holds() -> None:
    sc = _snow_then_wet()
    truth = run_plant(sc, 1000.0)
    m = measure(truth, sc.sensors, 1000.0)
    out = ekf.run(_config(1000.0), paper_parameters(), m.v_mps, m.wr_radps, m.tb_nm)
    t = truth.t_s
    for t0, t1, xi in ((0.0, 2.0, 4.0), (2.0, 4.0, 2.5)):
        sel = (t >= t0) & (t < t1)
        valid = out["valid"][sel]
        inside = (out["xi_lo"][sel] <= xi) & (xi <= out["xi_hi"][sel])
        late = (t >= t1 - 1.0) & (t < t1)
        # Measured: valid on 86% and 91% of the plateaus, the band holding xi in 98% and
        # 93% of the valid samples, a median error under 1% in each plateau's last second;
        # 90% is the pooled coverage the band promises.
        assert valid.mean() >= 0.7
        assert inside[valid].mean() >= 0.9
        assert np.median(np.abs(out["xi"][late] - xi) / xi) < 0.02
    # The change is seen within 0.3 s (measured 0.26 s with the tyre unknown): 5% of wet
    # from then on.
    after = (t >= 2.3) & (t < 4.0)
    assert np.all(np.abs(out["xi"][after] - 2.5) / 2.5 < 0.05)


def test_at_100_hz_it_sub_steps_and_stays_honest() -> None:
    sc = _snow_then_wet()
    truth = run_plant(sc, 100.0)
    m = measure(truth, sc.sensors, 100.0)
    cfg = _config(100.0)
    assert cfg.substeps == 10
    out = ekf.run(cfg, paper_parameters(), m.v_mps, m.wr_radps, m.tb_nm)
    t = truth.t_s
    sel = t >= 2.0
    valid = out["valid"][sel]
    inside = (out["xi_lo"][sel] <= 2.5) & (out["xi_hi"][sel] >= 2.5)
    # Ten times fewer samples: a wider band, valid on 71% of the wet plateau with 98%
    # coverage; 85% leaves room for the noise's draw.
    assert valid.mean() >= 0.5
    assert inside[valid].mean() >= 0.85


def test_a_step_leaves_its_input_state_as_it_was() -> None:
    cfg, p = _config(1000.0), paper_parameters()
    state = ekf.initial_state(cfg, p, 25.0, 25.0 / 0.3, 0.0)
    state, _ = ekf.step(state, 25.0, 83.2, 50.0, cfg, p)
    before = [a.copy() for a in (state.bank.x, state.bank.p, state.llr, state.age)]
    ekf.step(state, 25.0, 83.1, 60.0, cfg, p)
    for a, b in zip(before, (state.bank.x, state.bank.p, state.llr, state.age), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "changes",
    [{"period_s": 0.0}, {"speed_sigma_mps": math.nan}, {"stribeck_range_mps": (15.0, 5.0)}],
)
def test_an_impossible_configuration_is_refused(changes: dict[str, object]) -> None:
    base: dict[str, object] = {"period_s": 1e-3, "speed_sigma_mps": 0.05, "wheel_sigma_radps": 0.02}
    with pytest.raises(ValueError):
        ekf.EkfConfig(**{**base, **changes})  # type: ignore[arg-type]


def test_a_sudden_loss_of_grip_under_a_hard_brake_is_followed_not_diverged_from() -> None:
    # Dry to snow at 2 s under 250 N m: the wheel starts to slide within a tenth of a second.
    # Unbounded, ln xi chased the force out to 1e26 and never came back; held inside
    # xi_range the filter is on snow (xi 4) within 0.1 s (measured: 3.98 at 2.1 s).
    sc = get_scenario("mu-jump")
    truth = run_plant(sc, 1000.0)
    m = measure(truth, sc.with_sensors(model=NoiseModel.REALISTIC).sensors, 1000.0)
    out = ekf.run(_config(1000.0), paper_parameters(), m.v_mps, m.wr_radps, m.tb_nm)
    t = truth.t_s
    assert np.all((out["xi"] >= 0.5) & (out["xi"] <= 20.0))
    snow = (t >= 2.3) & (t < 4.0)
    assert np.all(np.abs(out["xi"][snow] - 4.0) / 4.0 < 0.05)
    assert out["valid"][snow].mean() > 0.9


def test_a_batch_gives_each_trace_what_it_gets_alone() -> None:
    sc = _snow_then_wet()
    truth = run_plant(sc, 1000.0)
    cfg, p = _config(1000.0), paper_parameters()
    ms = [measure(truth, sc.with_sensors(seed=s).sensors, 1000.0) for s in (3, 4)]
    n = 600
    batch = ekf.run(
        cfg,
        p,
        np.stack([m.v_mps[:n] for m in ms]),
        np.stack([m.wr_radps[:n] for m in ms]),
        np.stack([m.tb_nm[:n] for m in ms]),
    )
    for i, m in enumerate(ms):
        alone = ekf.run(cfg, p, m.v_mps[:n], m.wr_radps[:n], m.tb_nm[:n])
        # The kernels loop over the traces with the same operations: bit for bit.
        np.testing.assert_array_equal(batch["xi"][i], alone["xi"])
        np.testing.assert_array_equal(batch["valid"][i], alone["valid"])


def test_a_held_sample_carries_no_information() -> None:
    cfg, p = _config(1000.0), paper_parameters()
    state = ekf.initial_state(cfg, p, 25.0, 25.0 / 0.3, 50.0)
    for _ in range(20):
        state, _ = ekf.step(state, 25.0, 25.0 / 0.3 - 0.05, 50.0, cfg, p)
    # Whatever value a held (not fresh) wheel sample has, the step ignores it: its variance
    # (1e12) against the filter's (1e-4 or less) leaves it a weight of 1e-16 or less, so
    # 10 rad/s of difference moves nothing by more than 1e-12 relative.
    a, _ = ekf.step(state, 25.0, 80.0, 50.0, cfg, p, fresh_w=False)
    b, _ = ekf.step(state, 25.0, 90.0, 50.0, cfg, p, fresh_w=False)
    np.testing.assert_allclose(a.bank.x, b.bank.x, rtol=1e-12, atol=1e-15)
    c, _ = ekf.step(state, 25.0, 90.0, 50.0, cfg, p)
    assert not np.allclose(a.bank.x, c.bank.x)


def test_the_odds_of_a_change_grow_where_the_data_cannot_tell_and_fall_where_they_can() -> None:
    cfg = _config(1000.0)
    life = int(round(cfg.challenger_s / cfg.period_s))
    prior = np.array([0.01])
    age = np.array([life])
    silent = ekf.change_odds(prior, np.array([0.0]), age, cfg)
    # No evidence either way: the prior plus the changes the hazard allows in a life.
    assert silent[0] == pytest.approx(0.01 + cfg.change_rate_per_s * cfg.challenger_s)
    confirmed = ekf.change_odds(prior, np.array([-5.0]), age, cfg)
    assert confirmed[0] == pytest.approx(silent[0] * math.exp(-5.0))


def test_a_change_the_data_at_a_low_torque_cannot_resolve_leaves_the_estimate_silent() -> None:
    # Random drive 43's failure, shortened: xi 1.56 -> 2.31 at the end of a ramp from 198 to
    # 64 N m. At that torque a 48% change of xi moves the slip by about 3 mm/s, which the
    # filter explains as much by its speed as by xi: every challenger's own band is +/-25% or
    # wider, and the old xi used to stay valid, 34% off and outside its band (980-1315 of
    # the 2500 samples after the change, noise seeds 1-4).
    sc = Scenario(
        "low-torque-change",
        "",
        5.0,
        15.0,
        (RoadSegment(0.0, 1.56, "a"), RoadSegment(2.5, 2.31, "b")),
        ((0.0, 0.0), (0.3, 198.0), (1.9, 198.0), (2.55, 64.0)),
        default_sensors(NoiseModel.REALISTIC, seed=2),
    )
    truth = run_plant(sc, 1000.0)
    m = measure(truth, sc.sensors, 1000.0)
    cfg = ekf.EkfConfig(period_s=1e-3, speed_sigma_mps=0.1, wheel_sigma_radps=0.02)
    out = ekf.run(cfg, paper_parameters(), m.v_mps, m.wr_radps, m.tb_nm)
    t = truth.t_s
    valid = out["valid"]
    outside = (out["xi_lo"] > truth.xi) | (out["xi_hi"] < truth.xi)
    # Measured: valid on 89-96% of the informative second before the change, and no valid
    # sample outside the band after it (seeds 1-4). 30 samples leave room for a slower
    # detection than measured; the old behaviour was a thousand.
    assert valid[(t >= 1.0) & (t < 2.5)].mean() >= 0.8
    assert np.count_nonzero(valid & outside & (t >= 2.5)) <= 30


def test_only_a_challenger_that_has_learnt_xi_can_confirm_the_filter() -> None:
    from estimator_svc.core import _ekf_kernel

    cfg = _config(1000.0)
    c = ekf._constants(cfg, paper_parameters())
    narrow = (0.5 * cfg.confirm_half_width / Z90) ** 2
    wide = (2.0 * cfg.confirm_half_width / Z90) ** 2
    assert _ekf_kernel.evidence(-3.0, narrow, c) == -3.0
    assert _ekf_kernel.evidence(-3.0, wide, c) == 0.0
    assert _ekf_kernel.evidence(2.0, wide, c) == 2.0


def test_the_kernels_stribeck_curve_is_the_models() -> None:
    from estimator_svc.core import _ekf_kernel

    p = paper_parameters()
    c = ekf._model_constants(p)
    # The kernel's copy of the curve (Numba cannot call model.stribeck) against the model's,
    # over slips from rolling to locked and Stribeck velocities across the prior's range: the
    # same formula, so equal to rounding (1e-15 relative).
    for vr in (0.0, 1e-4, 0.05, -0.3, 2.0, 25.0):
        for vs in (5.0, 12.5, 15.0):
            assert _ekf_kernel.stribeck(vr, vs, c) == pytest.approx(stribeck(vr, p, vs), rel=1e-15)
