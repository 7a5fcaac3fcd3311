"""Command line of the friction estimator service: ``estimator-svc``.

Sub-commands:

* ``simulate``: the plant and the estimator offline, writing ``trace.csv``,
  ``metrics.json`` and the paper's figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sim_ecu.scenarios import SCENARIOS, NoiseModel

from .core.design import DesignError, SlidingOutput
from .core.estimator import EstimatorKind
from .core.model import ModelKind


def _positive_float(text: str) -> float:
    value = float(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``estimator-svc``."""
    parser = argparse.ArgumentParser(
        prog="estimator-svc", description="Real-time tyre-road friction estimator."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="run the plant and the estimator offline")
    sim.add_argument(
        "--scenario", default="paper", choices=sorted(SCENARIOS), help="driving scenario"
    )
    noise = sim.add_mutually_exclusive_group()
    noise.add_argument(
        "--noise",
        type=float,
        metavar="LEVEL",
        help="the paper's uniform multiplicative output noise, e.g. 0.05 for +/-5%%",
    )
    noise.add_argument(
        "--sensor-noise",
        choices=("realistic", "none"),
        help="realistic: Gaussian sensor noise plus DBC quantisation",
    )
    sim.add_argument(
        "--rate-hz", type=_positive_float, default=1000.0, help="observer rate [Hz] (default 1000)"
    )
    sim.add_argument(
        "--estimator",
        default=EstimatorKind.IMPLICIT_STA.value,
        choices=[k.value for k in EstimatorKind],
        help="estimator (default implicit-sta)",
    )
    sim.add_argument(
        "--model",
        default=ModelKind.RIGID.value,
        choices=[k.value for k in ModelKind],
        help="observer model: rigid wheel (default) or the paper's full torsional model",
    )
    sim.add_argument(
        "--sliding",
        default=SlidingOutput.WHEEL_SPEED.value,
        choices=[k.value for k in SlidingOutput],
        help="output the sliding mode acts on (the paper's is vehicle-speed)",
    )
    sim.add_argument(
        "--seed", type=int, help="seed of the noise generator (default: the scenario's)"
    )
    sim.add_argument("--out", type=Path, required=True, help="output directory")
    sim.add_argument(
        "--no-figures", action="store_true", help="skip the PNG figures and their extra runs"
    )
    sim.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def _run_simulate(args: argparse.Namespace) -> int:
    from .simulate import SimulateOptions, simulate

    if args.noise is not None:
        if not 0.0 <= args.noise < 1.0:
            print(f"estimator-svc: --noise must be in [0, 1), got {args.noise}", file=sys.stderr)
            return 2
        model, level = NoiseModel.PAPER, args.noise
    elif args.sensor_noise is not None:
        model, level = NoiseModel(args.sensor_noise), 0.0
    else:
        model, level = None, 0.0
    opts = SimulateOptions(
        scenario=args.scenario,
        noise_model=model,
        noise_level=level,
        rate_hz=args.rate_hz,
        estimator=EstimatorKind(args.estimator),
        model=ModelKind(args.model),
        sliding=SlidingOutput(args.sliding),
        seed=args.seed,
        out_dir=args.out,
        figures=not args.no_figures,
        progress=not args.no_progress,
    )
    try:
        result = simulate(opts)
    except (DesignError, ValueError) as exc:
        print(f"estimator-svc simulate: {exc}", file=sys.stderr)
        return 2
    print(summary(result))
    return 0


def summary(result: dict[str, object]) -> str:
    """A short table of a simulate result for the terminal."""
    lines = [
        f"{result['scenario']}: {result['estimator']} at {result['rate_hz']:g} Hz, "
        f"noise {json.dumps(result['noise'])}"
    ]
    metrics = result["metrics"]
    assert isinstance(metrics, dict)
    lines.append(
        f"{'plateau':8s} {'xi':>5s} {'median':>8s} {'p95':>8s} {'obs':>5s} {'valid':>5s} "
        f"{'settle':>7s} {'cover':>6s}"
    )

    def pct(x: object) -> str:
        return "-" if x is None else f"{100 * float(x):.2f}%"

    def sec(x: object) -> str:
        return "-" if x is None else f"{float(x):.3f}"

    for p in metrics["plateaus"]:
        lines.append(
            f"{p['label']:8s} {p['xi']:5.2f} {pct(p['median_err']):>8s} {pct(p['p95_err']):>8s} "
            f"{p['observable_fraction']:5.2f} {p['valid_fraction']:5.2f} "
            f"{sec(p['settling_s']):>7s} "
            f"{pct(p['coverage']):>6s}"
        )
    lines.append(
        f"observable {100 * metrics['observable_fraction']:.1f}% of the time, "
        f"band coverage of valid samples {pct(metrics['coverage'])}"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``estimator-svc``."""
    args = build_parser().parse_args(argv)
    if args.command == "simulate":
        return _run_simulate(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
