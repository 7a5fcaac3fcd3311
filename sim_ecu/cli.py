"""Command line of the simulated ECU: ``sim-ecu``.

Sub-commands:

* ``list``: the built-in scenarios, one line each;
* ``record``: run the plant through a scenario and write its ground truth
  (states, brake torque command and actuator output, xi, f3, mu, friction
  force) as CSV, for scoring an estimator run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from .scenarios import SCENARIOS, Truth, get_scenario, run_plant

TRUTH_COLUMNS = (
    "t_s",
    "v_mps",
    "ww_radps",
    "wr_radps",
    "th_rad",
    "z_m",
    "tb_nm",
    "tb_cmd_nm",
    "xi",
    "f3_mps",
    "mu",
    "fx_n",
)


def write_truth_csv(path: Path, truth: Truth) -> None:
    """Write a ground-truth trajectory as CSV with a header row."""
    data = np.column_stack(
        [
            truth.t_s,
            truth.x,
            truth.brake_cmd_nm,
            truth.xi,
            truth.f3,
            truth.mu,
            truth.friction_force_n,
        ]
    )
    np.savetxt(path, data, delimiter=",", header=",".join(TRUTH_COLUMNS), comments="", fmt="%.9g")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sim-ecu``."""
    parser = argparse.ArgumentParser(
        prog="sim-ecu", description="Simulated vehicle ECU for the friction estimator."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the built-in scenarios")
    rec = sub.add_parser("record", help="write a scenario's ground truth as CSV")
    rec.add_argument("--scenario", required=True, help="scenario name (see 'sim-ecu list')")
    rec.add_argument(
        "--rate-hz", type=float, default=1000.0, help="sample rate of the trajectory [Hz]"
    )
    rec.add_argument("--out", type=Path, required=True, help="CSV file to write")
    args = parser.parse_args(argv)
    if args.command == "list":
        for name, sc in SCENARIOS.items():
            surfaces = " -> ".join(f"{seg.label} (xi {seg.xi:g})" for seg in sc.road)
            print(f"{name:14s} {sc.duration_s:5.1f} s  {surfaces}\n{'':14s} {sc.description}")
        return 0
    try:
        scenario = get_scenario(args.scenario)
    except ValueError as exc:
        print(f"sim-ecu: {exc}", file=sys.stderr)
        return 2
    if not args.rate_hz > 0.0:
        print(f"sim-ecu: --rate-hz must be > 0, got {args.rate_hz}", file=sys.stderr)
        return 2
    truth = run_plant(scenario, args.rate_hz)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_truth_csv(args.out, truth)
    print(f"wrote {truth.t_s.size} samples of {scenario.name} to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
