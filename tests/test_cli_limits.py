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
