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
