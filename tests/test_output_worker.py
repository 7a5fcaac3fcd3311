"""The output worker process: start-up errors, a stalled or dead worker, its counters."""

from __future__ import annotations

import contextlib
import os
import signal
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from estimator_svc.adapters import output_worker as ow
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import Service
from sim_ecu.ecu import EcuConfig, SimulatedEcu
from sim_ecu.scenarios import default_sensors, get_scenario

from .conftest import truth_of
from .test_service import MS, ScriptedBus


def _service(tmp_path: Path, **log: object) -> tuple[Service, ScriptedBus]:
    cfg = cfg_mod.load(
        overrides={
            "log": {"enabled": True, "directory": str(tmp_path), **log},
            "loop": {"output_worker": "process"},
        }
    )
    bus = ScriptedBus()
    return Service(cfg, bus=bus), bus


def _ticks(svc: Service, bus: ScriptedBus, ecu: SimulatedEcu, k0: int, n: int) -> None:
    for k in range(k0, k0 + n):
        for name in ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront"):
            bus.rx.append(ecu.frame(name, k * 1e-3))
        svc.keeper.index = k
        svc.tick(k * MS, 1, k * 1e-3)


def _ecu() -> SimulatedEcu:
    return SimulatedEcu(EcuConfig(get_scenario("paper"), default_sensors()), truth_of("paper", 1e3))


def _messages(path: Path, topic: str) -> int:
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    ids = [cid for cid, c in summary.channels.items() if c.topic == topic]
    return sum(summary.statistics.channel_message_counts.get(cid, 0) for cid in ids)


def test_every_record_reaches_the_workers_file_and_its_counters_come_back(
    tmp_path: Path,
) -> None:
    svc, bus = _service(tmp_path)
    svc.open()
    assert svc.worker is not None and svc.mcap is not None
    _ticks(svc, bus, _ecu(), 0, 300)
    svc.close()
    (path,) = svc.mcap.files
    assert _messages(path, "/can/rx") == 3 * 300
    assert _messages(path, "/estimate") == 300
    # The last report comes after the file is finished: it counts every record in it.
    assert svc.mcap.written >= 300 * 5 and svc.mcap.dropped == 0


def test_a_worker_that_cannot_start_fails_the_services_start_with_its_reason(
    tmp_path: Path,
) -> None:
    cfg = cfg_mod.load(
        overrides={
            "zenoh": {"enabled": True, "listen": ["tcp/127.0.0.1:notaport"]},
            "loop": {"output_worker": "process"},
        }
    )
    svc = Service(cfg, bus=ScriptedBus())
    with pytest.raises(ow.WorkerError, match="notaport|endpoint|port"):
        svc.open()


def test_a_stalled_worker_never_holds_the_loop_and_the_overflow_is_counted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ow, "PENDING_LIMIT", 64 << 10)
    svc, bus = _service(tmp_path)
    svc.open()
    assert svc.worker is not None and svc.worker._proc is not None and svc.mcap is not None
    ecu = _ecu()
    pid = svc.worker._proc.pid
    os.kill(pid, signal.SIGSTOP)
    try:
        t0 = time.perf_counter()
        _ticks(svc, bus, ecu, 0, 4000)
        elapsed = time.perf_counter() - t0
        # 4000 periods of ~0.5 kB overflow the 1 MiB pipe and the 64 KiB buffer: the rest
        # is counted as lost, not waited for. At well under 1 ms a period when nothing waits
        # (the observer step is ~30 us), 4000 periods take far less than 4 s.
        assert svc.worker.lost_log > 0
        assert len(svc.worker._pending) <= ow.PENDING_LIMIT + 4096
        assert elapsed < 4.0, elapsed
    finally:
        os.kill(pid, signal.SIGCONT)
    svc.close()
    assert svc.mcap.dropped >= svc.worker.lost_log > 0


def test_a_dead_worker_is_counted_and_replaced(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ow, "RESPAWN_S", 0.2)
    svc, bus = _service(tmp_path)
    svc.open()
    worker = svc.worker
    assert worker is not None and worker._proc is not None and svc.mcap is not None
    ecu = _ecu()
    _ticks(svc, bus, ecu, 0, 100)
    worker._proc.kill()
    worker._proc.wait()
    k = 100
    t_end = time.monotonic() + 10
    while worker.respawns == 0 and time.monotonic() < t_end:
        _ticks(svc, bus, ecu, k, 10)
        k += 10
        time.sleep(0.01)
    assert worker.respawns == 1 and worker.lost_log > 0
    _ticks(svc, bus, ecu, k, 200)
    svc.close()
    # The first worker's file was cut off by the kill; the new worker wrote a whole one.
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 2
    assert _messages(svc.mcap.files[-1], "/estimate") >= 200


def test_a_service_that_stops_reading_the_reports_never_stalls_the_worker(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc, bus = _service(tmp_path, flush_s=0.1)
    svc.open()
    worker = svc.worker
    assert worker is not None and worker._proc is not None and svc.mcap is not None
    ecu = _ecu()
    _ticks(svc, bus, ecu, 0, 100)
    # Fill the report pipe as a service that never polls would (with well-formed empty
    # reports, so what the service reads afterwards still parses): the worker's end of it
    # is the descriptor named on its command line.
    pid = worker._proc.pid
    back_fd = int(Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[-2])
    fill = os.open(f"/proc/{pid}/fd/{back_fd}", os.O_WRONLY | os.O_NONBLOCK)
    try:
        with contextlib.suppress(BlockingIOError):
            while True:
                os.write(fill, ow._frame({}))
    finally:
        os.close(fill)
    time.sleep(3 * ow.REPORT_S)  # reports fall due into the full pipe
    (path,) = tmp_path.glob("*.mcap")
    size = path.stat().st_size
    with monkeypatch.context() as m:
        m.setattr(worker, "poll", lambda: None)  # and the service still does not read them
        _ticks(svc, bus, ecu, 100, 500)
    # The worker goes on writing: 500 periods reach the file within a few flushes (0.1 s).
    t_end = time.monotonic() + 5.0
    while path.stat().st_size == size and time.monotonic() < t_end:
        time.sleep(0.05)
    assert path.stat().st_size > size
    svc.close()
    assert _messages(path, "/estimate") == 600
    assert svc.mcap.written >= 600 * 5 and worker.lost_log == 0


def test_after_a_stall_the_backlog_waits_in_the_pipe_not_in_the_workers_memory(
    tmp_path: Path,
) -> None:
    svc, bus = _service(tmp_path)
    svc.open()
    worker = svc.worker
    assert worker is not None and worker._proc is not None and svc.mcap is not None
    ecu = _ecu()
    os.kill(worker._proc.pid, signal.SIGSTOP)
    try:
        _ticks(svc, bus, ecu, 0, 1500)  # ~0.7 MB: fits in the pipe and the pending buffer
    finally:
        os.kill(worker._proc.pid, signal.SIGCONT)
    svc.close()
    (path,) = svc.mcap.files
    assert _messages(path, "/estimate") == 1500 and worker.lost_log == 0
    # 1500 periods are 10,500 log records; taken in as they come, 10,452 of them queued at
    # once (measured with the limit lifted). The worker takes them as its writer drains
    # them: at most the intake limit plus one read of READ_BYTES (5281 measured).
    peak = worker.counter("log", "queue_peak")
    assert 0 < peak <= 7000, peak


def _wakeups(pid: int) -> int:
    """Voluntary context switches of a process's main thread: one per sleep it wakes from."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("voluntary_ctxt_switches:"):
            return int(line.split()[1])
    raise AssertionError("no voluntary_ctxt_switches in /proc status")


def test_the_worker_polls_once_a_period_of_a_slow_loop(tmp_path: Path) -> None:
    # A 50 ms loop writes once every 50 ms; polling every 5 ms (POLL_S) would wake the worker
    # 200 times a second for nothing.
    cfg = cfg_mod.load(
        overrides={
            "log": {"enabled": True, "directory": str(tmp_path)},
            "loop": {"output_worker": "process", "period_ms": 50},
        }
    )
    svc = Service(cfg, bus=ScriptedBus())
    svc.open()
    try:
        assert svc.worker is not None and svc.worker._proc is not None
        pid = svc.worker._proc.pid
        time.sleep(0.5)  # past its start-up
        n0, t0 = _wakeups(pid), time.monotonic()
        time.sleep(2.0)
        n, dt = _wakeups(pid) - n0, time.monotonic() - t0
    finally:
        svc.close()
    # About dt / 50 ms = 40 sleeps, plus the odd wait for the writer's lock. At 5 ms it would
    # be ~400 (fewer only on a machine too slow to wake it that often). The bound allows
    # twice the expected number.
    assert n <= 2 * dt / 0.05, n
    assert n >= 0.25 * dt / 0.05, n  # and it does poll (a quarter: a slow host wakes it late)
