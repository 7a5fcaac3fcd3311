"""Playback: the service's own MCAP replays bit for bit; a candump log plays back."""

from __future__ import annotations

import math
from pathlib import Path

import can

from estimator_svc.apps.playback import compare_with_log, periods_of, replay
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import Service
from sim_ecu.ecu import EcuConfig, SimulatedEcu
from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario
from sim_ecu.scheduled_bus import ScheduledBus, frame_table

from .conftest import truth_of


def write_candump(path: Path, ecu: SimulatedEcu) -> None:
    """The ECU's frames of one run as a candump log, stamped from 2023-11-14 on."""
    with can.CanutilsLogWriter(str(path), channel="can0") as w:
        for t, _, name in ecu.schedule():
            msg = ecu.frame(name, t)
            msg.timestamp = 1_700_000_000.0 + t
            w.on_message_received(msg)


def _playback_cli(tmp_path: Path, names: list[str], seconds: float, *extra: str) -> Path:
    """Write one ECU drive as candump logs under ``names`` and play them back with the CLI;
    the output folder."""
    import subprocess
    import sys

    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(), duration_s=seconds), truth_of("paper", 1e3))
    logs = [tmp_path / name for name in names]
    for log in logs:
        write_candump(log, ecu)
    cfg_path = tmp_path / "svc.toml"
    cfg_path.write_text('[bus]\ninterface = "virtual"\n')
    out = tmp_path / "out"
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "estimator_svc",
            "playback",
            *map(str, logs),
            "--config",
            str(cfg_path),
            "--out",
            str(out),
            *extra,
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr
    return out


def test_the_service_mcap_replays_bit_for_bit(tmp_path: Path) -> None:
    cfg = cfg_mod.load(overrides={"log": {"enabled": True, "directory": str(tmp_path)}})
    svc = Service(cfg)
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(NoiseModel.REALISTIC)), truth_of("paper", 1e3))
    # In real time, with the wake-up jitter, missed periods and catch-up steps of a real run.
    svc.bus = ScheduledBus(frame_table(ecu, svc.mapping.can_filters()), skew=1e-3)
    svc.run(2.0)
    assert svc.mcap is not None and svc.mcap.dropped == 0
    (path,) = svc.mcap.files
    records = replay(cfg, periods_of(path, cfg.loop.period_s))
    # One record per wake-up; every period of the 2 s is either one or counted as missed
    # (a slow host misses many: the check is that none goes unaccounted). The run ends at
    # the first wake-up at or past period 2000, so it may overshoot by the longest late
    # wake-up, in periods.
    loop = svc.summary()["loop"]
    assert len(records) == loop["wakeups"]
    overshoot = loop["lateness_max_us"] / 1000.0 + 1
    assert 2000 <= loop["wakeups"] + loop["overruns"] <= 2000 + overshoot
    assert len(records) > 200  # enough periods to compare (a tenth of them)
    assert compare_with_log(path, records) == 0
    assert abs(records[-1].xi - 4.0) < 0.05


def test_a_candump_log_plays_back(tmp_path: Path) -> None:
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(), duration_s=1.5), truth_of("paper", 1e3))
    log = tmp_path / "drive.log"
    write_candump(log, ecu)
    cfg = cfg_mod.load()
    records = replay(cfg, periods_of(log, cfg.loop.period_s))
    assert abs(len(records) - 1501) <= 1
    valid = [r for r in records if r.valid]
    assert valid and all(math.isfinite(r.xi) for r in valid)
    assert abs(records[-1].xi - 4.0) < 0.05


def test_playback_cli_plays_many_inputs_in_parallel(tmp_path: Path) -> None:
    import json

    _playback_cli(tmp_path, ["drive.log", "drive2.log"], 1.0, "--jobs", "2")
    summary = json.loads((tmp_path / "out" / "drive" / "summary.json").read_text())
    assert summary["periods"] >= 1000 and summary["valid_fraction"] > 0.5
    assert summary["per_surface"]["snow"]["xi"]["median"] > 3.8
    rows = (tmp_path / "out" / "drive" / "estimates.csv").read_text().splitlines()
    assert rows[0].startswith("t_s,") and len(rows) == summary["periods"] + 1
    assert (tmp_path / "out" / "drive2" / "report.png").stat().st_size > 10_000
    merged = json.loads((tmp_path / "out" / "summary.json").read_text())
    # The two inputs are the same drive: the merged totals are twice one.
    assert merged["inputs"] == 2 and merged["duration_s"] == 2 * summary["duration_s"]
    assert merged["valid_fraction"] == summary["valid_fraction"]


def test_playback_on_a_dask_cluster(tmp_path: Path) -> None:
    import json

    from distributed import LocalCluster

    names = [f"car{i}.log" for i in range(3)]
    with LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
    ) as cluster:
        _playback_cli(tmp_path, names, 0.6, "--scheduler", cluster.scheduler_address)
    logs = [tmp_path / n for n in names]
    merged = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert merged["inputs"] == 3
    assert [r["input"] for r in merged["per_input"]] == [str(p) for p in logs]  # input order
    for i in range(3):
        assert (tmp_path / "out" / f"car{i}" / "estimates.csv").exists()


def test_playback_scores_against_a_recorded_truth(tmp_path: Path) -> None:
    from estimator_svc.apps.playback import play_one
    from sim_ecu.truth_log import write_truth

    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(), duration_s=2.0), truth_of("paper", 1e3))
    ecu.t0_wall_ns = 1_700_000_000 * 10**9  # the log's frames are stamped from this instant
    log = tmp_path / "drive.log"
    write_candump(log, ecu)
    write_truth(tmp_path / "drive.truth.mcap", ecu)
    summary = play_one(log, cfg_mod.load(), tmp_path / "out")
    acc = summary["accuracy"]
    assert acc["scenario"] == "paper"
    (snow,) = acc["plateaus"]
    # The same samples as offline: snow converges to a median error far below 1%.
    assert snow["label"] == "snow" and snow["median_err"] < 0.01 and snow["valid_fraction"] > 0.5
    from mcap.reader import make_reader

    with (tmp_path / "out" / "results.mcap").open("rb") as f:
        msgs = list(make_reader(f).iter_messages())
    assert len(msgs) == summary["periods"]
    assert msgs[0][2].log_time == 1_700_000_000 * 10**9  # at the recording's own times
