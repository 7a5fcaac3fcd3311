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
import threading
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

from .conftest import DEADLINE_S, returns, truth_of, wait_for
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
import sys
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import Service
cfg = cfg_mod.load(overrides={"bus": {"interface": "virtual", "channel": "kill"},
                              "loop": {"output_worker": "thread"},
                              "log": {"enabled": True, "directory": sys.argv[1], "flush_s": 0.5}})
svc = Service(cfg)
svc.open()
print("running", flush=True)
svc.run()
"""

KILLED_AFTER_A_HAND_OVER = """
import json, os, signal, sys
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.adapters import mcap_log as mlog
from estimator_svc.adapters.output_worker import PUB_ESTIMATE
from estimator_svc.runtime.service import Service
cfg = cfg_mod.load(overrides={"bus": {"interface": "virtual", "channel": "kill"},
                              "loop": {"output_worker": "process"},
                              "log": {"enabled": True, "directory": sys.argv[1], "flush_s": 0.5}})
svc = Service(cfg)
worker, periods = svc.worker, int(sys.argv[2])
put, flush = worker.put, worker.flush
handed = {"records": 0, "loops": 0, "last_loop": -1}

def counted_put(kind, t_ns, values):
    if kind < PUB_ESTIMATE:
        handed["records"] += 1
    if kind == mlog.LOOP:
        handed["loops"] += 1
        handed["last_loop"] = values[0]
    put(kind, t_ns, values)

def flush_then_die():
    flush()
    # Everything put so far is in the pipe once nothing waits in the loop's buffer.
    if handed["loops"] >= periods and not worker._pending:
        handed["lost"] = worker.lost_log
        print(json.dumps(handed), flush=True)
        os.kill(os.getpid(), signal.SIGKILL)

worker.put, worker.flush = counted_put, flush_then_die
svc.run()
"""


def complete_messages(data: bytes) -> list[tuple[str, bytes]]:
    """(topic, data) of the messages in an MCAP's complete records, in file order: what a
    crash leaves readable of a file cut (or still being written) after ``data``."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    topics: dict[int, str] = {}
    out = []
    with contextlib.suppress(Exception):  # the incomplete tail ends the reading
        for rec in StreamReader(io.BytesIO(data), skip_magic=False).records:
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                out.append((topics[rec.channel_id], rec.data))
    return out


def _loop_indices(messages: list[tuple[str, bytes]]) -> list[int]:
    return [json.loads(data)["index"] for topic, data in messages if topic == "/loop"]


def test_kill_9_of_the_service_leaves_a_finished_log_of_all_it_handed_to_the_worker(
    tmp_path: Path,
) -> None:
    # The service kills itself right after a period's hand-over (1000 periods in), so the
    # records it handed over are known exactly; the orphaned worker must write all of them.
    proc = subprocess.run(
        [sys.executable, "-c", KILLED_AFTER_A_HAND_OVER, str(tmp_path), "1000"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    handed = json.loads(proc.stdout.splitlines()[-1])
    assert handed["lost"] == 0 and handed["loops"] >= 1000, handed
    (path,) = list(tmp_path.glob("*.mcap"))
    summary = None

    def finished() -> bool:  # the worker drains the pipe and writes the index
        nonlocal summary
        with contextlib.suppress(Exception), path.open("rb") as f:
            summary = make_reader(f).get_summary()
        return summary is not None

    wait_for(finished, "the worker finishes the file")
    assert summary is not None and summary.statistics is not None
    assert len(summary.channels) == len(TOPICS)
    assert summary.statistics.message_count == handed["records"]
    with path.open("rb") as f:
        loops = [json.loads(m.data)["index"] for _, _, m in make_reader(f).iter_messages(["/loop"])]
    assert len(loops) == handed["loops"] and loops[-1] == handed["last_loop"]


def test_kill_9_at_random_moments_keeps_what_reached_the_disk_and_recovers(
    tmp_path: Path,
) -> None:
    # Ten runs killed at random moments, the log written by threads in the killed process
    # (the case where the kill cuts the file: with the worker process it stays whole). How
    # much a kill loses in seconds is a figure of the machine: bench/kill_loss.py; the
    # bound in records is test_a_crash_loses_at_most_the_records_since_the_last_flush.
    rng = random.Random(5)
    for run in range(10):
        d = tmp_path / f"run{run}"
        d.mkdir()
        proc = subprocess.Popen(
            [sys.executable, "-c", RUNNER, str(d)], stdout=subprocess.PIPE, text=True
        )
        try:
            assert proc.stdout is not None and proc.stdout.readline().strip() == "running"
            (path,) = list(d.glob("*.mcap"))
            wait_for(lambda p=path: _loop_indices(complete_messages(p.read_bytes())), "a chunk")
            before = complete_messages(path.read_bytes())
            time.sleep(rng.uniform(0.0, 1.5))  # the moment: anywhere in the next 3 chunks
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(DEADLINE_S)
        out = d / "recovered.mcap"
        counts = recover(path, out)
        with out.open("rb") as f:
            after = [(c.topic, m.data) for _, c, m in make_reader(f).iter_messages()]
        assert counts["channels"] == len(TOPICS) and counts["messages"] == len(after)
        # Nothing that was on the disk before the kill is lost by it or by the rebuild (the
        # recovered file sorts by time; the counts per topic must cover what was there).
        assert len(after) >= len(before) > 0
        for topic in TOPICS:
            n_before = sum(t == topic for t, _ in before)
            assert sum(t == topic for t, _ in after) >= n_before, topic
        loops = _loop_indices(after)
        assert loops[: len(_loop_indices(before))] == _loop_indices(before)
        assert loops == sorted(set(loops))  # in order, none twice


class _FakeClock:
    """A clock the test sets [s]."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_a_crash_loses_at_most_the_records_since_the_last_flush(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The test runs the writer's cycles on a fake clock (the writer's thread idles until
    # finish); after each, the file as the OS holds it is what a kill -9 would leave.
    monkeypatch.setattr(mlog, "WRITE_INTERVAL_S", 3600.0)
    clock = _FakeClock()
    flush_s, step = 0.5, 0.125  # binary fractions: the fake clock's sums are exact
    cfg = cfg_mod.load(overrides=_log_cfg(tmp_path, flush_s=flush_s)).log
    logger = mlog.McapLogger(cfg, {}, 0, clock=clock)
    logger.start()
    (path,) = logger.files
    per_cycle = 125  # a /loop record a millisecond
    flushed = 0
    try:
        for c in range(1, 25):  # 3 s
            for k in range((c - 1) * per_cycle, c * per_cycle):
                logger.record(mlog.LOOP, k * 1_000_000, (k, 1.0, 1, 0))
            clock.now = c * step
            logger._cycle()
            if clock.now % flush_s == 0.0:
                flushed = c * per_cycle  # a chunk closes every flush_s
            on_disk = _loop_indices(complete_messages(path.read_bytes()))
            assert on_disk == list(range(flushed)), (clock.now, len(on_disk), flushed)
            # A kill just before the next cycle loses what came since the last close: the
            # records of flush_s at most (the next cycle's included).
            assert (c + 1) * per_cycle - flushed <= flush_s / 1e-3
    finally:
        logger.finish()
    assert flushed == 24 * per_cycle


class _FillingFile(io.BytesIO):
    """A file on a disk that is full while ``full`` is set; its bytes kept when closed."""

    full = False

    def __init__(self) -> None:
        super().__init__()
        self._kept = b""

    def write(self, data: bytes) -> int:  # type: ignore[override]
        if _FillingFile.full:
            raise OSError(errno.ENOSPC, "No space left on device")
        return super().write(data)

    def close(self) -> None:
        if not self.closed:
            self._kept = self.getvalue()
        super().close()

    @property
    def data(self) -> bytes:
        """What reached the file."""
        return self._kept if self.closed else self.getvalue()


def test_a_full_disk_drops_log_data_and_logging_resumes_when_space_returns(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The test runs the writer's cycles on a fake clock (the writer's thread idles until
    # finish): every count below is exact.
    monkeypatch.setattr(mlog, "WRITE_INTERVAL_S", 3600.0)
    monkeypatch.setattr(_FillingFile, "full", False)
    clock = _FakeClock()
    cfg = cfg_mod.load(overrides=_log_cfg(tmp_path, flush_s=0.5)).log
    logger = mlog.McapLogger(cfg, {}, 0, clock=clock)
    files: list[_FillingFile] = []
    logger.opener = lambda path: files.append(_FillingFile()) or files[-1]
    logger.start()

    def cycle_at(t: float, records: int) -> None:
        for k in range(records):
            logger.record(mlog.LOOP, k, (k, 1.0, 1, 0))
        clock.now = t
        logger._cycle()

    try:
        cycle_at(0.25, 200)
        cycle_at(0.5, 0)  # flush_s: the chunk closes
        assert (logger.written, logger.dropped, logger.write_errors) == (200, 0, 0)
        _FillingFile.full = True
        # The cycle that hits the full disk abandons the file, and with it the 2000 records
        # it took (counted as written: the writer had them); until RETRY_S has passed, what
        # comes is dropped and counted.
        cycle_at(1.0, 2000)
        assert logger.write_errors == 1 and len(logger.files) == 1
        cycle_at(1.5, 300)
        assert logger.dropped == 300 and logger.written == 2200 and logger.queued == 0
        cycle_at(1.0 + mlog.RETRY_S, 10)  # a new file tried: still full
        assert logger.write_errors == 2 and len(logger.files) == 1 and logger.dropped == 310
        _FillingFile.full = False
        cycle_at(1.0 + 1.5 * mlog.RETRY_S, 10)  # space is back, the retry not yet due
        assert logger.dropped == 320 and len(logger.files) == 1
        cycle_at(1.0 + 2 * mlog.RETRY_S, 0)  # a new file
        assert len(logger.files) == 2 and logger.write_errors == 2
        cycle_at(1.25 + 2 * mlog.RETRY_S, 100)  # written again
        assert logger.written == 2300 and logger.dropped == 320 and logger.queued == 0
        # Every record was written or dropped and counted: 200 + 2000 + 300 + 10 + 10 + 100.
        assert logger.written + logger.dropped == 2620
    finally:
        _FillingFile.full = False
        logger.finish()
    first, *failed, second = files
    assert len(failed) == 1 and failed[0].data == b""  # the retry on the full disk
    assert _loop_indices(complete_messages(first.data)) == list(range(200))
    assert _loop_indices(complete_messages(second.data)) == list(range(100))
    with io.BytesIO(second.data) as f:
        assert make_reader(f).get_summary() is not None  # finished: written again in full


class _BlockingFile(io.BytesIO):
    """A file whose writes of data, once ``hold`` is called, wait until ``released`` is set:
    a disk that has stopped answering."""

    def __init__(self) -> None:
        super().__init__()
        self.held = threading.Event()
        self.entered = threading.Event()
        self.released = threading.Event()
        self.data = b""

    def hold(self) -> None:
        self.held.set()

    def write(self, data: bytes) -> int:  # type: ignore[override]
        if data and self.held.is_set():
            self.entered.set()
            self.released.wait()
        return super().write(data)

    def close(self) -> None:
        if not self.closed:
            self.data = self.getvalue()
        super().close()


def test_recording_never_waits_for_a_writer_stuck_on_the_disk(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(mlog, "WRITE_INTERVAL_S", 0.01)
    cfg = cfg_mod.load(overrides=_log_cfg(tmp_path, flush_s=0.01)).log
    logger = mlog.McapLogger(cfg, {}, 0)
    file = _BlockingFile()
    logger.opener = lambda path: file
    logger.start()

    def record(first: int, n: int) -> None:
        for k in range(first, first + n):
            logger.record(mlog.LOOP, k, (k, 1.0, 1, 0))

    try:
        file.hold()
        returns(lambda: record(0, 1))
        # The writer takes that record and closes its chunk: it is now inside the file's
        # write, and stays there until the test releases it.
        wait_for(file.entered.is_set, "the writer writes the chunk")
        assert logger.written == 1 and logger.queued == 0
        returns(lambda: record(1, 2000))
        # All 2000 taken while the writer was still held: none of them waited for it.
        assert not file.released.is_set() and logger.queued == 2000 and logger.written == 1
        file.released.set()
        wait_for(lambda: logger.written == 2001, "the writer catches up")
    finally:
        file.released.set()
        logger.finish()
    assert _loop_indices(complete_messages(file.data)) == list(range(2001))
    assert logger.dropped == 0 and logger.write_errors == 0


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
        if k % 500 == 0:  # the writer takes each part in cycles of its own, each packing
            wait_for(lambda k=k: logger.written == k + 1, "the writer takes the records")
    logger.finish()
    with logger.files[0].open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert len(summary.chunk_indexes) == summary.statistics.chunk_count > 20
        loops = [json.loads(m.data)["index"] for _, _, m in reader.iter_messages(["/loop"])]
    assert loops == list(range(3000))
