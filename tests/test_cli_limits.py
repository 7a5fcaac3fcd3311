"""Every numeric option is checked at parse time: a value outside its range, nan, inf, a
huge number or text is answered with one line naming the option, and status 2."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from estimator_svc.apps import cli as svc_cli
from sim_ecu import cli as ecu_cli

BAD = ("nan", "inf", "-inf", "1e300", "-1", "ten")
"""Values no numeric option takes (every range here is finite and none reaches -1)."""

SERVICE = [
    (["simulate", "--out", "o"], "--noise"),
    (["simulate", "--out", "o"], "--seed"),
    (["simulate", "--out", "o"], "--rate-hz"),
    (["run", "--config", "c"], "--duration"),
    (["playback", "x", "--config", "c", "--out", "o"], "--jobs"),
    (["demo"], "--seconds"),
]
SIM_ECU = [
    (["record", "--scenario", "paper", "--out", "o.csv"], "--rate-hz"),
    (["run", "--scenario", "paper"], "--noise-level"),
    (["run", "--scenario", "paper"], "--seed"),
    (["run", "--scenario", "paper"], "--duration"),
    (["run", "--scenario", "paper"], "--all-cycles-ms"),
    (["run", "--scenario", "paper"], "--jitter-ms"),
    (["run", "--scenario", "paper"], "--drop"),
    (["run", "--scenario", "paper"], "--brake-gain"),
    (["run", "--scenario", "paper"], "--start-delay"),
]


def _one_line_refusal(err: str, option: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err
    assert f"argument {option}:" in lines[-1], err


def _service(argv: list[str]) -> object:
    return svc_cli.build_parser().parse_args(argv)


CASES = [(_service, a, o) for a, o in SERVICE] + [(ecu_cli.main, a, o) for a, o in SIM_ECU]


@pytest.mark.parametrize("value", BAD)
@pytest.mark.parametrize(("entry", "argv", "option"), CASES)
def test_a_bad_number_is_refused_in_one_line(
    entry: Callable[[list[str]], object],
    argv: list[str],
    option: str,
    value: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit) as exc:
        entry([*argv, option, value])
    assert exc.value.code == 2
    _one_line_refusal(capsys.readouterr().err, option)


@pytest.mark.parametrize(
    ("argv", "dest", "value"),
    [
        (["demo", "--seconds"], "seconds", 3600.0),
        (["simulate", "--out", "o", "--rate-hz"], "rate_hz", 100.0),
        (["simulate", "--out", "o", "--noise"], "noise", 0.0),
        (["playback", "x", "--config", "c", "--out", "o", "--jobs"], "jobs", 1024),
    ],
)
def test_the_ends_of_a_range_are_taken(argv: list[str], dest: str, value: float) -> None:
    # Each value differs from the option's default, so the one read is the one given (the
    # upper rate end, 1000 Hz, is the default and is taken by every other test).
    args = svc_cli.build_parser().parse_args([*argv, str(value)])
    assert getattr(args, dest) == value


EDGES = ("0", "-0.5", "-1", "nan", "inf", "-inf", "1e300", "1e-300", "")
"""Values at and past every limit an option can have."""


def _options(parser: object) -> list[tuple[str, str, object]]:
    """(sub-command, option, its argparse type) of every option that converts its text."""
    import argparse
    from pathlib import Path

    assert isinstance(parser, argparse.ArgumentParser)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = []
    for name, cmd in sub.choices.items():
        for action in cmd._actions:
            if action.option_strings and action.type not in (None, str, Path):
                out.append((name, action.option_strings[-1], action.type))
    return out


ALL_OPTIONS = [("estimator-svc", *o) for o in _options(svc_cli.build_parser())] + [
    ("sim-ecu", *o) for o in _options(ecu_cli.build_parser())
]


WINDOWED = ("--stuck", "--corrupt", "--pause")
"""Options holding a START[:DURATION] window, whose DURATION, left open, is infinite."""


def _finite(value: object, windowed: bool) -> bool:
    """Whether every number in a converted option value is finite and sane (a window's
    duration may be open: inf)."""
    import math

    if isinstance(value, tuple):
        if windowed and len(value) == 2 and all(isinstance(x, float) for x in value):
            start, duration = value
            return math.isfinite(start) and start >= 0 and duration > 0
        return all(_finite(v, windowed) for v in value)
    if isinstance(value, float | int):
        return math.isfinite(value) and abs(value) < 1e12
    return True


@pytest.mark.parametrize(("prog", "command", "option", "convert"), ALL_OPTIONS)
def test_every_option_at_its_limits_is_taken_finite_or_refused_in_one_line(
    prog: str, command: str, option: str, convert: Callable[[str], object]
) -> None:
    import argparse

    # Every option of every sub-command that converts its value, found from the parsers
    # themselves (a new one is checked without being listed), with each edge value alone, and
    # in each place of a window or a MESSAGE=MS.
    places = ("{}", "{}:1", "1:{}", "wheel_speed:{}", "wheel_speed:1:{}", "WheelSpeed={}")
    places += ("wheel_speed:invalid:{}", "wheel_speed:invalid:1:{}")
    for edge in EDGES:
        for text in (p.format(edge) for p in places):
            try:
                value = convert(text)
            except (argparse.ArgumentTypeError, ValueError, TypeError) as exc:
                # argparse answers these in one line naming the option.
                assert "\n" not in str(exc), (option, text)
                continue
            assert _finite(value, option in WINDOWED), (option, text, value)
