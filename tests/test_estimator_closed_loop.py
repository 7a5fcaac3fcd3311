"""The estimator against the independent plant: convergence, determinism, robustness."""

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from estimator_svc.analysis.offline import build
from estimator_svc.apps.simulate import estimate, metrics_of, sensor_noise, sensor_spec
from estimator_svc.core import estimator as est_mod
from estimator_svc.core import observer as obs
from estimator_svc.core.design import default_noise_spec
from estimator_svc.core.estimator import EstimatorKind
from estimator_svc.core.params import paper_parameters
from sim_ecu.scenarios import (
    NoiseModel,
    RoadSegment,
    Scenario,
    default_sensors,
    get_scenario,
    run_plant,
)
from sim_ecu.sensors import measure
from tests.conftest import truth_of


def test_paper_scenario_converges_within_the_targets(paper_truth_1khz) -> None:
    sc = get_scenario("paper")
    _, run = estimate(sc, paper_truth_1khz, sc.sensors, EstimatorKind.IMPLICIT_STA, 1000.0)
    m = metrics_of(sc, paper_truth_1khz, run)
    # The project's targets for this case (noise free, 1 kHz): median error <= 2% on every
    # plateau while observable, settling <= 0.3 s after each switch, observable >= 90%.
    # Measured: medians 0.2-0.4%, settling 0.05 and 0.21 s; the run is deterministic.
    for p in m.plateaus:
        assert p.median_err is not None and p.median_err <= 0.02
    for p in m.plateaus[1:]:
        assert p.settling_s is not None and p.settling_s <= 0.3
    assert m.observable_fraction >= 0.9
    assert m.non_finite == 0


def test_hard_braking_converges_on_every_surface() -> None:
    sc = get_scenario("hard-braking")
    truth = truth_of("hard-braking", 1000.0)
    _, run = estimate(sc, truth, sc.sensors, EstimatorKind.IMPLICIT_STA, 1000.0)
    m = metrics_of(sc, truth, run)
    # Target: converges within 0.5 s of the slip becoming observable on every surface
    # (measured 0.06-0.13 s), with median errors of a few tenths of a percent.
    for p in m.plateaus:
        assert p.settling_s is not None and p.settling_s <= 0.5
        assert p.median_err is not None and p.median_err <= 0.02
    assert m.coverage is not None and m.coverage >= 0.85


@pytest.mark.parametrize("rate_hz", [1000.0, 100.0])
def test_band_holds_the_truth_after_a_release_under_5pct_noise(rate_hz: float) -> None:
    """Hard braking under the paper's 5% noise publishes little, and what it publishes is
    inside its band: right after each release the lag of the 0.1 s smoothing and the
    regressor's noise bias xi by 6-15%, which the band must carry."""
    sc = get_scenario("hard-braking")
    truth = truth_of("hard-braking", rate_hz)
    inside = []
    for seed in range(5):
        spec = sc.with_sensors(model=NoiseModel.PAPER, level=0.05, seed=seed).sensors
        _, run = estimate(sc, truth, spec, EstimatorKind.IMPLICIT_STA, rate_hz)
        v = run.valid
        inside.append((run.xi_lo[v] <= truth.xi[v]) & (truth.xi[v] <= run.xi_hi[v]))
    pooled = np.concatenate(inside)
    # The calibration target (a 90% band holding >= 85% of the valid samples),
    # pooled over five seeds: measured 100% of 83 samples at 1 kHz and 94% of 31 at
    # 100 Hz (the misses sit at the band's edge); without the two band terms 52% of 447
    # and 47% of 101. The run is deterministic, so the margin at 100 Hz (two samples)
    # does not make the test flaky. Publishing nothing would pass vacuously: some samples
    # must be.
    assert pooled.size >= 10
    assert pooled.mean() >= 0.85


@pytest.mark.parametrize("noise", [NoiseModel.REALISTIC, NoiseModel.NONE])
def test_batch_equals_scalar(paper_truth_1khz, noise: NoiseModel) -> None:
    """The same step run on arrays of N identical traces gives the scalar results.

    Noise-free data also run the measured-noise paths (the slow error's factor below 1 and
    the extra gain of `_measured_noise_gain`, from the first 5 m/s start offset on)."""
    sc = get_scenario("paper")
    spec = sc.with_sensors(model=noise).sensors
    meas = measure(paper_truth_1khz, spec, 1000.0)
    est = build(EstimatorKind.IMPLICIT_STA, 1000.0, sensor_noise(sc, spec), paper_parameters())
    n_steps = 1500
    first = obs.Measurement(
        float(meas.v_mps[0]), float(meas.wr_radps[0]), float(meas.tb_nm[0]), True
    )
    s_one = est_mod.initial_state(est, first)
    batch = 3
    first_b = obs.Measurement(
        np.full(batch, first.v_mps),
        np.full(batch, first.wr_radps),
        np.full(batch, first.tb_nm),
        np.ones(batch, dtype=bool),
    )
    s_b = est_mod.initial_state(est, first_b)
    for k in range(1, n_steps):
        m = obs.Measurement(
            float(meas.v_mps[k]), float(meas.wr_radps[k]), float(meas.tb_nm[k]), True
        )
        mb = obs.Measurement(
            np.full(batch, m.v_mps),
            np.full(batch, m.wr_radps),
            np.full(batch, m.tb_nm),
            np.ones(batch, dtype=bool),
        )
        s_one, o1 = est_mod.step(s_one, m, est)
        s_b, ob = est_mod.step(s_b, mb, est)
    # numpy's vectorised arithmetic and Python floats round alike to within a few ulps per
    # step; after 1500 steps the states agree to 1e-9 relative.
    np.testing.assert_allclose(ob.x, np.broadcast_to(o1.x, ob.x.shape), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ob.estimate.xi, o1.estimate.xi, rtol=1e-9)
    assert np.all(ob.estimate.valid == o1.estimate.valid)


def test_same_seed_same_bits() -> None:
    sc = get_scenario("ice")
    truth = truth_of("ice", 1000.0)
    spec = sc.with_sensors(model=NoiseModel.REALISTIC).sensors
    _, a = estimate(sc, truth, spec, EstimatorKind.IMPLICIT_STA, 1000.0)
    _, b = estimate(sc, truth, spec, EstimatorKind.IMPLICIT_STA, 1000.0)
    for field in ("x_hat", "xi", "xi_lo", "xi_hi", "nu"):
        assert np.array_equal(getattr(a, field), getattr(b, field), equal_nan=True), field


def test_slower_wheel_speed_is_held_not_tracked(paper_truth_1khz) -> None:
    """Wheel speed at 200 Hz into a 1 kHz observer: the injection is held between samples."""
    sc = get_scenario("paper")
    spec = dataclasses.replace(sc.sensors, wheel_rate_hz=200.0)
    _, run = estimate(sc, paper_truth_1khz, spec, EstimatorKind.IMPLICIT_STA, 1000.0)
    m = metrics_of(sc, paper_truth_1khz, run)
    # Holding the sliding output for five steps must not bias the estimate: medians stay
    # within the 1 kHz target of 2% (measured about 0.5%).
    for p in m.plateaus:
        assert p.median_err is not None and p.median_err <= 0.02


@pytest.mark.parametrize("kind", [EstimatorKind.EXPLICIT_STA, EstimatorKind.SMO_LPF])
def test_baselines_run_and_stay_finite(paper_truth_1khz, kind: EstimatorKind) -> None:
    sc = get_scenario("paper")
    _, run = estimate(sc, paper_truth_1khz, sc.sensors, kind, 1000.0)
    assert np.all(np.isfinite(run.x_hat)) and np.all(np.isfinite(run.xi[1:]))


@st.composite
def random_scenarios(draw):  # type: ignore[no-untyped-def]
    n_seg = draw(st.integers(1, 3))
    xis = [draw(st.floats(0.8, 10.0)) for _ in range(n_seg)]
    starts = sorted({0.0} | {round(draw(st.floats(0.1, 1.4)), 3) for _ in range(n_seg - 1)})
    # Coinciding start times collapse in the set: fewer starts than xis, by design.
    road = tuple(RoadSegment(s, xi, f"xi={xi:.2f}") for s, xi in zip(starts, xis, strict=False))
    times = sorted(round(draw(st.floats(0.0, 1.5)), 3) for _ in range(4))
    torques = [draw(st.floats(0.0, 1500.0)) for _ in range(4)]
    model = draw(st.sampled_from(list(NoiseModel)))
    sensors = dataclasses.replace(
        default_sensors(model, draw(st.integers(0, 2**31 - 1))),
        level=0.05 if model is NoiseModel.PAPER else 0.0,
    )
    return Scenario(
        "random",
        "hypothesis",
        1.5,
        draw(st.floats(8.0, 40.0)),
        road,
        tuple(zip(times, torques, strict=True)),
        sensors,
    ), draw(st.sampled_from([1000.0, 500.0, 200.0, 100.0]))


@settings(
    max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
@given(random_scenarios())
def test_no_nan_or_inf_on_random_scenarios(case) -> None:
    sc, rate = case
    truth = run_plant(sc, rate, internal_step_s=2e-4)
    _, run = estimate(sc, truth, sc.sensors, EstimatorKind.IMPLICIT_STA, rate)
    assert np.all(np.isfinite(run.x_hat))
    assert np.all(np.isfinite(run.xi[1:])) and np.all(np.isfinite(run.xi_lo[1:]))
    assert np.all(np.isfinite(run.xi_hi[1:])) and np.all(np.isfinite(run.mu[1:]))
    # Whatever is published as valid has a positive estimate inside its own band.
    v = run.valid
    assert np.all(run.xi[v] > 0.0) and np.all(
        (run.xi_lo[v] <= run.xi[v]) & (run.xi[v] <= run.xi_hi[v])
    )


def _slow_noise_factors(
    sigma_mps: float, every: int, steps: int = 3000, seed: int = 3
) -> np.ndarray:
    """`slow_noise_factor` per period on a braking car whose vehicle speed carries white
    noise of sigma_mps, sampled every `every` periods and held in between (1 kHz)."""
    est = build(EstimatorKind.IMPLICIT_STA, 1000.0, default_noise_spec(), paper_parameters())
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, sigma_mps, steps)
    ms = []
    for k in range(steps):
        kv = k - k % every
        v = 28.0 - 0.9 * kv * 1e-3 + noise[kv]
        w = (28.0 - 0.9 * k * 1e-3 - 0.3) / 0.3
        ms.append(obs.Measurement(v, w, 150.0, True))
    st = est_mod.initial_state(est, ms[0])
    out = []
    for m in ms[1:]:
        st, _ = est_mod.step(st, m, est)
        out.append(est_mod.slow_noise_factor(st, est))
    return np.array(out)


def test_measured_noise_shrinks_the_slow_error_only_well_below_the_declared() -> None:
    declared = default_noise_spec().speed_sigma_mps
    # Noise-free speed: after the minimum sample count the factor sits at its floor (the
    # drift of 0.9 m/s^2 over 1 ms is 1e-5 of the declared variance).
    exact = _slow_noise_factors(0.0, 1)
    n_min = est_mod.OTHER_NOISE_MIN_SAMPLES
    assert np.all(exact[: n_min - 1] == 1.0)
    assert np.all(exact[n_min + 5 :] == est_mod.SLOW_SCALE_FLOOR)
    # The declared noise itself: the margin keeps the declared slow error. The running
    # estimate over ~1000 samples has a relative spread of a few percent, so it never comes
    # near the 1/4 at which the factor would drop; without the margin it would sit below 1
    # about half the time.
    assert np.all(_slow_noise_factors(declared, 1) == 1.0)
    # The same noise held for ten periods between samples: held values are not samples
    # (counting their zero differences would read the noise as ten times smaller).
    assert np.all(_slow_noise_factors(declared, 10) == 1.0)
    # A quarter of the declared deviation (1/16 of its variance): shrunk by 4 x 1/16.
    quarter = _slow_noise_factors(0.25 * declared, 1)
    assert abs(float(np.median(quarter[1000:])) - 0.25) < 0.05


def test_noise_free_dry_road_is_published_once_the_noise_is_measured(paper_truth_1khz) -> None:
    # On noise-free data the declared slow speed error (0.0076 m/s at 1 kHz) alone made
    # the dry plateau's relative std exceed the 10% validity limit: it was never published.
    # With the measured noise the slow error shrinks to its floor; the plateau's median
    # error is ~0.1%, so most of it is published and the band still holds the truth.
    sc = get_scenario("paper")
    _, run = estimate(sc, paper_truth_1khz, sc.sensors, EstimatorKind.IMPLICIT_STA, 1000.0)
    dry = metrics_of(sc, paper_truth_1khz, run).plateaus[2]
    assert dry.label == "dry" and dry.valid_fraction > 0.8
    assert dry.coverage is not None and dry.coverage >= 0.9


def test_a_step_whose_scatter_test_leads_by_a_block_is_detected(paper_truth_1khz) -> None:
    # Paper at 100 Hz with realistic noise, seed 4: at the snow -> wet switch the ratio's gap
    # passed the scatter test one block before it passed the 10%-of-xi test. Requiring both
    # on one block missed the step; the CUSUM restarted the filter 0.9 s later, and in
    # between the wet plateau was published around the snow level (band coverage 1.35% of
    # its valid samples). Coverage must now meet the 85% calibration target there.
    sc = get_scenario("paper")
    truth = paper_truth_1khz.decimate(10)
    spec = sensor_spec(sc, NoiseModel.REALISTIC, 0.0, 4)
    _, run = estimate(sc, truth, spec, EstimatorKind.IMPLICIT_STA, 100.0)
    wet = metrics_of(sc, truth, run).plateaus[1]
    assert wet.label == "wet" and wet.delay_s is not None and wet.delay_s <= 0.1
    # Publishing nothing on the plateau would pass a coverage check vacuously: some samples
    # must be. Measured: 7 of its 300 published, all inside their band (with the step missed,
    # 74 or more at 1.35%); the run is deterministic. The floor of 5 leaves room below the 7,
    # and on so few samples 85% still allows one miss at most.
    assert wet.valid_samples >= 5, wet.valid_samples
    assert wet.coverage is not None and wet.coverage >= 0.85


def test_clean_data_converge_at_the_gain_of_the_measured_noise(paper_truth_1khz) -> None:
    # Paper at 100 Hz, noise-free: after the 5 m/s start offset is re-acquired, the fixed
    # design gain (tuned for the declared 0.1 m/s) would leave the residual speed error to a
    # 0.54 s time constant, and the snow plateau's median error above 1%. With the gain of
    # the measured noise it is corrected within a few samples (about 0.1%). Realistic noise
    # is unaffected (its factor stays 1: see the test above).
    sc = get_scenario("paper")
    truth = paper_truth_1khz.decimate(10)
    _, run = estimate(sc, truth, sc.sensors, EstimatorKind.IMPLICIT_STA, 100.0)
    snow = metrics_of(sc, truth, run).plateaus[0]
    assert snow.label == "snow" and snow.median_err is not None and snow.median_err < 0.005
