"""Randomised accuracy: gentle braking on random roads, each plateau against its causal bound.

    python bench/random_accuracy.py [--runs 50] [--rates 1000 200 100] [--jobs 2]
                                    [--known-tyre] [--estimator joint|observer|ekf]
                                    [--out bench/results/random_accuracy.json]

No single scenario is tuned to: every run draws its own drive (seeded by its index):

* 3 or 4 plateaus of 2 to 3.5 s, xi drawn log-uniformly on [0.8, 10];
* brake torque at 10 to 45% of what would lock the wheel on each plateau's surface, the
  ramps between levels (0.3 to 1 s long) ending at, starting at, or reversing at each surface
  change, and nowhere above half the lock torque of the surface under the wheel;
* a Stribeck velocity on [5, 15] m/s and an air drag on [0.05, 0.15] kg/m in the plant,
  unknown to the estimator (which keeps its defaults, 12.5 m/s and 0.1 kg/m);
* realistic sensor noise; the estimator (the service's default for one corner: the implicit
  STA with its block Kalman recovery and the joint filter beside it) at each rate.

With ``--known-tyre`` the estimator is given each run's Stribeck velocity and drag (and no
Stribeck range in its band): the difference between the two runs is the cost of not knowing
the tyre. By default it scores the service's estimator for one corner: the joint extended
Kalman filter (`core.ekf`) beside the observer (``xi_filter = "joint"``); ``--estimator
observer`` the observer alone, ``--estimator ekf`` the joint filter alone, on the same
measurements.

Each plateau is scored against its own causal Cramer-Rao bound
(`analysis.crlb.causal_bounds`: every sample from the run's start to the plateau's end, the
initial speed and bristle state and every earlier plateau's xi unknown): the share of the
plateau published valid, the median error and the band's coverage over the valid samples
(the 0.5 s after the change included). Pooled per rate, the targets are checked. A second
bound has the drag and the Stribeck velocity unknown as well, spread as the runs draw them:
the table's second line per rate says how much larger it is and how available the estimate
is where that bound is within 3%.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import finish  # noqa: E402
from estimator_svc.analysis.crlb import causal_bounds, causal_sensitivities  # noqa: E402
from estimator_svc.apps.simulate import estimate, sensor_noise  # noqa: E402
from estimator_svc.core import ekf  # noqa: E402
from estimator_svc.core import estimator as est_mod  # noqa: E402
from estimator_svc.core.estimator import EstimatorKind  # noqa: E402
from estimator_svc.core.params import paper_parameters  # noqa: E402
from sim_ecu.scenarios import (  # noqa: E402
    NoiseModel,
    RoadSegment,
    Scenario,
    Truth,
    default_sensors,
    run_plant,
)
from sim_ecu.sensors import measure  # noqa: E402

XI_RANGE = (0.8, 10.0)
STRIBECK_RANGE = (5.0, 15.0)
DRAG_RANGE = (0.05, 0.15)
LOCK_NM = 0.5 * 510.0 * 9.81 * 0.3
"""mu_s F_N r: the brake torque that locks the wheel on xi = 1 [N m] (MODEL.md)."""
INITIAL_SPEED_MPS = 28.0
MAX_SPEED_LOSS_MPS = 16.0
"""Torques are scaled down until the drive loses at most this much speed."""
QUARTER_MASS_KG = 510.0
RADIUS_M = 0.3
CALIBRATION_POOLED = 0.90
CALIBRATION_PLATEAU = 0.80
MIN_VALID_SAMPLES = 20
AVAILABLE_BOUND = 0.03
AVAILABILITY = {1000.0: 0.60, 200.0: 0.50, 100.0: 0.40}
"""Valid share on plateaus whose bound is <= 3% (200 Hz: between the two rates the targets name)."""
ERROR_FLOOR = 0.02
BOUND_FACTOR = 3.0
TYRE_PRIOR_SD = tuple((hi - lo) / math.sqrt(12.0) for lo, hi in (DRAG_RANGE, STRIBECK_RANGE))
"""Standard deviations of the uniform draws of the drag and the Stribeck velocity: the prior
of the bound with the tyre unknown (`analysis.crlb.causal_bounds`)."""


def random_scenario(seed: int) -> Scenario:
    """Run ``seed``'s drive."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 5))
    lengths = rng.uniform(2.0, 3.5, n)
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    duration = float(np.sum(lengths))
    xis = np.exp(rng.uniform(math.log(XI_RANGE[0]), math.log(XI_RANGE[1]), n))
    fractions = rng.uniform(0.10, 0.45, n)
    levels = fractions * LOCK_NM / xis
    # Knots of the torque: from zero to the first level, then a ramp at every change.
    knots = [(0.0, 0.0), (0.3, levels[0])]
    for j in range(1, n):
        c = float(starts[j])
        d = float(rng.uniform(0.3, 1.0))
        kind = rng.integers(0, 3)
        if kind == 0:  # the ramp ends at the change
            knots += [(c - d, levels[j - 1]), (c, levels[j])]
        elif kind == 1:  # it starts at the change
            knots += [(c, levels[j - 1]), (c + d, levels[j])]
        else:  # it reverses at the change: up (or down) to it, back after
            peak = levels[j - 1] * float(rng.uniform(1.3, 1.8))
            knots += [(c - d / 2, levels[j - 1]), (c, peak), (c + d / 2, levels[j])]
    knots.sort()
    t = np.arange(0.0, duration + 1e-9, 0.01)
    torque = np.interp(t, [k[0] for k in knots], [k[1] for k in knots])
    xi_t = xis[np.searchsorted(starts, t, side="right") - 1]
    torque = np.minimum(torque, 0.5 * LOCK_NM / xi_t)
    loss = float(np.sum(torque) * 0.01 / (RADIUS_M * QUARTER_MASS_KG))
    if loss > MAX_SPEED_LOSS_MPS:
        torque *= MAX_SPEED_LOSS_MPS / loss
    stribeck = float(rng.uniform(*STRIBECK_RANGE))
    drag = float(rng.uniform(*DRAG_RANGE))
    return Scenario(
        name=f"random-{seed}",
        description=f"random drive {seed}",
        duration_s=duration,
        initial_speed_mps=INITIAL_SPEED_MPS,
        road=tuple(
            RoadSegment(float(s), float(x), f"xi {x:.2f}") for s, x in zip(starts, xis, strict=True)
        ),
        brake_points=tuple((float(a), float(b)) for a, b in zip(t[::5], torque[::5], strict=True)),
        sensors=default_sensors(NoiseModel.REALISTIC),
        plant_changes=(("stribeck_mps", stribeck), ("drag_kg_per_m", drag)),
    )


def service_estimator(
    sc: Scenario, rate: float, known_tyre: bool, joint: bool
) -> est_mod.Estimator:
    """The service's estimator (with the joint filter beside the observer if ``joint``),
    told the run's own Stribeck velocity and drag if ``known_tyre``."""
    params = paper_parameters()
    cfg = est_mod.default_config(EstimatorKind.IMPLICIT_STA, rate, sensor_noise(sc, sc.sensors))
    if known_tyre:
        tyre = dict(sc.plant_changes)
        vs = tyre["stribeck_mps"]
        params = replace(params, stribeck_velocity_mps=vs, air_drag_kg_per_m=tyre["drag_kg_per_m"])
        cfg = replace(cfg, recovery=replace(cfg.recovery, stribeck_range_mps=(vs, vs)))
    if joint:
        cfg = est_mod.with_joint(cfg)
        if known_tyre and cfg.joint is not None:
            cfg = replace(cfg, joint=replace(cfg.joint, drag_prior_sd_kg_per_m=0.0, drag_walk=0.0))
    return est_mod.build_estimator(cfg, params)


def ekf_run(sc: Scenario, truth: Truth, rate: float, known_tyre: bool) -> dict[str, np.ndarray]:
    """The joint filter over the run's measurements: xi, its band and validity per sample."""
    spec = sc.sensors
    meas = measure(truth, spec, rate)
    noise = sensor_noise(sc, spec)
    params = paper_parameters()
    cfg = ekf.EkfConfig(
        period_s=1.0 / rate,
        speed_sigma_mps=noise.speed_sigma_mps,
        wheel_sigma_radps=noise.wheel_sigma_radps,
    )
    if known_tyre:
        tyre = dict(sc.plant_changes)
        vs = tyre["stribeck_mps"]
        params = replace(params, stribeck_velocity_mps=vs, air_drag_kg_per_m=tyre["drag_kg_per_m"])
        cfg = replace(cfg, stribeck_range_mps=(vs, vs), drag_prior_sd_kg_per_m=0.0, drag_walk=0.0)
    return ekf.run(cfg, params, meas.v_mps, meas.wr_radps, meas.tb_nm)


def score_run(args: tuple[int, tuple[float, ...], bool, str]) -> list[dict[str, Any]]:
    """Every plateau of one run at every rate."""
    seed, rates, known_tyre, estimator = args
    sc = random_scenario(seed)
    spec = sc.sensors
    sens = causal_sensitivities(sc, tyre=True)
    truth_1k = run_plant(sc, 1000.0)
    rows = []
    for rate in rates:
        bounds = causal_bounds(sens, spec, rate)
        tyre_bounds = causal_bounds(sens, spec, rate, tyre_prior_sd=TYRE_PRIOR_SD)
        truth = truth_1k if rate == 1000.0 else run_plant(sc, rate)
        if estimator == "ekf":
            out = ekf_run(sc, truth, rate, known_tyre)
        else:
            est = service_estimator(sc, rate, known_tyre, estimator == "joint")
            _, run = estimate(sc, truth, spec, EstimatorKind.IMPLICIT_STA, rate, est=est)
            out = {"xi": run.xi, "xi_lo": run.xi_lo, "xi_hi": run.xi_hi, "valid": run.valid}
        t = truth.t_s
        for j, (label, t0, t1, xi) in enumerate(sens.plateaus):
            sel = (t >= t0) & (t < t1)
            v = out["valid"][sel]
            err = np.abs(out["xi"][sel] - xi) / xi
            inside = (out["xi_lo"][sel] <= xi) & (xi <= out["xi_hi"][sel])
            half = 0.5 * (out["xi_hi"][sel] - out["xi_lo"][sel]) / xi
            rows.append(
                {
                    "seed": seed,
                    "rate_hz": rate,
                    "plateau": j,
                    "label": label,
                    "xi": xi,
                    "start_s": t0,
                    "end_s": t1,
                    "stribeck_mps": dict(sc.plant_changes)["stribeck_mps"],
                    "bound": bounds[j],
                    "bound_tyre_unknown": tyre_bounds[j],
                    "samples": int(sel.sum()),
                    "valid_samples": int(v.sum()),
                    "valid_fraction": float(v.mean()) if sel.any() else 0.0,
                    "inside_valid": int(inside[v].sum()),
                    "median_err": float(np.median(err[v])) if v.any() else None,
                    "median_half_band": float(np.median(half[v])) if v.any() else None,
                }
            )
    return rows


def summarise(rows: list[dict[str, Any]], rate: float) -> dict[str, Any]:
    rs = [r for r in rows if r["rate_hz"] == rate]
    valid = sum(r["valid_samples"] for r in rs)
    inside = sum(r["inside_valid"] for r in rs)
    scored = [r for r in rs if r["valid_samples"] >= MIN_VALID_SAMPLES]
    per_plateau = [r["inside_valid"] / r["valid_samples"] for r in scored]
    wrong = [
        r
        for r in rs
        if r["median_err"] is not None and r["median_err"] > 3.0 * r["median_half_band"]
    ]
    informative = [r for r in rs if r["bound"] <= AVAILABLE_BOUND]
    informative_tyre = [r for r in rs if r["bound_tyre_unknown"] <= AVAILABLE_BOUND]
    accurate = [
        r
        for r in rs
        if r["median_err"] is not None
        and r["median_err"] <= max(ERROR_FLOOR, BOUND_FACTOR * r["bound"])
    ]
    with_err = [r for r in rs if r["median_err"] is not None]
    return {
        "rate_hz": rate,
        "plateaus": len(rs),
        "valid_samples": valid,
        "coverage_pooled": inside / valid if valid else None,
        "coverage_worst_plateau": min(per_plateau) if per_plateau else None,
        "plateaus_below_80pct_coverage": sum(1 for c in per_plateau if c < CALIBRATION_PLATEAU),
        "plateaus_valid_and_wrong": len(wrong),
        "informative_plateaus": len(informative),
        "availability_informative": (
            float(np.mean([r["valid_fraction"] for r in informative])) if informative else None
        ),
        "plateaus_with_valid": len(with_err),
        "accurate_fraction": len(accurate) / len(with_err) if with_err else None,
        "median_err_pooled": (
            float(np.median([r["median_err"] for r in with_err])) if with_err else None
        ),
        "median_bound_informative": (
            float(np.median([r["bound"] for r in informative])) if informative else None
        ),
        # The same with the tyre unknown to the bound as it is to the estimator (its drag and
        # Stribeck velocity spread as the runs draw them): what not knowing the tyre costs
        # the data themselves, apart from what it costs the estimator.
        "informative_plateaus_tyre_unknown": len(informative_tyre),
        "availability_informative_tyre_unknown": (
            float(np.mean([r["valid_fraction"] for r in informative_tyre]))
            if informative_tyre
            else None
        ),
        "median_bound_ratio_tyre_unknown": float(
            np.median([r["bound_tyre_unknown"] / r["bound"] for r in rs if r["bound"] > 0.0])
        )
        if rs
        else None,
    }


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100.0 * x:.1f}%"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--first", type=int, default=0, help="first run's seed")
    parser.add_argument("--rates", type=float, nargs="+", default=[1000.0, 200.0, 100.0])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument(
        "--known-tyre", action="store_true", help="give the estimator each run's tyre"
    )
    parser.add_argument(
        "--estimator",
        choices=("joint", "observer", "ekf"),
        default="joint",
        help=(
            "the service's estimator for one corner (default: the joint filter beside the "
            "observer), the observer alone (xi_filter = observer), or the joint filter alone"
        ),
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/random_accuracy.json"))
    args = parser.parse_args()
    rates = tuple(args.rates)
    wall = time.perf_counter()
    work = [
        (seed, rates, args.known_tyre, args.estimator)
        for seed in range(args.first, args.first + args.runs)
    ]
    rows: list[dict[str, Any]] = []
    with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
        for done, part in enumerate(pool.imap_unordered(score_run, work), start=1):
            rows += part
            print(f"\r{done}/{len(work)} runs", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    summaries = [summarise(rows, r) for r in rates]
    print(
        f"{'rate':>6s} {'plateaus':>8s} {'coverage':>9s} {'worst':>7s} {'<80%':>5s} "
        f"{'wrong':>6s} {'avail (bound<=3%)':>18s} {'accurate':>9s} {'median err':>11s}"
    )
    targets: dict[str, bool] = {}
    for s in summaries:
        rate = s["rate_hz"]
        print(
            f"{rate:6.0f} {s['plateaus']:8d} {_pct(s['coverage_pooled']):>9s} "
            f"{_pct(s['coverage_worst_plateau']):>7s} {s['plateaus_below_80pct_coverage']:5d} "
            f"{s['plateaus_valid_and_wrong']:6d} "
            f"{_pct(s['availability_informative']):>9s} of {s['informative_plateaus']:3d}    "
            f"{_pct(s['accurate_fraction']):>9s} {_pct(s['median_err_pooled']):>11s}"
        )
        print(
            f"{'':6s} tyre unknown to the bound too: bound x"
            f"{s['median_bound_ratio_tyre_unknown']:.2f} (median), valid "
            f"{_pct(s['availability_informative_tyre_unknown'])} of "
            f"{s['informative_plateaus_tyre_unknown']} plateaus whose bound is <= 3%"
        )
        cov = s["coverage_pooled"]
        targets[f"{rate:g} Hz: pooled coverage >= 90%"] = cov is not None and cov >= 0.9
        # With nothing valid at a rate the calibration targets say nothing: not met.
        published = s["valid_samples"] > 0
        targets[f"{rate:g} Hz: every plateau with >= 20 valid samples covered >= 80%"] = (
            published and s["plateaus_below_80pct_coverage"] == 0
        )
        targets[f"{rate:g} Hz: no plateau valid with a median error > 3x its half-band"] = (
            published and s["plateaus_valid_and_wrong"] == 0
        )
        avail = s["availability_informative"]
        need = AVAILABILITY.get(rate)
        if need is not None:
            targets[f"{rate:g} Hz: valid >= {need:.0%} where the bound is <= 3%"] = (
                avail is not None and avail >= need
            )
        targets[f"{rate:g} Hz: every valid plateau's median <= max(2%, 3x its bound)"] = (
            s["accurate_fraction"] == 1.0
        )
    out = {
        "runs": args.runs,
        "first_seed": args.first,
        "known_tyre": args.known_tyre,
        "estimator": args.estimator,
        "wall_s": time.perf_counter() - wall,
        "summaries": summaries,
        "plateaus": rows,
    }
    return finish(out, args.out, targets)


if __name__ == "__main__":
    raise SystemExit(main())
