"""Command line of the friction estimator service: ``estimator-svc``.

Sub-commands:

* ``simulate``: the plant and the estimator offline, writing ``trace.csv``,
  ``metrics.json`` and the paper's figures;
* ``run``: the service on a CAN bus, from a configuration file;
* ``check-config``: validate a configuration (and its DBC mapping) without starting;
* ``demo``: the simulated ECU and the service on an in-process virtual bus,
  with a live view, a summary and a plot.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from estimator_svc.apps import strict_json
from estimator_svc.console import add_common_options, error_line, parse_args, setup_logging
from estimator_svc.core.design import DesignError, SlidingOutput
from estimator_svc.core.estimator import TESTED_RATES_HZ, EstimatorKind
from estimator_svc.core.model import ModelKind
from estimator_svc.errors import (
    DEBUG_ENV,
    INTERRUPTED,
    UsageError,
    add_debug_option,
    error_boundary,
    number_in,
    out_problem,
)

if TYPE_CHECKING:
    from estimator_svc.adapters.can.mapping import Mapping
    from estimator_svc.core.estimator import Estimator
    from estimator_svc.runtime.config import ServiceConfig


SEED_MAX = 2**32 - 1
RUN_MAX_S = 1e9
"""Longest ``run --duration`` (about 30 years: any finite run)."""
DEMO_MAX_S = 3600.0
"""Longest demo: it keeps the run's truth and estimates in memory for its summary and plot."""


def _refuse_out(path: Path | None, folder: bool) -> bool:
    """Print the problem with an output place, if any; True if there is one."""
    problem = None if path is None else out_problem(path, folder)
    if problem is not None:
        print(f"estimator-svc: {problem}", file=sys.stderr)
    return problem is not None


def _tested_rate(text: str) -> float:
    slow, fast = TESTED_RATES_HZ
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not slow <= value <= fast:
        raise argparse.ArgumentTypeError(
            f"must be in [{slow:g}, {fast:g}] Hz, the rates at which the band is tested, got {text}"
        )
    return value


CONFIG_HELP = (
    "TOML configuration file (default: $ESTIMATOR_SVC_CONFIG, else "
    "/etc/friction-estimator/estimator.toml, else /etc/estimator-svc/estimator.toml)"
)


def _config_path(args: argparse.Namespace) -> Path:
    """The configuration a sub-command reads: ``--config`` (or check-config's positional
    FILE), else the default search (`runtime.config.find_config`)."""
    from estimator_svc.runtime.config import find_config

    given = getattr(args, "config", None)
    positional = getattr(args, "config_file", None)
    if given is not None and positional is not None and given != positional:
        raise UsageError(f"two configurations given: --config {given} and {positional}")
    args.config = find_config(given if given is not None else positional)
    return Path(args.config)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``estimator-svc``."""
    parser = argparse.ArgumentParser(
        prog="estimator-svc", description="Real-time tyre-road friction estimator."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="run the plant and the estimator offline")
    sim.add_argument("--scenario", default="paper", help="built-in driving scenario (sim-ecu list)")
    noise = sim.add_mutually_exclusive_group()
    noise.add_argument(
        "--noise",
        type=number_in(0.0, 0.5),
        metavar="LEVEL",
        help="the paper's uniform multiplicative output noise, e.g. 0.05 for +/-5%%",
    )
    noise.add_argument(
        "--sensor-noise",
        choices=("realistic", "none"),
        help="realistic: Gaussian sensor noise plus DBC quantisation",
    )
    sim.add_argument(
        "--rate-hz",
        type=_tested_rate,
        default=1000.0,
        help="observer rate [Hz], 100 to 1000 (default 1000)",
    )
    sim.add_argument(
        "--estimator",
        default=EstimatorKind.IMPLICIT_STA.value,
        choices=[k.value for k in EstimatorKind],
        help="estimator (default implicit-sta)",
    )
    sim.add_argument(
        "--xi-filter",
        default="joint",
        choices=("observer", "joint"),
        help=(
            "xi from the joint Kalman filter beside the observer (default, as the service "
            "for one corner) or from the observer's recovery alone"
        ),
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
        "--seed",
        type=number_in(0, SEED_MAX, integer=True),
        help="seed of the noise generator (default: the scenario's)",
    )
    sim.add_argument("--out", type=Path, required=True, help="output directory")
    sim.add_argument(
        "--no-figures", action="store_true", help="skip the PNG figures and their extra runs"
    )
    sim.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_service_parsers(sub)
    add_debug_option(parser, sub)
    add_common_options(parser, sub, {"run": "info"})
    return parser


def _add_service_parsers(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    run = sub.add_parser("run", help="run the service on a CAN bus")
    run.add_argument("--config", type=Path, help=CONFIG_HELP)
    run.add_argument(
        "--duration",
        type=number_in(0.0, RUN_MAX_S, lo_open=True),
        help="stop after this many seconds",
    )
    run.add_argument("--stats-out", type=Path, help="write the final counters as JSON here")
    pb = sub.add_parser(
        "playback", help="re-run the estimator over recorded logs (service MCAPs or CAN logs)"
    )
    pb.add_argument("inputs", type=Path, nargs="+", help=".mcap from the service, or .log/.asc/...")
    pb.add_argument("--config", type=Path, help=CONFIG_HELP)
    pb.add_argument("--out", type=Path, required=True, help="output directory")
    pb.add_argument(
        "--jobs",
        type=number_in(0, 1024, integer=True),
        default=0,
        help="parallel processes (default: cores)",
    )
    pb.add_argument(
        "--scheduler", help="Dask scheduler address (tcp://HOST:PORT): run on that cluster"
    )
    stop = pb.add_mutually_exclusive_group()
    stop.add_argument(
        "--keep-going",
        dest="fail_fast",
        action="store_false",
        help="play every input past a bad one (the default)",
    )
    stop.add_argument(
        "--fail-fast",
        dest="fail_fast",
        action="store_true",
        help="start no input after the first bad one",
    )
    pb.set_defaults(fail_fast=False)
    rec = sub.add_parser(
        "mcap-recover", help="rebuild a valid, indexed MCAP from a truncated one (after a crash)"
    )
    rec.add_argument("file", type=Path, help="the truncated MCAP")
    rec.add_argument("--out", type=Path, help="where to write (default: FILE.recovered.mcap)")
    rec.add_argument("--force", action="store_true", help="replace --out if it exists")
    from .can_logs import EXPORT_FORMATS

    exp = sub.add_parser(
        "export", help="write the frames a service MCAP received as a CAN log (blf, asc, candump)"
    )
    exp.add_argument("file", type=Path, help="a service MCAP")
    exp.add_argument(
        "--format", required=True, choices=tuple(EXPORT_FORMATS), help="log is candump's text"
    )
    exp.add_argument("--out", type=Path, help="where to write (default: FILE with the suffix)")
    exp.add_argument("--force", action="store_true", help="replace --out if it exists")
    chk = sub.add_parser("check-config", help="validate a configuration file and its mapping")
    chk.add_argument("--config", type=Path, help=CONFIG_HELP)
    # The older spelling, still read: check-config FILE.
    chk.add_argument("config_file", type=Path, nargs="?", help=argparse.SUPPRESS)
    demo = sub.add_parser(
        "demo", help="simulated ECU and service on an in-process virtual bus (no kernel CAN)"
    )
    demo.add_argument(
        "--scenario", default="paper", help="built-in driving scenario (sim-ecu list)"
    )
    demo.add_argument(
        "--seconds",
        type=number_in(0.0, DEMO_MAX_S, lo_open=True),
        help=f"run length, at most {DEMO_MAX_S:g} s (default: the scenario's)",
    )
    demo.add_argument(
        "--noise",
        default="realistic",
        choices=("none", "paper", "realistic"),
        help="sensor noise of the simulated ECU (default realistic)",
    )
    demo.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory")
    demo.add_argument("--no-live", action="store_true", help="no live view")


def _load_checked(path: Path) -> tuple[ServiceConfig, Mapping, Estimator]:
    """Everything ``run`` checks before it opens anything: the configuration, its mapping onto
    the DBC and the observer's design, so that ``check-config`` refuses what ``run`` would.

    Returns the configuration, the mapping and the built estimator; raises `ConfigError`.
    """
    from estimator_svc.adapters.can.mapping import resolve
    from estimator_svc.runtime.config import ConfigError, load
    from estimator_svc.runtime.service import build_estimator

    cfg = load(path)
    mapping = resolve(cfg.can_spec())
    try:
        est = build_estimator(cfg)
    except DesignError as exc:
        raise ConfigError(
            "vehicle",
            f"no observer design for these parameters ({cfg.estimator.kind.value} at "
            f"loop.period_ms = {cfg.loop.period_ms:g}): {exc}",
        ) from None
    return cfg, mapping, est


def _run_check_config(args: argparse.Namespace) -> int:
    cfg, mapping, _ = _load_checked(args.config)  # a ConfigError goes to the error boundary
    ins = ", ".join(
        f"{b.name}={b.message}.{b.signal.name} [{b.unit or '-'}]" for b in mapping.inputs.values()
    )
    print(f"{args.config}: ok; bus {cfg.bus.interface} {cfg.bus.channel}; inputs {ins}")
    return 0


def _run_service(args: argparse.Namespace) -> int:
    import logging

    import can

    from estimator_svc.adapters.output_worker import WorkerError
    from estimator_svc.runtime.config import ConfigError
    from estimator_svc.runtime.service import Service, apply_realtime

    log = logging.getLogger("estimator_svc")
    if _refuse_out(args.stats_out, folder=False):
        return 2
    cfg, mapping, estimator = _load_checked(args.config)
    try:
        svc = Service(cfg, mapping=mapping, estimator=estimator)
    except DesignError as exc:
        raise ConfigError("vehicle", str(exc)) from None
    svc.install_signal_handlers()
    apply_realtime(cfg.loop.realtime_priority, cfg.loop.cpu_affinity)
    try:
        svc.open()
    except WorkerError as exc:
        error_line(f"estimator-svc: cannot start the log or Zenoh: {exc}")
        svc.close()
        return 1
    except (can.CanError, OSError, ValueError) as exc:
        error_line(f"estimator-svc: cannot open {cfg.bus.interface} {cfg.bus.channel}: {exc}")
        return 1
    est = mapping.estimate
    log.info(
        "running on %s %s: inputs %s; period %g ms; estimate %s every %d period(s)%s",
        cfg.bus.interface,
        cfg.bus.channel,
        ", ".join(f"{m.db.name} (timeout {m.timeout_s * 1e3:g} ms)" for m in mapping.rx.values()),
        cfg.loop.period_ms,
        f"0x{est.frame_id:X}" if est else "none",
        cfg.loop.publish_divisor,
        " (listen-only)" if cfg.bus.listen_only else "",
    )
    summary_ = svc.run(args.duration)
    log.info(
        "stopped: %d estimates, %d frames sent, %d overruns",
        summary_["estimates"],
        summary_["tx"]["sent"],
        summary_["loop"]["overruns"],
    )
    if args.stats_out is not None:
        from estimator_svc.files import atomic_path

        args.stats_out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(args.stats_out) as tmp:
            tmp.write_text(strict_json.dumps(summary_))
    return 0


def _run_playback(args: argparse.Namespace) -> int:

    from .playback import (
        OutputError,
        check_outputs,
        claim_out_dir,
        merge_summaries,
        play_many,
    )
    from .progress import Progress

    _load_checked(args.config)
    missing = [str(p) for p in args.inputs if not p.exists()]
    if missing:
        print(f"estimator-svc: no such input: {', '.join(missing)}", file=sys.stderr)
        return 2
    odd = [str(p) for p in args.inputs if not p.is_file()]
    if odd:
        print(f"estimator-svc: not a file: {', '.join(odd)}", file=sys.stderr)
        return 2
    if _refuse_out(args.out, folder=True):
        return 2
    try:
        check_outputs(args.inputs, args.out)
        claim_out_dir(args.out)
    except OutputError as exc:
        print(f"estimator-svc: {exc}", file=sys.stderr)
        return 2
    jobs = args.jobs or min(len(args.inputs), os.cpu_count() or 1)
    bar = Progress(len(args.inputs), True, "inputs")
    try:
        summaries = play_many(
            args.inputs,
            args.config.resolve(),
            args.out.resolve(),
            jobs,
            progress=bar.advance,
            scheduler=args.scheduler,
            fail_fast=args.fail_fast,
        )
    finally:
        bar.close()
    from estimator_svc.files import atomic_path

    merged = merge_summaries(summaries)
    with atomic_path(args.out / "summary.json") as tmp:
        tmp.write_text(strict_json.dumps(merged))
    for row in merged["failed"]:
        print(f"estimator-svc: {row['error']}", file=sys.stderr)
    if merged["interrupted"]:
        print(
            f"estimator-svc playback: interrupted; what had played is in {args.out}",
            file=sys.stderr,
        )
    print(f"{'input':40s} {'duration':>9s} {'valid':>6s}  surfaces (median xi)")
    for row in merged["per_input"]:
        surf = ", ".join(f"{k} {v:.2f}" for k, v in row["surfaces"].items()) or "-"
        print(
            f"{row['input'][-40:]:40s} {row['duration_s']:8.1f}s "
            f"{100 * row['valid_fraction']:5.1f}%  {surf}"
        )
    print(
        f"{merged['inputs']} inputs, {merged['duration_s']:.1f} s, valid "
        f"{100 * merged['valid_fraction']:.1f}%, {merged['validity_gaps']} validity gaps"
        + (f"; {len(merged['failed'])} failed" if merged["failed"] else "")
    )
    if merged["interrupted"]:
        return INTERRUPTED
    return 1 if merged["failed"] else 0


def _same_file(a: Path, b: Path) -> bool:
    """Whether two paths name one file (links and relative spellings included)."""
    try:
        return a.resolve() == b.resolve() or (b.exists() and a.samefile(b))
    except OSError:
        return False


def _run_mcap_recover(args: argparse.Namespace) -> int:
    from estimator_svc.adapters.mcap_log import RecoverError, recover

    if not args.file.is_file():
        print(f"estimator-svc: no such file: {args.file}", file=sys.stderr)
        return 2
    out = args.out or args.file.with_suffix(".recovered.mcap")
    if _refuse_out(out, folder=False):
        return 2
    if _same_file(args.file, out):
        print(f"estimator-svc: --out {out} is the input file; choose another", file=sys.stderr)
        return 2
    if out.exists() and not args.force:
        print(
            f"estimator-svc: {out} exists; choose another --out, or --force to replace it",
            file=sys.stderr,
        )
        return 2
    try:
        counts = recover(args.file, out)
    except RecoverError as exc:
        print(f"estimator-svc: {exc}", file=sys.stderr)
        return 1
    print(
        f"wrote {out}: {counts['messages']} messages on {counts['channels']} channels, "
        f"{counts['metadata']} metadata records"
    )
    return 0


def _run_export(args: argparse.Namespace) -> int:
    from estimator_svc.adapters.mcap_log import mcap_library

    from .can_logs import EXPORT_FORMATS, export_mcap

    if not args.file.is_file():
        raise UsageError(f"no such file: {args.file}")
    if mcap_library(args.file) is None:
        raise UsageError(f"{args.file} is not an MCAP")
    out = args.out or args.file.with_suffix(EXPORT_FORMATS[args.format])
    if _refuse_out(out, folder=False):
        return 2
    if _same_file(args.file, out):
        raise UsageError(f"--out {out} is the input file; choose another")
    if out.exists() and not args.force:
        raise UsageError(f"{out} exists; choose another --out, or --force to replace it")
    n = export_mcap(args.file, out, args.format)
    print(f"wrote {out}: {n} frames")
    return 0


def _known_scenario(name: str) -> bool:
    """Whether a scenario exists (the simulator is imported only by the commands using it);
    says which do if not."""
    from sim_ecu.scenarios import SCENARIOS

    if name in SCENARIOS:
        return True
    print(
        f"estimator-svc: --scenario: unknown scenario {name!r} (known: "
        f"{', '.join(sorted(SCENARIOS))})",
        file=sys.stderr,
    )
    return False


def _run_demo(args: argparse.Namespace) -> int:
    from sim_ecu.scenarios import NoiseModel

    from .demo import run_demo

    if not _known_scenario(args.scenario) or _refuse_out(args.out, folder=True):
        return 2
    result = run_demo(
        args.scenario, args.seconds, NoiseModel(args.noise), args.out, not args.no_live
    )
    return INTERRUPTED if result["interrupted"] else 0


def _run_simulate(args: argparse.Namespace) -> int:
    from sim_ecu.scenarios import NoiseModel

    from .simulate import SimulateOptions, simulate

    if not _known_scenario(args.scenario) or _refuse_out(args.out, folder=True):
        return 2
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
        xi_filter=args.xi_filter,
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
        f"band coverage of valid samples {pct(metrics['coverage'])}, "
        f"observer settled at {sec(metrics.get('observer_settled_s'))} s"
    )
    return "\n".join(lines)


CONFIGURED = ("run", "playback", "check-config")
"""The sub-commands that read a configuration file."""


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``estimator-svc``."""
    args = parse_args(build_parser(), argv)
    commands = {
        "simulate": _run_simulate,
        "run": _run_service,
        "check-config": _run_check_config,
        "demo": _run_demo,
        "mcap-recover": _run_mcap_recover,
        "playback": _run_playback,
        "export": _run_export,
    }
    if args.debug:  # seen by playback's worker processes too
        os.environ[DEBUG_ENV] = "1"
    setup_logging(args)

    def command() -> int:
        if args.command in CONFIGURED:
            _config_path(args)
        return commands[args.command](args)

    return error_boundary(f"estimator-svc {args.command}", command, args.debug)


if __name__ == "__main__":
    sys.exit(main())
