"""Command line of the simulated ECU: ``sim-ecu``.

Sub-commands:

* ``list``: the built-in scenarios, one line each: the one-corner ones, then the
  whole-car ones (``car-...``);
* ``record``: run the plant through a scenario and write its ground truth as CSV,
  for scoring an estimator run (one corner: states, brake torque command and
  actuator output, xi, f3, mu, friction force; a whole car: the vehicle's speed,
  acceleration, grade, commands, engine torque and gear, and each corner's states,
  xi, loads, forces, mu, torques and slip);
* ``run``: send the scenario's sensor frames on a CAN bus in real time, with
  optional faults, and record the ground truth it used (CSV or MCAP). A whole
  car sends every wheel and, with ``--gnss``, a GNSS speed.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from estimator_svc.console import add_common_options, parse_args, setup_logging
from estimator_svc.errors import add_debug_option, error_boundary, number_in, out_problem
from estimator_svc.files import atomic_path

from .car_scenarios import (
    CAR_SCENARIOS,
    CAR_TRUTH_COLUMNS,
    CarScenario,
    CarTruth,
    car_truth_table,
    run_car,
)
from .scenarios import (
    SCENARIOS,
    TRUTH_COLUMNS,
    NoiseModel,
    Scenario,
    Truth,
    default_sensors,
    run_plant,
)

if TYPE_CHECKING:
    # The ECUs import python-can; only ``run`` needs them.
    from .car_ecu import CarEcu
    from .ecu import Faults, SimulatedEcu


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


def write_car_truth_csv(path: Path, truth: CarTruth) -> None:
    """Write a whole car's ground truth as CSV with a header row (`CAR_TRUTH_COLUMNS`)."""
    np.savetxt(
        path,
        car_truth_table(truth),
        delimiter=",",
        header=",".join(CAR_TRUTH_COLUMNS),
        comments="",
        fmt="%.9g",
    )


def lookup_scenario(name: str) -> Scenario | CarScenario:
    """A built-in scenario, one-corner or whole-car, by name."""
    if name in SCENARIOS:
        return SCENARIOS[name]
    if name in CAR_SCENARIOS:
        return CAR_SCENARIOS[name]
    known = ", ".join([*SCENARIOS, *CAR_SCENARIOS])
    raise ValueError(f"unknown scenario {name!r}; known: {known}")


def _xi_text(xi: tuple[float, ...]) -> str:
    if len(set(xi)) == 1:
        return f"xi {xi[0]:g}"
    return "xi FL/FR/RL/RR " + "/".join(f"{x:g}" for x in xi)


def _list() -> None:
    width = max(map(len, [*SCENARIOS, *CAR_SCENARIOS]))
    for name, sc in SCENARIOS.items():
        surfaces = " -> ".join(f"{seg.label} (xi {seg.xi:g})" for seg in sc.road)
        print(f"{name:{width}s} {sc.duration_s:5.1f} s  {surfaces}\n{'':{width}s} {sc.description}")
    for name, car in CAR_SCENARIOS.items():
        surfaces = " -> ".join(f"{seg.label} ({_xi_text(seg.xi)})" for seg in car.road)
        print(
            f"{name:{width}s} {car.duration_s:5.1f} s  {surfaces}\n{'':{width}s} {car.description}"
        )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``sim-ecu``."""
    parser = argparse.ArgumentParser(
        prog="sim-ecu", description="Simulated vehicle ECU for the friction estimator."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list the built-in scenarios")
    rec = sub.add_parser("record", help="write a scenario's ground truth as CSV")
    rec.add_argument("--scenario", required=True, help="scenario name (see 'sim-ecu list')")
    rec.add_argument(
        "--rate-hz",
        type=number_in(0.0, 100_000.0, lo_open=True),
        default=1000.0,
        help="sample rate of the trajectory [Hz]",
    )
    rec.add_argument("--out", type=Path, required=True, help="CSV file to write")
    _add_run_parser(sub)
    add_debug_option(parser, sub)
    add_common_options(parser, sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``sim-ecu``."""
    args = parse_args(build_parser(), argv)
    setup_logging(args)
    return error_boundary(f"sim-ecu {args.command}", lambda: _command(args), args.debug)


def _command(args: argparse.Namespace) -> int:
    if args.command == "run":
        return _run(args)
    if args.command == "list":
        _list()
        return 0
    try:
        scenario = lookup_scenario(args.scenario)
    except ValueError as exc:
        print(f"sim-ecu: {exc}", file=sys.stderr)
        return 2
    problem = out_problem(args.out, folder=False)
    if problem is not None:
        print(f"sim-ecu: {problem}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out) as tmp:
        if isinstance(scenario, CarScenario):
            car_truth = run_car(scenario, args.rate_hz)
            write_car_truth_csv(tmp, car_truth)
            samples = car_truth.t_s.size
        else:
            truth = run_plant(scenario, args.rate_hz)
            write_truth_csv(tmp, truth)
            samples = truth.t_s.size
    print(f"wrote {samples} samples of {scenario.name} to {args.out}")
    return 0


MAX_CYCLE_MS = 60_000.0
"""Longest cycle time a message may be given [ms] (a minute: beyond any input's timeout)."""


def _window(text: str) -> tuple[float, float]:
    start, _, dur = text.partition(":")
    try:
        a, b = float(start), float(dur) if dur else float("inf")
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START[:DURATION] in s, got {text!r}") from None
    if not (math.isfinite(a) and a >= 0 and b > 0):  # an open-ended DURATION may be inf
        raise argparse.ArgumentTypeError(f"need a finite START >= 0 and DURATION > 0, got {text!r}")
    return a, b


def _stuck(text: str) -> tuple[str, tuple[float, float]]:
    sensor, _, rest = text.partition(":")
    return sensor, _window(rest)


def _corrupt(text: str) -> tuple[str, str, tuple[float, float]]:
    sensor, _, rest = text.partition(":")
    kind, _, window = rest.partition(":")
    return sensor, kind, _window(window)


def _cycle(text: str) -> tuple[str, float]:
    name, eq, ms = text.partition("=")
    try:
        value = float(ms)
    except ValueError:
        value = -1.0
    if not eq or not 0 < value <= MAX_CYCLE_MS:
        raise argparse.ArgumentTypeError(
            f"expected MESSAGE=MS with MS in (0, {MAX_CYCLE_MS:g}], got {text!r}"
        )
    return name, value * 1e-3


def _add_run_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from .car_ecu import CAR_MESSAGES, GNSS_MESSAGE
    from .ecu import CAR_ONLY_SENSORS, DEFAULT_BRAKE_GAIN_NM_PER_BAR, PLANT_MESSAGES, SENSORS

    car_only = [m for m in (*CAR_MESSAGES, GNSS_MESSAGE) if m not in PLANT_MESSAGES]

    run = sub.add_parser(
        "run",
        help="send a scenario's sensor frames on a CAN bus in real time",
        description=(
            "Integrate the scenario's plant (cached after the first run) and send its sensor "
            "frames at the DBC cycle times, with counters and checksums, optionally with faults."
        ),
    )
    run.add_argument("--scenario", required=True, help="scenario name (see 'sim-ecu list')")
    # The bus options of python-can's own tools (can.logger, can.player).
    run.add_argument(
        "-i", "--interface", default="socketcan", help="python-can interface (default socketcan)"
    )
    run.add_argument("-c", "--channel", default="vcan0", help="python-can channel (default vcan0)")
    run.add_argument(
        "-b", "--bitrate", type=number_in(1, 8_000_000, integer=True), help="bitrate [bit/s]"
    )
    run.add_argument(
        "--noise",
        choices=[m.value for m in NoiseModel],
        default="none",
        help="sensor noise model (default none; frames are quantised by the DBC anyway)",
    )
    run.add_argument(
        "--noise-level", type=number_in(0.0, 0.5), default=0.05, help="level of --noise paper"
    )
    run.add_argument(
        "--seed", type=number_in(0, 2**32 - 1, integer=True), default=1, help="sensor noise seed"
    )
    run.add_argument(
        "--corner",
        default="FL",
        help=(
            "corner the plant is (FL, FR, RL, RR); for a whole car, the corner a wheel-speed "
            "or brake-torque fault hits"
        ),
    )
    run.add_argument(
        "--duration",
        type=number_in(0.0, 1e9, lo_open=True),
        help="run length [s]; repeats the scenario",
    )
    run.add_argument(
        "--cycle-ms",
        type=_cycle,
        action="append",
        default=[],
        metavar="MESSAGE=MS",
        help=(
            f"cycle time of one message (of {', '.join(PLANT_MESSAGES)}; a whole car also "
            f"{', '.join(car_only)})"
        ),
    )
    run.add_argument(
        "--all-cycles-ms",
        type=number_in(0.1, MAX_CYCLE_MS),
        help="cycle time of every plant message [ms]",
    )
    run.add_argument(
        "--gnss",
        action="store_true",
        help="a whole car also sends its GNSS speed (10 Hz, 100 ms old)",
    )
    run.add_argument(
        "--jitter-ms",
        type=number_in(0.0, 1000.0),
        default=0.0,
        help="delay frames by U(0, J) ms",
    )
    run.add_argument(
        "--drop", type=number_in(0.0, 1.0), default=0.0, help="drop frames with probability P"
    )
    run.add_argument(
        "--stuck",
        type=_stuck,
        action="append",
        default=[],
        metavar="SENSOR:START[:DURATION]",
        help=(
            f"freeze a sensor ({', '.join(SENSORS)}; a whole car also "
            f"{', '.join(CAR_ONLY_SENSORS)})"
        ),
    )
    run.add_argument(
        "--corrupt",
        type=_corrupt,
        action="append",
        default=[],
        metavar="SENSOR:KIND:START[:DURATION]",
        help="send a sensor as KIND = invalid (GenSigInvalidValue) or out-of-range",
    )
    run.add_argument(
        "--pause",
        type=_window,
        action="append",
        default=[],
        metavar="START[:DURATION]",
        help="send nothing for a while (s of scenario time)",
    )
    run.add_argument(
        "--brake-gain",
        type=number_in(0.0, 10_000.0, lo_open=True),
        default=DEFAULT_BRAKE_GAIN_NM_PER_BAR,
        help="brake torque per bar for the BrakePressure frame [N m/bar]",
    )
    run.add_argument("--truth", type=Path, help="write the ground truth used (.csv or .mcap)")
    run.add_argument(
        "--start-delay",
        type=number_in(0.0, 3600.0),
        default=0.0,
        help="wait before sending [s]",
    )


def _faults(args: argparse.Namespace) -> Faults:
    from .ecu import Faults, Window

    return Faults(
        jitter_s=args.jitter_ms * 1e-3,
        drop_probability=args.drop,
        stuck=tuple((s, Window(*w)) for s, w in args.stuck),
        pauses=tuple(Window(*w) for w in args.pause),
        corrupt=tuple((s, k, Window(*w)) for s, k, w in args.corrupt),
        seed=args.seed + 1000,
    )


def _cycles(args: argparse.Namespace, messages: tuple[str, ...]) -> dict[str, float]:
    cycles = dict(args.cycle_ms)
    if args.all_cycles_ms is not None:
        cycles = {name: args.all_cycles_ms * 1e-3 for name in messages} | cycles
    return cycles


def _corner_ecu(args: argparse.Namespace, scenario: Scenario) -> SimulatedEcu:
    from .ecu import PLANT_MESSAGES, EcuConfig, SimulatedEcu, cached_truth

    if args.gnss:
        raise ValueError(f"--gnss needs a whole-car scenario; {scenario.name} is one corner")
    sensors = default_sensors(NoiseModel(args.noise), args.seed)
    if sensors.model is NoiseModel.PAPER:
        from dataclasses import replace

        sensors = replace(sensors, level=args.noise_level)
    cfg = EcuConfig(
        scenario=scenario,
        sensors=sensors,
        corner=args.corner,
        duration_s=args.duration,
        cycle_s=_cycles(args, PLANT_MESSAGES),
        brake_gain_nm_per_bar=args.brake_gain,
        faults=_faults(args),
    )
    return SimulatedEcu(cfg, cached_truth(scenario))


def _car_ecu(args: argparse.Namespace, scenario: CarScenario) -> CarEcu:
    from .car_ecu import CAR_MESSAGES, GNSS_MESSAGE, CarEcu, CarEcuConfig, cached_car_truth
    from .car_sensors import default_car_sensors

    messages = CAR_MESSAGES + ((GNSS_MESSAGE,) if args.gnss else ())
    cfg = CarEcuConfig(
        scenario=scenario,
        sensors=default_car_sensors(NoiseModel(args.noise), args.seed),
        gnss=args.gnss,
        corner=args.corner,
        duration_s=args.duration,
        cycle_s=_cycles(args, messages),
        brake_gain_nm_per_bar=args.brake_gain,
        faults=_faults(args),
    )
    return CarEcu(cfg, cached_car_truth(scenario))


def _run(args: argparse.Namespace) -> int:
    import can
    import can.interfaces

    from .truth_log import write_truth

    ecu: SimulatedEcu | CarEcu
    problem = None if args.truth is None else out_problem(args.truth, folder=False)
    if problem is not None:
        print(f"sim-ecu: {problem}", file=sys.stderr)
        return 2
    try:
        scenario = lookup_scenario(args.scenario)
        if isinstance(scenario, CarScenario):
            ecu = _car_ecu(args, scenario)
        else:
            ecu = _corner_ecu(args, scenario)
    except ValueError as exc:
        print(f"sim-ecu: {exc}", file=sys.stderr)
        return 2
    if args.interface not in can.interfaces.VALID_INTERFACES:
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        print(
            f"sim-ecu: unknown python-can interface {args.interface!r} (known: {known})",
            file=sys.stderr,
        )
        return 2
    if not args.channel:
        print("sim-ecu: --channel must not be empty", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    extra = {} if args.bitrate is None else {"bitrate": args.bitrate}
    try:
        bus = can.Bus(
            interface=args.interface,
            channel=args.channel,
            receive_own_messages=False,
            ignore_config=True,
            **extra,
        )
    except (can.CanError, OSError, ValueError, NotImplementedError, ImportError) as exc:
        print(f"sim-ecu: cannot open {args.interface} {args.channel}: {exc}", file=sys.stderr)
        return 1
    try:
        if args.start_delay > 0:
            stop.wait(args.start_delay)
        stats = ecu.run(bus, stop)
    finally:
        bus.shutdown()
    if args.truth is not None:
        write_truth(args.truth, ecu)
    if not args.quiet:  # -q: no summary line either
        print(
            json.dumps(
                {
                    "sent": stats.sent,
                    "dropped": stats.dropped,
                    "paused": stats.paused,
                    "send_errors": stats.send_errors,
                }
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
