"""The MCAP log: channels with schemas, metadata, bounded queue, crash recovery."""

from __future__ import annotations

import contextlib
import errno
import io
import json
import logging
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from estimator_svc.adapters import mcap_log as mlog
from estimator_svc.adapters.mcap_log import TOPICS, recover
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import Service
from sim_ecu.ecu import EcuConfig, SimulatedEcu
from sim_ecu.scenarios import default_sensors, get_scenario

from .conftest import truth_of
from .test_service import ScriptedBus


def _log_cfg(tmp_path: Path, **kw: object) -> dict[str, object]:
    return {"log": {"enabled": True, "directory": str(tmp_path), **kw}}


def test_a_run_logs_every_channel_with_schema_and_metadata(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="estimator_svc")  # as `run --log-level INFO`
    svc = Service(cfg_mod.load(overrides=_log_cfg(tmp_path)), bus=(bus := ScriptedBus()))
    svc.open()
    ecu = SimulatedEcu(EcuConfig(get_scenario("paper"), default_sensors()), truth_of("paper", 1e3))
    n = 500
    for k in range(n):
        for name in ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront"):
            bus.rx.append(ecu.frame(name, k * 1e-3))
        svc.keeper.index = k
        svc.tick(time.monotonic_ns(), 1, k * 1e-3)
    svc.close()
    assert svc.mcap is not None and svc.mcap.dropped == 0
    (path,) = svc.mcap.files
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == set(TOPICS)
        for c in topics.values():
            schema = summary.schemas[c.schema_id]
            assert schema.encoding == "jsonschema" and json.loads(schema.data)["properties"]
        counts = {
            topics_by_id: n_msgs
            for topics_by_id, n_msgs in summary.statistics.channel_message_counts.items()
        }
        by_topic = {summary.channels[cid].topic: cnt for cid, cnt in counts.items()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        first_rx = next(reader.iter_messages(topics=["/can/rx"]))
    assert by_topic["/can/rx"] == 3 * n
    assert by_topic["/inputs"] == n and by_topic["/estimate"] == n
    assert by_topic["/can/tx"] == n + n // 100 + 1  # estimates, status every 100 ms, last status
    assert by_topic["/observer"] == n - 1  # the first period starts the observer
    assert by_topic["/log"] >= 1  # "state running"
    frame = json.loads(first_rx[2].data)
    assert frame["id"] == 0x100 and frame["dlc"] == 8 and len(frame["data"]) == 12
    assert "toml_tables" in meta["config"] and meta["software"]["python"]
    assert all(len(h) == 64 for h in meta["dbc"].values())


def test_a_full_queue_drops_and_counts_instead_of_waiting(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setattr(mlog, "QUEUE_LIMIT", 10)
    cfg = cfg_mod.load(overrides=_log_cfg(tmp_path)).log
    logger = mlog.McapLogger(cfg, {}, 0)  # never started: nothing drains the queue
    for k in range(25):
        logger.record(mlog.LOOP, k, (k, 1.0, 1, 0))
    assert logger.dropped == 15 and len(logger._queue) == 10


RUNNER = """
import sys, time
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import Service
cfg = cfg_mod.load(overrides={"bus": {"interface": "virtual", "channel": "kill"},
                              "loop": {"output_worker": sys.argv[2]},
                              "log": {"enabled": True, "directory": sys.argv[1], "flush_s": 0.5}})
svc = Service(cfg)
svc.open()
print("running", flush=True)
svc.run()
"""


def _kill_9_after(seconds: float, tmp_path: Path, where: str) -> int:
    """Run a logging service in a subprocess, SIGKILL it; the wall-clock time of the kill."""
    proc = subprocess.Popen(
        [sys.executable, "-c", RUNNER, str(tmp_path), where], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "running"
    time.sleep(seconds)
    killed_ns = time.time_ns()
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    return killed_ns


def _last_loop_ns(path: Path) -> int:
    with path.open("rb") as f:
        return max(m.log_time for _, _, m in make_reader(f).iter_messages(topics=["/loop"]))


def test_kill_9_of_the_service_leaves_a_finished_log_when_a_worker_writes_it(
    tmp_path: Path,
) -> None:
    killed_ns = _kill_9_after(2.5, tmp_path, "process")
    (path,) = list(tmp_path.glob("*.mcap"))
    t_end = time.monotonic() + 15
    summary = None
    while summary is None and time.monotonic() < t_end:
        time.sleep(0.1)  # the orphaned worker drains the pipe and writes the index
        with contextlib.suppress(Exception), path.open("rb") as f:
            summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.channels) == len(TOPICS)
    lost_s = (killed_ns - _last_loop_ns(path)) * 1e-9
    # Everything the loop wrote into the pipe reaches the file: what is lost is the killed
    # period and scheduling (0.3 s of slack on a loaded machine).
    assert 0.0 <= lost_s < 0.3, lost_s


def test_kill_9_at_random_moments_loses_at_most_the_last_flush_and_recovers(
    tmp_path: Path,
) -> None:
    # Ten runs killed at random moments, the log written by threads in the killed process
    # (the case where the kill cuts the file: with the worker process it stays whole).
    rng = random.Random(5)
    losses = []
    for run in range(10):
        d = tmp_path / f"run{run}"
        d.mkdir()
        killed_ns = _kill_9_after(rng.uniform(0.6, 2.0), d, "thread")
        (path,) = list(d.glob("*.mcap"))
        out = d / "recovered.mcap"
        counts = recover(path, out)
        assert counts["channels"] == len(TOPICS) and counts["messages"] > 100
        losses.append((killed_ns - _last_loop_ns(out)) * 1e-9)
    # flush_s = 0.5: a chunk closes at least every 0.5 s, plus the writer's 0.1 s cycle and
    # the scheduling of a loaded machine (0.4 s of slack).
    assert all(0.0 <= s < 1.0 for s in losses), losses


class _FillingFile(io.BytesIO):
    """A file on a disk that is full while ``full`` is set."""

    full = False

    def write(self, data: bytes) -> int:  # type: ignore[override]
        if _FillingFile.full:
            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(data)


def test_a_full_disk_drops_log_data_and_logging_resumes_when_space_returns(
    tmp_path: Path, monkeypatch
) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setattr(mlog, "WRITE_INTERVAL_S", 0.01)
    monkeypatch.setattr(mlog, "RETRY_S", 0.05)
    cfg = cfg_mod.load(overrides=_log_cfg(tmp_path, flush_s=0.02)).log
    logger = mlog.McapLogger(cfg, {}, 0)
    files: list[_FillingFile] = []
    logger.opener = lambda path: files.append(_FillingFile()) or files[-1]
    logger.start()
    try:
        for k in range(200):
            logger.record(mlog.LOOP, k, (k, 1.0, 1, 0))
        time.sleep(0.2)
        assert logger.written == 200 and logger.write_errors == 0
        _FillingFile.full = True
        t0 = time.perf_counter()
        for k in range(2000):
            logger.record(mlog.LOOP, k, (k, 1.0, 1, 0))
            time.sleep(0.0001)
        # Recording never waited on the disk: 2000 records in about the sleeps' time.
        assert time.perf_counter() - t0 < 2.0
        assert logger.write_errors >= 1 and logger.dropped > 0
        _FillingFile.full = False
        written = logger.written
        time.sleep(0.2)
        for k in range(100):
            logger.record(mlog.LOOP, k, (k, 1.0, 1, 0))
        time.sleep(0.2)
        assert logger.written >= written + 100 and len(files) >= 2  # a new file, written again
    finally:
        _FillingFile.full = False
        logger.finish()


def test_the_logged_configuration_holds_no_password() -> None:
    from estimator_svc.runtime.service import run_metadata

    cfg = cfg_mod.load(
        overrides={"zenoh": {"config": {"transport/auth/usrpwd/password": "s3cret-pw"}}}
    )
    tables = run_metadata(cfg)["config"]["toml_tables"]
    assert "s3cret-pw" not in tables and "transport/auth/usrpwd/password" in tables


class _Sink(io.RawIOBase):
    """A write-only file that keeps only its length and a hash (so it holds no memory)."""

    def __init__(self) -> None:
        import hashlib

        self.size = 0
        self.sha = hashlib.sha256()

    def writable(self) -> bool:
        return True

    def write(self, b: bytes) -> int:  # type: ignore[override]
        self.sha.update(b)
        self.size += len(b)
        return len(b)

    def tell(self) -> int:
        return self.size


def _chunked_file(pack: bool, chunks: int) -> tuple[str, int]:
    """The SHA-256 of a file of ``chunks`` small chunks on every topic's channel, its chunk
    indexes packed as the logger packs them (after each chunk) or left to mcap; and the
    bytes the writer still holds (tracemalloc) just before ``finish``."""
    import tracemalloc

    from mcap.writer import CompressionType, Writer

    out = _Sink()
    tracemalloc.start()
    w = Writer(out, chunk_size=1 << 20, compression=CompressionType.ZSTD)
    w.start(profile="", library="test")
    ids = [
        w.register_channel(name, "json", w.register_schema(name, "jsonschema", b"{}"))
        for name in TOPICS
    ]
    held = tracemalloc.get_traced_memory()[0]
    for c in range(chunks):
        for k, cid in enumerate(ids):
            t = (c * len(ids) + k) * 1000
            w.add_message(cid, log_time=t, data=b'{"x": %d}' % t, publish_time=t)
        w.flush()  # one chunk, as the logger's flush every flush_s closes one
        if pack:
            mlog._pack_chunk_indexes(w)
    held = tracemalloc.get_traced_memory()[0] - held
    tracemalloc.stop()
    w.finish()
    return out.sha.hexdigest(), held


def test_packed_chunk_indexes_write_the_same_file_in_a_fraction_of_the_memory(
    tmp_path: Path,
) -> None:
    plain, held_plain = _chunked_file(False, 2000)
    packed, held_packed = _chunked_file(True, 2000)
    assert packed == plain  # byte for byte: the summary's chunk index group is the same
    # One packed index of 7 channels is 85 + 7 * 10 bytes; mcap's object with its dict
    # 856 bytes (measured: 155 and 856). A third is a wide margin for allocator rounding,
    # and still fails if mcap renames the list the packing reaches into (nothing packed).
    per_chunk_plain, per_chunk_packed = held_plain / 2000, held_packed / 2000
    assert per_chunk_plain > 800, per_chunk_plain
    assert per_chunk_packed < per_chunk_plain / 3, (per_chunk_packed, per_chunk_plain)

    # The logger packs as it goes: its many-chunk file reads back through the index.
    cfg = cfg_mod.load(overrides=_log_cfg(tmp_path, chunk_kib=1)).log
    logger = mlog.McapLogger(cfg, {}, 0)
    logger.start()
    for k in range(3000):
        logger.record(mlog.LOOP, k * 1_000_000, (k, 1.0, 1, 0))
        if k % 500 == 0:
            time.sleep(2 * mlog.WRITE_INTERVAL_S)  # several writer cycles, each packing
    logger.finish()
    with logger.files[0].open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert len(summary.chunk_indexes) == summary.statistics.chunk_count > 20
        loops = [json.loads(m.data)["index"] for _, _, m in reader.iter_messages(["/loop"])]
    assert loops == list(range(3000))
