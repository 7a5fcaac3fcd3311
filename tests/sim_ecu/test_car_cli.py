"""``sim-ecu`` with the whole-car scenarios: listing, recording and running them."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

from sim_ecu import cli
from sim_ecu.car_ecu import CAR_TRUTH_FIELDS
from sim_ecu.car_scenarios import CAR_TRUTH_COLUMNS, CarScenario, CarTruth
from tests.conftest import car_test_drive, car_truth_of


def _sim_ecu(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sim_ecu.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_list_shows_the_car_scenarios_with_their_corners() -> None:
    res = _sim_ecu("list")
    assert res.returncode == 0
    for name in ("car-normal", "car-split-mu", "car-hard-braking", "paper"):
        assert name in res.stdout
    assert "xi FL/FR/RL/RR 1/4/1/4" in res.stdout


def test_record_writes_the_per_corner_truth(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The command's own path without the integration: the short test drive stands in.
    def run_car(scenario: CarScenario, rate_hz: float) -> CarTruth:
        assert scenario.name == "car-split-mu" and rate_hz == 1000.0
        return car_test_drive()

    monkeypatch.setattr(cli, "run_car", run_car)
    out = tmp_path / "car.csv"
    assert cli.main(["record", "--scenario", "car-split-mu", "--out", str(out)]) == 0
    rows = list(csv.reader(out.open()))
    assert tuple(rows[0]) == CAR_TRUTH_COLUMNS and len(rows) == 1 + car_test_drive().t_s.size
    assert float(rows[-1][CAR_TRUTH_COLUMNS.index("xi_RR")]) == 4.0


def test_run_sends_every_wheel_and_gnss_and_records_the_truth(tmp_path: Path) -> None:
    car_truth_of("car-hard-braking")  # integrated and cached once, for the ECU process too
    out = tmp_path / "truth.csv"
    res = _sim_ecu(
        "run",
        "--scenario",
        "car-hard-braking",
        "--interface",
        "virtual",
        "--channel",
        "car",
        "--duration",
        "0.3",
        "--gnss",
        "--noise",
        "realistic",
        "--stuck",
        "long-accel:0.1:0.1",
        "--truth",
        str(out),
    )
    assert res.returncode == 0, res.stderr
    for name in ("VehicleSpeed", "WheelSpeedsRear", "BrakeTorqueRear"):
        assert f'"{name}": 301' in res.stdout
    assert '"VehicleMotion": 31' in res.stdout and '"GnssSpeed": 4' in res.stdout
    rows = list(csv.reader(out.open()))
    assert tuple(rows[0]) == CAR_TRUTH_FIELDS and len(rows) == 302


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--scenario", "paper", "--gnss"), "whole-car"),
        (("--scenario", "car-normal", "--noise", "paper"), "paper"),
        (("--scenario", "paper", "--stuck", "gnss-speed:1"), "sends no gnss-speed"),
        (("--scenario", "car-normal", "--cycle-ms", "GnssSpeed=50"), "GnssSpeed"),
        (("--scenario", "car-moon"), "car-normal"),
    ],
)
def test_run_rejects_what_the_scenario_cannot_send(args: tuple[str, ...], message: str) -> None:
    if "car-normal" in args and "car-moon" not in args:
        car_truth_of("car-normal")  # the refusal comes after the (cached) integration
    res = _sim_ecu("run", "--interface", "virtual", "--channel", "x", *args)
    assert res.returncode == 2 and message in res.stderr
