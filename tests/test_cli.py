"""The command line end to end: files, columns, metrics and errors."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from estimator_svc.apps.simulate import TRACE_COLUMNS


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """``estimator-svc ARGS`` in a child process, its output captured."""
    return subprocess.run(
        [sys.executable, "-m", "estimator_svc", *args],
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_simulate_writes_trace_metrics_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "ice"
    res = run_cli(
        "simulate",
        "--scenario",
        "ice",
        "--sensor-noise",
        "realistic",
        "--out",
        str(out),
        "--no-progress",
    )
    assert res.returncode == 0, res.stderr
    assert "ice" in res.stdout and "median" in res.stdout
    with (out / "trace.csv").open() as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == TRACE_COLUMNS
    assert len(rows) == 1 + 5001  # 5 s at 1 kHz, both ends
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["scenario"] == "ice" and metrics["noise"]["model"] == "realistic"
    assert metrics["metrics"]["plateaus"][0]["label"] == "ice"
    assert "baseline_smo_lpf" in metrics and "paper_noise_metrics" in metrics
    for name in ("fig2_states.png", "fig3_error_f3.png", "fig4_xi.png", "fig5_comparison.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_bad_arguments_fail_with_a_message(tmp_path: Path) -> None:
    res = run_cli("simulate", "--scenario", "moon", "--out", str(tmp_path))
    assert res.returncode == 2 and "moon" in res.stderr
    res = run_cli("simulate", "--noise", "1.5", "--out", str(tmp_path))
    assert res.returncode == 2 and "--noise" in res.stderr
    res = run_cli(
        "simulate",
        "--model",
        "full",
        "--sliding",
        "wheel-speed",
        "--out",
        str(tmp_path),
        "--no-figures",
    )
    assert res.returncode == 2 and "zero" in res.stderr


def test_check_config_accepts_the_defaults_and_names_a_broken_key(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text('[bus]\nchannel = "vcan7"\n')
    res = run_cli("check-config", str(good))
    assert res.returncode == 0, res.stderr
    assert "wheel_speed=WheelSpeedsFront.WheelSpeed_FL [rad/s]" in res.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('[inputs.wheel_speed]\nsignal = "WheelSpeedsFront.WheelSpeed_XX"\n')
    res = run_cli("check-config", str(bad))
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "inputs.wheel_speed.signal" in lines[0]


def test_run_refuses_a_broken_config_before_opening_the_bus(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop]\nperiod_ms = -1\n")
    res = run_cli("run", "--config", str(bad))
    assert res.returncode == 2 and "loop.period_ms" in res.stderr


def test_demo_writes_summary_and_plot(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    res = run_cli("demo", "--seconds", "1.5", "--no-live", "--out", str(out))
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"] == "paper"
    # One estimate frame per wake-up, and every 1 ms period of the 1.5 s run is either a
    # wake-up or a counted overrun (a slow host misses many; none may go unaccounted).
    # Slack: the listener may miss the last frame or two as the run stops. The service runs
    # a little longer than the ECU's 1.5 s, and not longer than the demo took.
    loop = summary["service"]["loop"]
    assert abs(summary["estimate_frames"] - loop["wakeups"]) <= 2
    assert 1500 <= loop["wakeups"] + loop["overruns"] <= 1000 * summary["wall_s"]
    # It ran in real time at all: a loaded 2-core host with a CPU hog on each core still sends
    # well over a hundred (the ECU, service and listener share one interpreter); 1% of the
    # 1500 periods is the floor of "ran at all".
    assert summary["estimate_frames"] > 15
    assert summary["plateaus"][0]["surface"] == "snow"
    assert (out / "xi.png").stat().st_size > 10_000
    assert "median err" in res.stdout


def test_ctrl_c_ends_the_demo_with_a_summary_of_what_ran(tmp_path: Path) -> None:
    import signal

    out = tmp_path / "demo"
    proc = subprocess.Popen(
        [sys.executable, "-m", "estimator_svc", "demo", "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    # The live view's first period line ("t 0.91 s | xi ..."): the service is running on the
    # ECU's frames. Before it, the view may say it is waiting for the first period.
    seen = []
    for line in proc.stdout:
        seen.append(line)
        if line.startswith("t "):
            break
    assert seen and seen[-1].startswith("t "), seen
    proc.send_signal(signal.SIGINT)
    rest, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err + rest
    assert "interrupted: the summary covers the first" in rest
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True
    assert 0.0 < summary["seconds"] < 9.0  # the paper scenario runs 9 s


def test_an_output_place_that_cannot_take_the_results_is_refused_before_the_work(
    tmp_path: Path,
) -> None:
    a_file = tmp_path / "a_file"
    a_file.write_text("mine\n")
    cfg = tmp_path / "svc.toml"
    cfg.write_text('[bus]\ninterface = "virtual"\n')
    cases = [
        (("demo", "--seconds", "0.5", "--no-live", "--out", str(a_file)), "is not a folder"),
        (("simulate", "--no-figures", "--out", str(a_file)), "is not a folder"),
        (("demo", "--seconds", "0.5", "--no-live", "--out", "/proc/x"), "cannot write in /proc"),
        (("mcap-recover", str(a_file), "--out", str(tmp_path)), "is a folder, not a file"),
        (("mcap-recover", str(a_file), "--out", "/proc/x.mcap"), "cannot write in /proc"),
        (("run", "--config", "x.toml", "--stats-out", str(tmp_path)), "is a folder, not a file"),
        (("playback", str(a_file), "--config", str(cfg), "--out", "/proc/x"), "cannot write in"),
        (("playback", str(a_file), "--config", str(cfg), "--out", f"{a_file}/x"), "not a folder"),
    ]
    for argv, reason in cases:
        res = run_cli(*argv)
        assert res.returncode == 2, (argv, res.stderr)
        assert "Traceback" not in res.stderr and reason in res.stderr, (argv, res.stderr)
    res = subprocess.run(
        [sys.executable, "-m", "sim_ecu.cli", "run", "--scenario", "paper"]
        + ["--interface", "virtual", "--truth", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 2 and "is a folder, not a file" in res.stderr, res.stderr
    assert a_file.read_text() == "mine\n"


def test_a_fault_is_one_line_with_status_1_and_its_traceback_only_with_debug(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from estimator_svc.apps import cli

    def broken(args: object) -> int:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(cli, "_run_check_config", broken)
    assert cli.main(["check-config", str(tmp_path / "x.toml")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "No space left on device" in err and "--debug" in err
    for argv in (["--debug", "check-config", "x.toml"], ["check-config", "x.toml", "--debug"]):
        with pytest.raises(OSError, match="No space left"):
            cli.main(argv)


def test_sim_ecu_answers_a_fault_in_one_line_too(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from sim_ecu import cli

    def broken() -> None:
        raise RuntimeError("the plant\nwould not integrate")

    monkeypatch.setattr(cli, "_list", broken)
    assert cli.main(["list"]) == 1
    err = capsys.readouterr().err
    text = "sim-ecu list: RuntimeError: the plant would not integrate (--debug shows where)\n"
    assert err == text
    with pytest.raises(RuntimeError):
        cli.main(["list", "--debug"])
