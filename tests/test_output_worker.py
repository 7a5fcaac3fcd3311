"""The output worker process: start-up errors, a stalled or dead worker, its counters."""

from __future__ import annotations

import contextlib
import os
import pickle
import signal
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
from mcap.reader import make_reader

from estimator_svc.adapters import mcap_log as mlog
from estimator_svc.adapters import output_worker as ow
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import Service
from sim_ecu.ecu import EcuConfig, SimulatedEcu
from sim_ecu.scenarios import default_sensors, get_scenario

from .conftest import returns, truth_of, wait_for
from .test_mcap_log import complete_messages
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
        # The worker is stopped: a period that waited for it would never end.
        returns(lambda: _ticks(svc, bus, ecu, 0, 4000))
        # 4000 periods of ~0.5 kB overflow the 1 MiB pipe and the 64 KiB buffer: the rest
        # is counted as lost, not waited for. The buffer stops growing at the limit: past it
        # by one period's frame (~0.5 kB) at most, of the 4 kB allowed.
        assert svc.worker.lost_log > 0
        assert len(svc.worker._pending) <= ow.PENDING_LIMIT + 4096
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


def _estimates_on_disk(path: Path) -> int:
    """Estimates in the complete records of a log the worker is still writing."""
    return sum(topic == "/estimate" for topic, _ in complete_messages(path.read_bytes()))


def test_a_service_that_stops_reading_the_reports_never_stalls_the_worker(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    svc, bus = _service(tmp_path, flush_s=0.1)
    svc.open()
    worker = svc.worker
    assert worker is not None and worker._proc is not None and svc.mcap is not None
    ecu = _ecu()
    _ticks(svc, bus, ecu, 0, 100)
    (path,) = tmp_path.glob("*.mcap")
    with monkeypatch.context() as m:
        m.setattr(worker, "poll", lambda: None)  # from here on the service reads no report
        # Fill the report pipe as a service that never polls would (with well-formed empty
        # reports, so what the service reads afterwards still parses): the worker's end of
        # it is the descriptor named on its command line.
        pid = worker._proc.pid
        back_fd = int(Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[-2])
        fill = os.open(f"/proc/{pid}/fd/{back_fd}", os.O_WRONLY | os.O_NONBLOCK)
        try:
            with contextlib.suppress(BlockingIOError):
                while True:
                    os.write(fill, ow._frame({}))
        finally:
            os.close(fill)
        # Reports fall due every REPORT_S. Once twice that has passed, the worker's round that
        # takes in the next 400 periods ends with a report into the full pipe unless one was
        # due before; so the last 100 are taken in after a report that could not be sent.
        # (The sleep only places that moment: a slow worker takes them in later, and the
        # waits allow for it.)
        time.sleep(2 * ow.REPORT_S)
        _ticks(svc, bus, ecu, 100, 400)
        wait_for(lambda: _estimates_on_disk(path) == 500, "the worker writes 400 more periods")
        _ticks(svc, bus, ecu, 500, 100)
        wait_for(lambda: _estimates_on_disk(path) == 600, "the worker writes the last 100")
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


def test_the_worker_polls_once_a_period_of_a_slow_loop(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A 10 ms loop (the slowest the service accepts) hands its records over every 10 ms;
    # polling every 5 ms (POLL_S) would wake the worker twice a period for nothing. The
    # worker runs here in the test's process on a fake clock, fed one period every 10 ms:
    # its polls are counted against the periods handed over, not against the time they take.
    cfg = cfg_mod.load(
        overrides={
            "log": {"enabled": True, "directory": str(tmp_path)},
            "loop": {"output_worker": "process", "period_ms": 10},
        }
    )
    svc = Service(cfg, bus=ScriptedBus())  # not opened: its worker is the one run below
    assert svc.worker is not None
    setup = svc.worker._setup  # what the service hands its worker
    assert pickle.loads(setup)["poll_s"] == cfg.loop.period_s == 0.01
    periods = 40
    data_r, data_w = os.pipe()
    back_r, back_w = os.pipe()
    open_fds = [data_r, data_w, back_r, back_w]
    os.write(data_w, len(setup).to_bytes(4, "little") + setup)
    clock = [0.0]
    due = [cfg.loop.period_s]  # the loop's next hand-over
    handed: list[int] = []
    polls = 0

    def sleep(seconds: float) -> None:  # the worker's sleep between polls
        nonlocal polls
        polls += 1
        clock[0] += seconds
        while due[0] <= clock[0] and len(handed) < periods:
            k = len(handed)
            os.write(data_w, ow._frame([(mlog.LOOP, k * 10_000_000, (k, 1.0, 1, 0))]))
            handed.append(k)
            due[0] += cfg.loop.period_s
            if len(handed) == periods:
                os.close(data_w)  # the service's last period: the worker ends with it
                open_fds.remove(data_w)

    monkeypatch.setattr(ow, "time", SimpleNamespace(sleep=sleep, monotonic=lambda: clock[0]))
    # Leave the test's process as it is: its CPUs, pytest's signal handlers and logging.
    monkeypatch.setattr(ow, "_leave_the_loop_alone", lambda cpus: None)
    monkeypatch.setattr(ow.signal, "signal", lambda sig, handler: None)
    monkeypatch.setattr(ow.logging, "basicConfig", lambda **kw: None)
    try:
        assert ow.worker_main(data_r, back_w) == 0
    finally:
        for fd in open_fds:
            os.close(fd)
    assert handed == list(range(periods)) and polls == periods  # one poll a period
    (path,) = tmp_path.glob("*.mcap")
    assert _messages(path, "/loop") == periods  # each poll took its period in


def test_the_worker_of_a_fast_loop_polls_at_poll_s() -> None:
    worker = ow.OutputWorker(None, {}, 0, None, ("FL",), {}, poll_s=0.001)
    assert pickle.loads(worker._setup)["poll_s"] == ow.POLL_S
