"""Run time of the whole car's plant through each built-in car scenario.

    python bench/car_plant.py [--out bench/results/car_plant.json]

The car is integrated at its 0.1 ms step and sampled at 1 kHz, as `sim-ecu run` does before
its first frame (later runs read the disk cache). Wall and CPU seconds per scenario, and the
microseconds per integrator step; the machine is shared, so CPU time is the steadier figure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_ecu.car import DEFAULT_CAR_STEP_S  # noqa: E402
from sim_ecu.car_scenarios import CAR_SCENARIOS, run_car  # noqa: E402

SAMPLE_RATE_HZ = 1000.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args()
    rows = []
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"{'scenario':18s} {'simulated s':>11s} {'wall s':>7s} {'CPU s':>6s} {'us/step':>8s}")
    for name, scenario in CAR_SCENARIOS.items():
        wall, cpu = time.perf_counter(), time.process_time()
        run_car(scenario, SAMPLE_RATE_HZ)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        steps = scenario.duration_s / DEFAULT_CAR_STEP_S
        row = {
            "scenario": name,
            "simulated_s": scenario.duration_s,
            "wall_s": wall,
            "cpu_s": cpu,
            "cpu_us_per_step": cpu / steps * 1e6,
        }
        rows.append(row)
        print(
            f"{name:18s} {scenario.duration_s:11.1f} {wall:7.1f} {cpu:6.1f} "
            f"{row['cpu_us_per_step']:8.1f}"
        )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
