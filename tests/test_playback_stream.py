"""Playback writes its results as they come: a long drive in bounded memory, and Ctrl-C leaves
finished files with what had played."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from estimator_svc.apps.results import LogHistogram, ResultSink, Thinned
from estimator_svc.core.recovery import SurfaceClass
from estimator_svc.runtime.service import ServiceState, TickRecord
from sim_ecu.ecu import EcuConfig, SimulatedEcu
from sim_ecu.scenarios import default_sensors, get_scenario

from .conftest import DEADLINE_S, truth_of
from .test_playback import write_candump

CORNERS = ("FL", "FR", "RL", "RR")


def _rows(k: int) -> list[TickRecord]:
    """One synthetic period of a four-corner car: valid on wet for 3 periods in 4."""
    valid = k % 4 != 0
    xi = 1.5 + 0.1 * math.sin(k * 1e-3)
    return [
        TickRecord(
            k * 1e-3,
            True,
            20.0,
            66.0,
            100.0,
            xi,
            0.9 * xi,
            1.1 * xi,
            0.6,
            valid,
            True,
            SurfaceClass.WET,
            ServiceState.RUNNING,
            1,
            c,
        )
        for c in CORNERS
    ]


def test_a_long_drive_is_written_as_it_plays_in_bounded_memory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(Thinned, "CAP", 1000)  # the plot's trace fills early in this short run
    periods = 24_000  # 96 000 records of a four-corner car
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    kept = [_rows(k) for k in range(1000)]
    per_record = (tracemalloc.get_traced_memory()[0] - base) / (4 * len(kept))
    del kept
    sink = ResultSink(tmp_path, tmp_path / "drive.log", CORNERS)
    for k in range(periods // 4):
        sink.add(_rows(k), k)
    early = tracemalloc.get_traced_memory()[0]
    for k in range(periods // 4, periods):
        sink.add(_rows(k), k)
    late = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    sink.finish()
    # Held in memory: a chunk of records, the plot's thinned trace and the histograms, none of
    # which grows with the drive. Holding the last three quarters' records, as playback did,
    # would add 72 000 records; a quarter of that is a generous bound on what the pending
    # chunk (8192 records at most) and the allocator's slack can add.
    added = 4 * (periods - periods // 4) * per_record
    assert late - early < added / 4, (early, late, added)
    assert all(len(t.rows) <= Thinned.CAP for t in sink.thinned.values())
    with (tmp_path / "estimates.csv").open() as f:
        assert sum(1 for _ in csv.reader(f)) == 1 + 4 * periods  # every record, and the header
    stats = sink.stats["RR"].summary(1e-3)
    assert stats["valid_fraction"] == pytest.approx(0.75)
    # One gap of one period after each valid run of three, from the first valid run on.
    assert stats["validity_gaps"]["count"] == periods // 4 - 1
    assert not list(tmp_path.glob(".*part*"))  # the temporary names are gone


def test_percentiles_from_the_histogram_match_numpys_within_a_bin() -> None:
    rng = np.random.default_rng(3)
    values = np.exp(rng.normal(0.5, 1.0, 20_001))  # xi over two decades
    h = LogHistogram()
    for part in np.array_split(values, 7):
        h.add(part)
    width = 10 ** (1 / LogHistogram.BINS_PER_DECADE) - 1  # a bin's relative width
    for p in (5, 50, 95):
        # Within a bin's width of the exact value: the bins are narrower than the gap
        # between neighbouring samples only in the tails, where one sample's offset adds up to
        # the local spacing (under 1% here at the 5th and 95th percentiles).
        exact = np.percentile(values, p)
        assert abs(h.percentile(p) / exact - 1) < width + 0.01, p
    assert math.isnan(LogHistogram().percentile(50))


def _long_logs(tmp_path: Path, n: int, seconds: float) -> list[Path]:
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(), duration_s=seconds), truth_of("paper", 1e3))
    logs = []
    for i in range(n):
        log = tmp_path / f"drive{i}.log"
        write_candump(log, ecu)
        logs.append(log)
    return logs


def _playing(tmp_path: Path, logs: list[Path], jobs: int) -> tuple[subprocess.Popen[str], Path]:
    """Playback of ``logs`` in a child process, once its first input is being written (its
    temporary estimates file exists); the process and its output folder."""
    cfg = tmp_path / "svc.toml"
    cfg.write_text('[bus]\ninterface = "virtual"\n')
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "estimator_svc", "playback", *map(str, logs)]
        + ["--config", str(cfg), "--out", str(out), "--jobs", str(jobs)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + DEADLINE_S
    while not list(out.glob("drive0/.estimates.*")) and time.monotonic() < deadline:
        time.sleep(0.05)
    return proc, out


@pytest.mark.parametrize("jobs", [1, 2])
def test_ctrl_c_on_playback_finishes_the_files_of_what_had_played(
    tmp_path: Path, jobs: int
) -> None:
    logs = _long_logs(tmp_path, 3, 40.0)  # each plays for several seconds on this host
    proc, out = _playing(tmp_path, logs, jobs)
    time.sleep(0.5)
    assert proc.poll() is None, "playback ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    stdout, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err + stdout
    assert "interrupted" in err
    merged = json.loads((out / "summary.json").read_text())
    assert merged["interrupted"] is True
    assert merged["inputs"] >= 1
    # Each input that started has finished files covering what played; the third input had not
    # started (one or two slots) and is listed as not played.
    (first,) = [r for r in merged["per_input"] if r["input"] == str(logs[0])]
    assert first["interrupted"] is True
    assert 0 < first["duration_s"] < 40.0
    summary = json.loads((out / "drive0" / "summary.json").read_text())
    with (out / "drive0" / "estimates.csv").open() as f:
        rows = list(csv.reader(f))
    assert len(rows) == 1 + summary["periods"]  # one corner: a row a period, none cut short
    assert all(len(r) == len(rows[0]) for r in rows)
    from mcap.reader import make_reader

    with (out / "drive0" / "results.mcap").open("rb") as f:
        assert sum(1 for _ in make_reader(f).iter_messages()) == summary["periods"]
    assert any("drive2.log: not played (interrupted)" in r["error"] for r in merged["failed"])
    assert not list(out.rglob(".*part*"))


def test_a_killed_playback_process_is_one_line_not_a_traceback(tmp_path: Path) -> None:
    logs = _long_logs(tmp_path, 2, 40.0)
    proc, out = _playing(tmp_path, logs, 2)
    # The pool's worker processes are the playback's children (a manager or resource tracker
    # may be one too: the one with the biggest memory plays an input).
    children = subprocess.run(
        ["pgrep", "-P", str(proc.pid)], capture_output=True, text=True
    ).stdout.split()
    assert children, "no worker process"
    rss = {c: int(Path(f"/proc/{c}/statm").read_text().split()[1]) for c in children}
    victim = max(rss, key=lambda c: rss[c])
    os.kill(int(victim), signal.SIGKILL)  # as the OOM killer would
    stdout, err = proc.communicate(timeout=120)
    assert "Traceback" not in err + stdout, err[-2000:]
    assert proc.returncode == 1, err
    assert "a playback process died" in err
    merged = json.loads((out / "summary.json").read_text())
    assert any("a playback process died" in r["error"] for r in merged["failed"])


def test_an_interrupted_service_mcap_is_not_called_different_from_its_log(tmp_path: Path) -> None:
    from estimator_svc.apps.playback import play_one
    from estimator_svc.runtime import config as cfg_mod

    from .test_hostile_logs import _service_mcap

    mcap = tmp_path / "drive.mcap"
    mcap.write_bytes(_service_mcap(tmp_path))
    whole = play_one(mcap, cfg_mod.load(), tmp_path / "whole")
    assert whole["replay_differs_from_log"] == 0  # bit for bit
    # Stopped at the first check (after 256 periods): the rest of the log was never replayed,
    # so it is not compared (nor counted as differing).
    part = play_one(mcap, cfg_mod.load(), tmp_path / "part", stop=lambda: True)
    assert part["interrupted"] is True and part["replay_differs_from_log"] is None
    assert part["periods"] == 256 < whole["periods"]
