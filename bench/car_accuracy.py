"""Accuracy of the car pipeline on the whole simulated car, every corner, against the truth.

    python bench/car_accuracy.py [--rate 1000] [--out bench/results/car_accuracy.json]

Each built-in car scenario runs through `estimator_svc.runtime.car_pipeline.CarPipeline`
(what the service runs in a car configuration) on the simulated car's realistic sensors,
twice: with the vehicle speed on the bus wheel-derived (the ABS's reference: the pipeline
estimates the ground speed from the accelerometer and the wheels) and with an independent
GNSS speed (10 Hz, 100 ms old). Per corner and plateau: the median of |xi_hat - xi| / xi and
the band's coverage over the samples published valid, the share published valid, and the
causal Cramer-Rao bound with the speed estimated (`analysis.car_crlb`). Then the driven
axle's valid share while the car accelerates at >= 0.1 g for >= 1 s, the reference speed's
error against the truth and how often its band holds it, and on split mu whether the two
sides' estimates differ as the truth does. Any unphysical value (xi <= 0, mu outside
(0, 2], a band upside down) anywhere is counted.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._report import finish  # noqa: E402
from estimator_svc.analysis.car_crlb import car_bounds, car_sensitivities  # noqa: E402
from estimator_svc.analysis.car_offline import (  # noqa: E402
    CarRun,
    corner_plateaus,
    run_car_pipeline,
    sustained,
)
from estimator_svc.core.vehicle import CORNERS  # noqa: E402
from sim_ecu.car import DrivenAxle  # noqa: E402
from sim_ecu.car_ecu import cached_car_truth  # noqa: E402
from sim_ecu.car_scenarios import CAR_SCENARIOS, CarTruth  # noqa: E402
from sim_ecu.car_sensors import default_car_sensors, measure_car  # noqa: E402
from sim_ecu.scenarios import NoiseModel  # noqa: E402

G = 9.81
TRACTION_MPS2 = 0.1 * G
TRACTION_S = 1.0
ERROR_FLOOR = 0.03
"""The target: the median error at most max(3%, 3x the bound)."""
BOUND_FACTOR = 3.0
COVERAGE_TARGET = 0.90
TRACTION_TARGET = 0.50
SEED = 1


def _pct(x: float | None) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100.0 * x:.2f}%"


def unphysical(run: CarRun) -> int:
    """Samples of any corner with xi <= 0, mu outside (0, 2] or a band upside down (NaN
    before the first estimate is no value, not a wrong one)."""
    seen = np.isfinite(run.xi)
    bad = seen & ((run.xi <= 0.0) | ~(run.mu > 0.0) | (run.mu > 2.0) | ~(run.xi_lo <= run.xi_hi))
    return int(bad.sum())


def reference_error(truth: CarTruth, run: CarRun) -> dict[str, float]:
    """The ground speed's error against the truth, and how often its 2-sigma band holds it."""
    ok = np.isfinite(run.speed_mps)
    err = run.speed_mps[ok] - truth.v_mps[ok]
    inside = np.abs(err) <= 2.0 * run.speed_sigma_mps[ok]
    return {
        "rms_mps": float(np.sqrt(np.mean(err * err))),
        "p95_abs_mps": float(np.percentile(np.abs(err), 95)),
        "max_abs_mps": float(np.max(np.abs(err))),
        "mean_sigma_mps": float(np.mean(run.speed_sigma_mps[ok])),
        "within_2_sigma": float(inside.mean()),
    }


def traction(
    truth: CarTruth, run: CarRun, driven: tuple[int, ...], rate_hz: float
) -> dict[str, Any]:
    """The driven axle's valid share while the car accelerates at >= 0.1 g for >= 1 s."""
    mask = sustained(truth.a_mps2 >= TRACTION_MPS2, int(round(TRACTION_S * rate_hz)))
    n = int(mask.sum())
    if n == 0:
        return {"samples": 0, "axle_valid": None, "every_driven_corner_valid": None}
    v = run.valid[:, list(driven)]
    return {
        "samples": n,
        "axle_valid": float(v[mask].any(axis=1).mean()),
        "every_driven_corner_valid": float(v[mask].all(axis=1).mean()),
    }


def split_sides(truth: CarTruth, run: CarRun) -> dict[str, Any]:
    """Per axle, over the samples in which either side is valid: how often the estimates
    are ordered as the truth is and each side's band holds its truth."""
    out = {}
    for axle, (left, right) in (("front", (0, 1)), ("rear", (2, 3))):
        differ = truth.xi[:, left] != truth.xi[:, right]
        some = differ & (run.valid[:, left] | run.valid[:, right])
        n = int(some.sum())
        if n == 0:
            out[axle] = {"samples": 0}
            continue
        sign = np.sign(truth.xi[some, right] - truth.xi[some, left])
        ordered = np.sign(run.xi[some, right] - run.xi[some, left]) == sign

        def holds(i: int, some: np.ndarray = some) -> np.ndarray:
            x = truth.xi[some, i]
            return (run.xi_lo[some, i] <= x) & (x <= run.xi_hi[some, i])

        both = holds(left) & holds(right)
        out[axle] = {
            "samples": n,
            "ordered": float(ordered.mean()),
            "both_bands_hold": float(both.mean()),
            "ordered_and_held": float((ordered & both).mean()),
        }
    return out


def run_case(name: str, rate_hz: float) -> dict[str, Any]:
    scenario = CAR_SCENARIOS[name]
    truth_1k = cached_car_truth(scenario)
    step = int(round(1000.0 / rate_hz))
    truth = truth_1k.decimate(step) if step > 1 else truth_1k
    sensors = default_car_sensors(NoiseModel.REALISTIC, SEED)
    meas = measure_car(truth, sensors, rate_hz)
    wall = time.perf_counter()
    sens = car_sensitivities(scenario, rate_hz)
    bound_s = time.perf_counter() - wall
    driven = {
        DrivenAxle.FRONT: (0, 1),
        DrivenAxle.REAR: (2, 3),
        DrivenAxle.ALL: (0, 1, 2, 3),
    }[scenario.params.driven_axle]
    modes = {}
    for mode, independent in (("wheel-derived", False), ("gnss", True)):
        # Each corner's plateaus in time order, as `corner_plateaus` lists them (the truth's
        # samples start a plateau up to one period after the road's segment does).
        bounds: dict[tuple[str, int], float] = {}
        for b in car_bounds(sens, sensors, gnss=independent):
            bounds[(b.corner, sum(1 for c, _ in bounds if c == b.corner))] = b.relative_sd
        run = run_car_pipeline(meas, scenario.params, sensors, rate_hz, independent=independent)
        plateaus = []
        seen: dict[str, int] = {}
        for p in corner_plateaus(truth, run):
            j = seen.get(p.corner, 0)
            seen[p.corner] = j + 1
            bound = bounds.get((p.corner, j), math.nan)
            limit = max(ERROR_FLOOR, BOUND_FACTOR * bound)
            plateaus.append(
                {
                    "corner": p.corner,
                    "start_s": p.start_s,
                    "end_s": p.end_s,
                    "xi": p.xi,
                    "median_err": p.median_err,
                    "coverage": p.coverage,
                    "valid_fraction": p.valid_fraction,
                    "valid_samples": p.valid_samples,
                    "crlb": bound,
                    "limit": limit,
                    "error_met": p.median_err is None or p.median_err <= limit,
                    "coverage_met": p.coverage is None or p.coverage >= COVERAGE_TARGET,
                }
            )
        corners = {}
        for i, c in enumerate(CORNERS):
            v = run.valid[:, i]
            err = np.abs(run.xi[:, i] - truth.xi[:, i]) / truth.xi[:, i]
            inside = (run.xi_lo[:, i] <= truth.xi[:, i]) & (truth.xi[:, i] <= run.xi_hi[:, i])
            corners[c] = {
                "valid_fraction": float(v.mean()),
                "median_err": float(np.median(err[v])) if v.any() else None,
                "coverage": float(inside[v].mean()) if v.any() else None,
            }
        modes[mode] = {
            "plateaus": plateaus,
            "corners": corners,
            "reference": reference_error(truth, run),
            "traction": traction(truth, run, driven, rate_hz),
            "split": split_sides(truth, run),
            "unphysical_samples": unphysical(run),
        }
    return {"scenario": name, "rate_hz": rate_hz, "bound_seconds": bound_s, "modes": modes}


def print_case(case: dict[str, Any]) -> None:
    print(f"\n{case['scenario']} at {case['rate_hz']:g} Hz")
    for mode, m in case["modes"].items():
        ref = m["reference"]
        print(
            f"  {mode}: reference error rms {ref['rms_mps']:.4f} m/s, "
            f"p95 {ref['p95_abs_mps']:.4f}, max {ref['max_abs_mps']:.3f}; "
            f"mean sigma {ref['mean_sigma_mps']:.4f}; "
            f"within 2 sigma {_pct(ref['within_2_sigma'])}; unphysical {m['unphysical_samples']}"
        )
        print(
            f"    {'corner':6s} {'plateau s':>13s} {'xi':>5s} {'median':>8s} {'CRLB':>8s} "
            f"{'limit':>7s} {'cover':>7s} {'valid':>7s}"
        )
        for p in m["plateaus"]:
            print(
                f"    {p['corner']:6s} {p['start_s']:6.2f}-{p['end_s']:6.2f} {p['xi']:5.2f} "
                f"{_pct(p['median_err']):>8s} {_pct(p['crlb']):>8s} {_pct(p['limit']):>7s} "
                f"{_pct(p['coverage']):>7s} {_pct(p['valid_fraction']):>7s}"
            )
        tr = m["traction"]
        if tr["samples"]:
            print(
                f"    traction >= 0.1 g for >= 1 s ({tr['samples']} samples): driven axle valid "
                f"{_pct(tr['axle_valid'])}, "
                f"both driven corners {_pct(tr['every_driven_corner_valid'])}"
            )
        for axle, s in m["split"].items():
            if s.get("samples"):
                print(
                    f"    split mu, {axle} axle ({s['samples']} samples with a side valid): "
                    f"ordered as the truth {_pct(s['ordered'])}, both bands hold "
                    f"{_pct(s['both_bands_hold'])}"
                )


def targets_of(cases: list[dict[str, Any]]) -> dict[str, bool]:
    normal = next(c for c in cases if c["scenario"] == "car-normal")
    t: dict[str, bool] = {}
    for mode in ("wheel-derived", "gnss"):
        m = normal["modes"][mode]
        t[f"car-normal {mode}: every valid plateau's median <= max(3%, 3x CRLB)"] = all(
            p["error_met"] for p in m["plateaus"]
        )
        t[f"car-normal {mode}: coverage >= 90% per corner"] = all(
            c["coverage"] is None or c["coverage"] >= COVERAGE_TARGET for c in m["corners"].values()
        )
    t["car-normal wheel-derived: driven axle valid >= 50% under >= 0.1 g for >= 1 s"] = (
        normal["modes"]["wheel-derived"]["traction"]["axle_valid"] or 0.0
    ) >= TRACTION_TARGET
    split = [c for c in cases if c["scenario"] == "car-split-mu"]
    for c in split:
        for mode, m in c["modes"].items():
            front = m["split"]["front"]
            t[f"car-split-mu {mode}: front sides ordered as the truth, bands holding"] = (
                front.get("samples", 0) > 0 and front["ordered_and_held"] >= COVERAGE_TARGET
            )
    t["no unphysical value in any case"] = all(
        m["unphysical_samples"] == 0 for c in cases for m in c["modes"].values()
    )
    return t


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=1000.0, help="pipeline rate [Hz]")
    parser.add_argument(
        "--scenario", action="append", choices=sorted(CAR_SCENARIOS), help="only these"
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/car_accuracy.json"))
    args = parser.parse_args()
    names = args.scenario or list(CAR_SCENARIOS)
    cases = []
    for name in names:
        case = run_case(name, args.rate)
        print_case(case)
        cases.append(case)
    targets = targets_of(cases) if "car-normal" in names else None
    return finish({"cases": cases}, args.out, targets)


if __name__ == "__main__":
    raise SystemExit(main())
