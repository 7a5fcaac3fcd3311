"""Playback: the service's own MCAP replays bit for bit; a candump log plays back."""

from __future__ import annotations

import math
from pathlib import Path

import can
import pytest

from estimator_svc.apps.playback import Timeline, compare_with_log, periods_of, replay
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
    # The estimate at the end of the snow plateau (xi 4): its 90% band holds the truth,
    # whichever of the observer and the joint filter published it (coverage on this plateau:
    # 100% for both, `docs/results.md`), and it is within 1.25% of it where valid (the
    # median errors there are 0.3%).
    last = records[-1]
    assert last.xi_lo <= 4.0 <= last.xi_hi, last
    if last.valid:
        assert abs(last.xi - 4.0) < 0.05, last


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


def _stamped(ecu: SimulatedEcu, offsets: list[float]) -> list[can.Message]:
    """The ECU's frames once per offset, each copy stamped from 1.7e9 + offset on."""
    out = []
    for off in offsets:
        for t, _, name in ecu.schedule():
            msg = ecu.frame(name, t)
            msg.timestamp = 1_700_000_000.0 + off + t
            out.append(msg)
    return out


def _write(path: Path, frames: list[can.Message]) -> None:
    """A candump log of the frames with their stamps as they are (python-can's writer holds a
    stamp that goes back at the one before it, so the lines are written here)."""
    with path.open("w") as f:
        for m in frames:
            ident = f"{m.arbitration_id:08X}" if m.is_extended_id else f"{m.arbitration_id:03X}"
            f.write(f"({m.timestamp:.6f}) can0 {ident}#{m.data.hex().upper()}\n")


@pytest.mark.parametrize(
    ("offsets", "outages", "jumps"),
    [
        ([0.0, 3600.0], 1, 0),  # an hour of silence
        ([0.0, -1.7e9], 0, 1),  # a jump back to the epoch
        ([-1.7e9, 0.0], 1, 0),  # stamped from 0, then absolute: 54 years of silence
    ],
)
def test_a_silence_or_a_jump_back_is_an_outage_not_a_period_each(
    tmp_path: Path, offsets: list[float], outages: int, jumps: int
) -> None:
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(), duration_s=1.2), truth_of("paper", 1e3))
    log = tmp_path / "drive.log"
    _write(log, _stamped(ecu, offsets))
    cfg = cfg_mod.load()
    timeline = Timeline()
    periods = list(periods_of(log, cfg.loop.period_s, timeline))
    assert (timeline.outages, timeline.backward_jumps) == (outages, jumps)
    # Each copy is played once, its 1.2 s as 1201 periods, plus the one after the outage;
    # no silent period is yielded.
    assert abs(len(periods) - 2 * 1201) <= 2
    times = [p.now_ns for p in periods]
    assert times == sorted(times)
    restart = max(periods, key=lambda p: p.periods)
    assert restart.periods > cfg.loop.max_catch_up + 1  # the pipeline restarts there
    records = replay(cfg, iter(periods))
    assert len(records) == len(periods)
    assert abs(records[-1].xi - 4.0) < 0.05  # the second copy settles again on snow


def test_frames_out_of_order_are_counted_and_played(tmp_path: Path) -> None:
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(), duration_s=0.5), truth_of("paper", 1e3))
    frames = _stamped(ecu, [0.0])
    # Blocks of 20 frames swapped pairwise: each later block's frames arrive 20 frames early.
    swapped = []
    for k in range(0, len(frames) - 40, 40):
        swapped += frames[k + 20 : k + 40] + frames[k : k + 20]
    log = tmp_path / "drive.log"
    _write(log, swapped)
    timeline = Timeline()
    periods = list(periods_of(log, 1e-3, timeline))
    assert timeline.reordered_frames > 0 and timeline.outages == timeline.backward_jumps == 0
    assert sum(len(p.frames) for p in periods) == len(swapped)


def test_frames_stamped_before_the_epoch_or_past_2255_are_skipped_and_counted(
    tmp_path: Path,
) -> None:
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(), duration_s=0.3), truth_of("paper", 1e3))
    frames = _stamped(ecu, [0.0])
    for k, stamp in ((50, -5.0), (60, 1e12), (70, float("nan"))):
        frames[k].timestamp = stamp  # a damaged log's stamps (a 64-bit ns time ends at 2262)
    log = tmp_path / "drive.csv"
    writer = can.CSVWriter(str(log))
    for m in frames:
        writer.on_message_received(m)
    writer.stop()
    timeline = Timeline()
    periods = list(periods_of(log, 1e-3, timeline))
    # The nan is not even a CSV frame line: skipped as such (line 72: the header, then 70).
    assert timeline.bad_timestamps == 2 and timeline.skipped.lines == 1
    assert timeline.skipped.first_line == 72
    assert timeline.outages == timeline.backward_jumps == 0
    assert sum(len(p.frames) for p in periods) == len(frames) - 3
