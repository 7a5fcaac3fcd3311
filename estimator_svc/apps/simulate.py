"""``estimator-svc simulate``: plant and estimator offline, with trace, metrics and figures.

The plant (`sim_ecu`) runs through the scenario; its outputs are sampled at
the estimator's rate, corrupted by the chosen noise model and fed to the
estimator. Besides the requested estimator, the same measurements go
through the first-order SMO + Butterworth baseline (Fig. 5), and the
scenario is run once more with the paper's 5% noise (Fig. 4b).

The estimator is told the sensors' noise level, as a user configures it
for their own sensors; with no noise it is told the realistic levels.
"""

from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from estimator_svc.analysis import metrics as met
from estimator_svc.analysis.offline import EstimatorRun, build, run_estimator
from estimator_svc.analysis.truth import plateaus
from estimator_svc.apps import strict_json
from estimator_svc.core.design import NoiseSpec, SlidingOutput, declared_noise
from estimator_svc.core.estimator import Estimator, EstimatorKind
from estimator_svc.core.model import ModelKind
from estimator_svc.core.params import paper_parameters
from estimator_svc.files import atomic_path
from sim_ecu.scenarios import NoiseModel, Scenario, SensorSpec, Truth, get_scenario, run_plant
from sim_ecu.sensors import Measurements, measure, sensor_sigmas

from .progress import Progress

TRACE_COLUMNS = (
    "t_s",
    "v",
    "ww",
    "wr",
    "th",
    "z",
    "v_hat",
    "ww_hat",
    "wr_hat",
    "th_hat",
    "z_hat",
    "v_meas",
    "wr_meas",
    "tb_nm",
    "f3",
    "f3_hat",
    "xi",
    "xi_hat",
    "xi_lo",
    "xi_hi",
    "mu",
    "mu_hat",
    "observable",
    "valid",
)


@dataclass(frozen=True)
class SimulateOptions:
    """Options of one ``simulate`` call."""

    scenario: str
    noise_model: NoiseModel | None
    noise_level: float
    rate_hz: float
    estimator: EstimatorKind
    model: ModelKind
    sliding: SlidingOutput
    seed: int | None
    out_dir: Path
    figures: bool
    progress: bool
    xi_filter: str = "joint"


def sensor_spec(
    scenario: Scenario, model: NoiseModel | None, level: float, seed: int | None
) -> SensorSpec:
    """The scenario's sensors with the noise model (and seed) chosen on the command line."""
    spec = scenario.sensors
    if model is not None:
        spec = scenario.with_sensors(
            model=model, level=level if model is NoiseModel.PAPER else 0.0
        ).sensors
    if seed is not None:
        spec = scenario.with_sensors(**{**asdict(spec), "seed": seed}).sensors
    return spec


def sensor_noise(scenario: Scenario, spec: SensorSpec) -> NoiseSpec:
    """What the estimator is told about its sensors under a noise model (their standard
    deviations at the scenario's initial speed)."""
    v0 = scenario.initial_speed_mps
    sv, sw = sensor_sigmas(spec, v0, v0 / scenario.plant_params().radius_m)
    return declared_noise(sv, sw)


def estimate(
    scenario: Scenario,
    truth: Truth,
    spec: SensorSpec,
    kind: EstimatorKind,
    rate_hz: float,
    model: ModelKind = ModelKind.RIGID,
    sliding: SlidingOutput = SlidingOutput.WHEEL_SPEED,
    progress: Progress | None = None,
    est: Estimator | None = None,
) -> tuple[Measurements, EstimatorRun]:
    """Measure the truth under ``spec`` and run one estimator over it (``est`` if given, else
    one built for the kind, rate, declared noise, model and sliding output)."""
    meas = measure(truth, spec, rate_hz)
    if est is None:
        est = build(kind, rate_hz, sensor_noise(scenario, spec), paper_parameters(), model, sliding)
    fresh = meas.fresh_v if sliding is SlidingOutput.VEHICLE_SPEED else meas.fresh_wr
    run = run_estimator(
        est,
        meas.t_s,
        meas.v_mps,
        meas.wr_radps,
        meas.tb_nm,
        fresh,
        scenario.observer_start,
        progress.advance if progress else None,
    )
    return meas, run


def metrics_of(scenario: Scenario, truth: Truth, run: EstimatorRun) -> met.RunMetrics:
    """Accuracy metrics of a run."""
    non_finite = int(np.count_nonzero(~np.isfinite(run.x_hat)))
    return met.run_metrics(
        truth.t_s,
        truth.xi,
        run.xi,
        run.xi_lo,
        run.xi_hi,
        run.observable,
        run.valid,
        plateaus(scenario),
        non_finite,
        settled=run.settled,
    )


def comparison(main: met.RunMetrics, base: met.RunMetrics) -> list[dict[str, object]]:
    """Per-plateau chattering and delay of the estimator as ratios to the baseline."""
    rows: list[dict[str, object]] = []
    for a, b in zip(main.plateaus, base.plateaus, strict=True):

        def ratio(x: float | None, y: float | None) -> float | None:
            if x is None or y is None or y == 0.0:
                return None
            return x / y

        rows.append(
            {
                "label": a.label,
                "chattering_ratio": ratio(a.chattering_per_s, b.chattering_per_s),
                "delay_ratio": ratio(a.delay_s, b.delay_s),
                "chattering_per_s": [a.chattering_per_s, b.chattering_per_s],
                "delay_s": [a.delay_s, b.delay_s],
            }
        )
    return rows


def write_trace(path: Path, truth: Truth, meas: Measurements, run: EstimatorRun) -> None:
    """Write trace.csv (one row per estimator step)."""
    cols = [
        truth.t_s,
        *truth.x[:, :5].T,
        *run.x_hat.T,
        meas.v_mps,
        meas.wr_radps,
        meas.tb_nm,
        truth.f3,
        run.f3_hat,
        truth.xi,
        run.xi,
        run.xi_lo,
        run.xi_hi,
        truth.mu,
        run.mu,
        run.observable.astype(int),
        run.valid.astype(int),
    ]
    data = np.column_stack(cols)
    fmt = ["%.6f"] + ["%.9g"] * (len(TRACE_COLUMNS) - 3) + ["%d", "%d"]
    with atomic_path(path) as tmp:
        np.savetxt(tmp, data, delimiter=",", header=",".join(TRACE_COLUMNS), comments="", fmt=fmt)


def simulate(opts: SimulateOptions) -> dict[str, object]:
    """Run one ``simulate`` job; returns the metrics written to metrics.json."""
    scenario = get_scenario(opts.scenario)
    spec = sensor_spec(scenario, opts.noise_model, opts.noise_level, opts.seed)
    paper_spec = sensor_spec(scenario, NoiseModel.PAPER, 0.05, spec.seed)
    n_steps = int(round(scenario.duration_s * opts.rate_hz))
    runs_after_plant = 3 if opts.figures else 2
    progress = Progress(
        total=n_steps * (1 + runs_after_plant), enabled=opts.progress, desc=scenario.name
    )
    started = time.perf_counter()
    truth = run_plant(scenario, opts.rate_hz, progress=progress.fraction_callback(n_steps))
    progress.complete_part(n_steps)
    est = build(
        opts.estimator,
        opts.rate_hz,
        sensor_noise(scenario, spec),
        paper_parameters(),
        opts.model,
        opts.sliding,
        joint=opts.xi_filter == "joint",
    )
    meas, run = estimate(
        scenario, truth, spec, opts.estimator, opts.rate_hz, opts.model, opts.sliding, progress, est
    )
    _, run_smo = estimate(
        scenario,
        truth,
        spec,
        EstimatorKind.SMO_LPF,
        opts.rate_hz,
        opts.model,
        opts.sliding,
        progress,
    )
    run_paper = run
    if opts.figures and spec.model is not NoiseModel.PAPER:
        _, run_paper = estimate(
            scenario,
            truth,
            paper_spec,
            opts.estimator,
            opts.rate_hz,
            opts.model,
            opts.sliding,
            progress,
        )
    progress.close()
    m_main = metrics_of(scenario, truth, run)
    m_smo = metrics_of(scenario, truth, run_smo)
    opts.out_dir.mkdir(parents=True, exist_ok=True)
    write_trace(opts.out_dir / "trace.csv", truth, meas, run)
    label = (
        f"{scenario.name}, {spec.model.value} noise, {opts.rate_hz:g} Hz, {opts.estimator.value}"
        + (", joint filter" if opts.xi_filter == "joint" else "")
    )
    figures: list[str] = []
    from estimator_svc.analysis.plotting import EXTRA_HINT, pyplot

    if opts.figures and pyplot() is None:
        sys.stderr.write(f"figures not drawn: matplotlib is missing ({EXTRA_HINT})\n")
    elif opts.figures:
        from estimator_svc.analysis.report import write_figures
        from estimator_svc.core.model import state_space

        e1 = state_space(paper_parameters()).e1
        figures = [
            p.name for p in write_figures(opts.out_dir, truth, run, run_paper, run_smo, label, e1)
        ]
    result: dict[str, object] = {
        "scenario": scenario.name,
        "description": scenario.description,
        "noise": {"model": spec.model.value, "level": spec.level, "seed": spec.seed},
        "rate_hz": opts.rate_hz,
        "estimator": opts.estimator.value,
        "xi_filter": opts.xi_filter,
        "model": opts.model.value,
        "sliding": opts.sliding.value,
        "design": est.design.describe().splitlines(),
        "metrics": m_main.as_dict(),
        "baseline_smo_lpf": m_smo.as_dict(),
        "comparison_to_smo_lpf": comparison(m_main, m_smo),
        "acquisitions": run.acquisitions,
        "surface_changes_detected": run.surface_changes,
        "figures": figures,
        "wall_time_s": time.perf_counter() - started,
    }
    if opts.figures and run_paper is not run:
        result["paper_noise_metrics"] = metrics_of(scenario, truth, run_paper).as_dict()
    with atomic_path(opts.out_dir / "metrics.json") as tmp:
        tmp.write_text(strict_json.dumps(result))
    return result
