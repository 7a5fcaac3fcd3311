"""Accuracy over the bus against offline ``simulate``, same scenario and seed, side by side.

    python bench/bus_accuracy.py [--out bench/results/bus_accuracy.json] [--scenarios ...]

Per plateau, the median of |xi_hat - xi| / xi over the samples reported
observable, and the fraction published valid, from three runs on the same
sensor samples:

* ``virtual``: the simulated ECU in a thread and the service in another, on
  python-can's virtual bus (``estimator-svc demo``); xi_hat is what a
  listener decodes from the estimate frames;
* ``scheduled``: the service alone on the ECU's frames released on time
  (`sim_ecu.scheduled_bus`), decoded from the frames it sends;
* ``offline``: the estimator stepped over the samples (``simulate``).

All three start the observer from the first measurement (the service cannot
know the paper scenario's offset start) and declare the same sensor noise.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._report import finish  # noqa: E402
from estimator_svc.apps.bus_run import run_on_scheduled_bus, run_on_virtual_bus  # noqa: E402
from estimator_svc.apps.simulate import estimate, metrics_of, sensor_noise  # noqa: E402
from estimator_svc.core.estimator import EstimatorKind  # noqa: E402
from sim_ecu.ecu import cached_truth  # noqa: E402
from sim_ecu.scenarios import CORE_SCENARIOS, NoiseModel, default_sensors, get_scenario  # noqa: E402


def rows_for(name: str, model: NoiseModel) -> list[dict[str, Any]]:
    sc = get_scenario(name)
    truth = cached_truth(sc)
    spec = default_sensors(model, seed=1)
    noise = sensor_noise(sc, spec)
    over = {
        "estimator": {
            "speed_sigma_mps": noise.speed_sigma_mps,
            "wheel_sigma_radps": noise.wheel_sigma_radps,
        }
    }
    virtual = run_on_virtual_bus(sc, spec, truth=truth, overrides=over)
    scheduled = run_on_scheduled_bus(sc, spec, truth=truth, overrides=over)
    _, off = estimate(
        replace(sc, observer_start=None), truth, spec, EstimatorKind.IMPLICIT_STA, 1e3
    )
    runs = {
        "virtual": virtual.metrics(),
        "scheduled": scheduled.metrics(),
        "offline": metrics_of(sc, truth, off),
    }
    rows = []
    for i, p in enumerate(runs["offline"].plateaus):
        row: dict[str, Any] = {
            "scenario": name,
            "noise": model.value,
            "plateau": p.label,
            "xi": p.xi,
        }
        for key, m in runs.items():
            q = m.plateaus[i]
            row[f"{key}_median_err"] = q.median_err
            row[f"{key}_valid"] = q.valid_fraction
        row["virtual_missed_periods"] = virtual.summary["loop"]["overruns"]
        row["scheduled_missed_periods"] = scheduled.summary["loop"]["overruns"]
        rows.append(row)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=list(CORE_SCENARIOS))
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "bus_accuracy.json")
    args = ap.parse_args()
    rows = []
    print(
        f"{'scenario':13s} {'noise':9s} {'plateau':7s} {'xi':>4s} {'virtual':>8s} "
        f"{'scheduled':>9s} {'offline':>8s}  valid v/s/o"
    )
    for name in args.scenarios:
        for model in (NoiseModel.NONE, NoiseModel.REALISTIC):
            for r in rows_for(name, model):
                rows.append(r)

                def pct(x: float | None) -> str:
                    return "-" if x is None else f"{100 * x:.2f}%"

                print(
                    f"{r['scenario']:13s} {r['noise']:9s} {r['plateau']:7s} {r['xi']:4.1f} "
                    f"{pct(r['virtual_median_err']):>8s} {pct(r['scheduled_median_err']):>9s} "
                    f"{pct(r['offline_median_err']):>8s}  {r['virtual_valid']:.2f}/"
                    f"{r['scheduled_valid']:.2f}/{r['offline_valid']:.2f}"
                )
    return finish(rows, args.out)


if __name__ == "__main__":
    sys.exit(main())
