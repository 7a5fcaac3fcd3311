import csv
import subprocess
import sys
from pathlib import Path

from sim_ecu.cli import TRUTH_COLUMNS


def test_list_and_record(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "sim_ecu.cli", "list"], capture_output=True, text=True, check=True
    )
    for name in ("paper", "hard-braking", "mu-jump", "ice"):
        assert name in res.stdout
    out = tmp_path / "ice.csv"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_ecu.cli",
            "record",
            "--scenario",
            "ice",
            "--rate-hz",
            "100",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    rows = list(csv.reader(out.open()))
    assert tuple(rows[0]) == TRUTH_COLUMNS and len(rows) == 1 + 501
    assert float(rows[-1][TRUTH_COLUMNS.index("xi")]) == 8.0
    bad = subprocess.run(
        [sys.executable, "-m", "sim_ecu.cli", "record", "--scenario", "moon", "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "paper" in bad.stderr


def test_run_sends_and_records_the_truth(tmp_path: Path) -> None:
    # On python-can's virtual bus the ECU has no listener; the run still goes through its
    # real-time loop and writes the truth it used.
    out = tmp_path / "truth.csv"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_ecu.cli",
            "run",
            "--scenario",
            "paper",
            "--interface",
            "virtual",
            "--channel",
            "x",
            "--duration",
            "0.3",
            "--truth",
            str(out),
            "--noise",
            "realistic",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    assert '"VehicleSpeed": 301' in res.stdout
    with out.open() as f:
        rows = list(csv.reader(f))
    assert rows[0][:3] == ["t_s", "t_wall_s", "v_mps"] and len(rows) == 302


def test_run_rejects_bad_fault_options() -> None:
    res = subprocess.run(
        [sys.executable, "-m", "sim_ecu.cli", "run", "--scenario", "paper", "--stuck", "nose:1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 2 and "unknown sensor" in res.stderr
