"""The command-line conventions both tools share: --version, log levels, journald priorities,
the configuration's spelling and search path, shell completion, sim-ecu's bus options."""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from estimator_svc import console
from estimator_svc.apps import cli
from sim_ecu import cli as sim_cli

ROOT = Path(__file__).resolve().parents[1]
VCAN = str(ROOT / "config" / "vcan.toml")
REQUIRED = {
    "simulate": ["--out", "x"],
    "playback": ["a.log", "--out", "x"],
    "mcap-recover": ["a.mcap"],
    "export": ["a.mcap", "--format", "blf"],
    "record": ["--scenario", "paper", "--out", "x.csv"],
    "run": [],
}
"""Arguments each sub-command cannot parse without (run's --scenario is sim-ecu's)."""


@pytest.fixture(autouse=True)
def _root_logger_kept() -> Iterator[None]:
    """The in-process commands here set the root logger up; put it back for other tests."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def _subcommands(parser: argparse.ArgumentParser) -> list[str]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return list(sub.choices)


TOOLS = [("estimator-svc", cli), ("sim-ecu", sim_cli)]
CASES = [(name, mod, cmd) for name, mod in TOOLS for cmd in _subcommands(mod.build_parser())]


def _args(name: str, cmd: str) -> list[str]:
    extra = list(REQUIRED.get(cmd, []))
    if name == "sim-ecu" and cmd == "run":
        extra = ["--scenario", "paper"]
    return [cmd, *extra]


@pytest.mark.parametrize(("name", "mod", "cmd"), CASES)
def test_every_subcommand_answers_version(
    name: str, mod: object, cmd: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        mod.main([cmd, "--version"])  # type: ignore[attr-defined]
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"{name} {console.version()}"


@pytest.mark.parametrize(("name", "mod", "cmd"), CASES)
def test_every_subcommand_takes_a_log_level_in_any_case_and_v_and_q(
    name: str, mod: object, cmd: str
) -> None:
    parser = mod.build_parser()  # type: ignore[attr-defined]
    base = _args(name, cmd)
    for spelling in ("debug", "DEBUG", "Debug"):
        assert console.level_of(parser.parse_args([*base, "--log-level", spelling])) == 10
    # The service logs at info by default, the tools at warning; -v and -q move one step
    # each, before or after the sub-command; an explicit level wins.
    default = logging.INFO if (name, cmd) == ("estimator-svc", "run") else logging.WARNING
    assert console.level_of(parser.parse_args(base)) == default
    assert console.level_of(parser.parse_args([*base, "-v"])) == default - 10
    assert console.level_of(parser.parse_args(["-q", *base])) == default + 10
    assert console.level_of(parser.parse_args([*base, "-vvvv"])) == logging.DEBUG
    assert console.level_of(parser.parse_args([*base, "-v", "--log-level", "error"])) == 40
    with pytest.raises(SystemExit):
        parser.parse_args([*base, "--log-level", "loud"])


def _tool(*argv: str, env: dict[str, str] | None = None, stderr: object = subprocess.PIPE):
    return subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from estimator_svc.apps.cli import main; sys.exit(main(sys.argv[1:]))",
            *argv,
        ],  # fmt: skip
        capture_output=stderr is subprocess.PIPE,
        stderr=None if stderr is subprocess.PIPE else stderr,
        text=True,
        timeout=300,
        env={**os.environ, **(env or {})},
        cwd=ROOT,
    )


def test_a_real_run_at_debug_level_works() -> None:
    res = _tool("check-config", "--config", VCAN, "--log-level", "debug")
    assert res.returncode == 0, res.stderr
    assert "ok; bus" in res.stdout


def test_under_the_journal_each_line_carries_its_priority(tmp_path: Path) -> None:
    err = tmp_path / "stderr"
    with err.open("w") as f:
        st = os.fstat(f.fileno())
        journal = {"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        res = _tool("check-config", "--config", str(tmp_path / "none.toml"), env=journal, stderr=f)
    assert res.returncode == 2
    assert err.read_text().startswith("<3>estimator-svc: config error: cannot read")
    # Elsewhere (another file than the one JOURNAL_STREAM names): no prefix.
    res = _tool("check-config", "--config", str(tmp_path / "none.toml"), env=journal)
    assert res.stderr.startswith("estimator-svc: config error")
    # Log records: the priority of their level on every line.
    fmt = console.JournalFormatter(console.FORMAT)
    rec = logging.LogRecord("x", logging.WARNING, __file__, 1, "one\ntwo", None, None)
    assert fmt.format(rec) == "<4>WARNING x: one\n<4>two"


def test_the_configuration_has_one_spelling_the_old_one_and_a_search_path(
    tmp_path: Path,
) -> None:
    assert _tool("check-config", VCAN).returncode == 0  # the older positional spelling
    assert _tool("check-config", "--config", VCAN).returncode == 0
    both = _tool("check-config", "--config", VCAN, str(tmp_path / "other.toml"))
    assert both.returncode == 2 and "two configurations given" in both.stderr
    found = _tool("check-config", env={"ESTIMATOR_SVC_CONFIG": VCAN})
    assert found.returncode == 0 and found.stdout.startswith(VCAN), found.stderr
    missing = _tool("check-config", env={"ESTIMATOR_SVC_CONFIG": str(tmp_path / "gone.toml")})
    assert missing.returncode == 2
    assert missing.stderr.count("\n") == 1 and "ESTIMATOR_SVC_CONFIG names" in missing.stderr


def test_both_tools_print_a_completion_script(capsys: pytest.CaptureFixture[str]) -> None:
    for _, mod in TOOLS:
        with pytest.raises(SystemExit) as exc:
            mod.main(["--print-completion", "bash"])  # type: ignore[attr-defined]
        assert exc.value.code == 0
        out = capsys.readouterr().out
        assert "complete" in out and "run" in out


def test_sim_ecu_takes_python_cans_bus_options_and_checks_them(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert sim_cli.main(["run", "--scenario", "paper", "-i", "nonexist"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown python-can interface 'nonexist'" in err
    assert sim_cli.main(["run", "--scenario", "paper", "-i", "virtual", "-c", ""]) == 2
    ok = sim_cli.main(
        [
            "run",
            "--scenario",
            "paper",
            "-i",
            "virtual",
            "-c",
            "t",
            "-b",
            "500000",
            "--duration",
            "0.05",
            "-q",
        ]  # fmt: skip
    )
    assert ok == 0
    assert capsys.readouterr().out == ""  # -q: no summary line


def test_a_quiet_run_still_refuses_a_dbc_with_one_frame_id_twice(tmp_path: Path) -> None:
    from estimator_svc.adapters.can.mapping import load_databases
    from estimator_svc.errors import ConfigError

    dbc = tmp_path / "twice.dbc"
    dbc.write_text(
        'VERSION ""\n\nBU_: A\n\nBO_ 256 One: 8 A\n SG_ X : 0|8@1+ (1,0) [0|255] "" A\n\n'
        'BO_ 256 Two: 8 A\n SG_ Y : 0|8@1+ (1,0) [0|255] "" A\n'
    )
    # cantools reports the duplicate as a warning, which is the check: at -qq (errors only)
    # it must still be seen.
    console.setup_logging(cli.build_parser().parse_args(["check-config", "-qq"]))
    assert logging.getLogger().level == logging.ERROR
    with pytest.raises(ConfigError, match="dbc.files"):
        load_databases((dbc,))
