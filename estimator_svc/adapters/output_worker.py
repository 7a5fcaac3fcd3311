"""The MCAP log and the Zenoh session in a worker process, fed by the loop through a pipe.

In one process, the log's writer thread and Zenoh's publisher thread compete with
the control loop for the interpreter: turning ~5 records a period into JSON and
MCAP costs more than the loop's own work, and each hand-over of the interpreter
delays the loop's wake-up. Here the loop only gathers the period's records in a
list and, once a period, writes them to a pipe in one ``write`` (a `marshal`
blob behind a 4-byte length). A worker process (``python -m
estimator_svc.adapters.output_worker``) reads them and runs the same `McapLogger` and
`ZenohOutput` the in-process mode uses; the second core does that work.

Nothing here waits on the worker:

* the pipe is non-blocking; what does not fit (the worker stalled) is kept in a
  bounded buffer and written at the next period, and beyond `PENDING_LIMIT`
  whole periods are dropped and counted as lost log or Zenoh records;
* the worker reports its counters (records written, dropped, write errors,
  files, samples published) every `REPORT_S` on a second pipe, read without
  blocking and written without blocking either (a service that stops reading
  costs reports, never the worker's progress);
* if the worker dies, the loop counts what it could not hand over and starts a
  new worker every `RESPAWN_S`.

The worker ignores SIGINT, SIGTERM and SIGABRT (a stop signal sent to the whole
group, as systemd's stop and its watchdog send, must not end the log before the
loop's last records): it ends at the end of its pipe. So a ``kill -9`` of the
service, or a watchdog kill, still leaves a finished, indexed MCAP.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import marshal
import os
import pickle
import select
import signal
import subprocess
import sys
import time
from typing import Any

from . import mcap_log as mlog
from .zenoh_out import ZenohConfig, ZenohOutput

log = logging.getLogger("estimator_svc.outputs")

PUB_ESTIMATE = 100
PUB_STATUS = 101
PUB_VEHICLE = 102
PUB_REFERENCE = 103
"""Record kinds after the MCAP topics (`mcap_log.RX` .. `mcap_log.LOG`)."""
PENDING_LIMIT = 8 << 20
"""Bytes held for a stalled worker before periods are dropped (~20 s of records)."""
PIPE_BYTES = 1 << 20
"""Pipe capacity asked for (the unprivileged maximum by default)."""
REPORT_S = 0.5
READ_BYTES = 64 << 10
"""The most taken from the pipe at a time (about 100 periods of records)."""
INTAKE_RECORDS = 4096
"""Log records the worker takes ahead of its MCAP writer (about 0.6 s at 1 kHz). Beyond it the
records wait in the pipe and in the service's pending buffer, as bytes: a backlog taken in as
Python objects after a stall would raise this process's memory for good (the allocator keeps
what it has once used), to a new high with each longer stall."""
POLL_S = 0.005
"""How often the worker takes what the loop wrote, at the fastest: samples reach Zenoh within
about this. A loop slower than this writes once a period, and the worker polls once a period
(`OutputWorker`'s ``poll_s``): the polls in between find nothing. Where a system call is dear
(user-mode-linux: 265 us on a loaded host, bench/uml_syscalls.py) 200 wake-ups a second of
about four calls each would take a fifth of the CPU."""
WORKER_MALLOC = {"MALLOC_MMAP_THRESHOLD_": str(128 << 10)}
"""glibc's allocator for the worker, unless the environment says otherwise: buffers from 128 KiB
up (the 1 MiB MCAP chunk, its compressed copy) always mapped on their own and unmapped when
freed. By default glibc raises that threshold after the first such free, and the chunk buffers
then come from the heap, which grows by fragments: in a long run with stalls the worker's
memory would creep (`python bench/soak.py` measures the drift)."""
RESPAWN_S = 1.0
START_TIMEOUT_S = 20.0
_F_SETPIPE_SZ = 1031
_HEADER = 4


def _frame(obj: Any) -> bytes:
    blob = marshal.dumps(obj)
    return len(blob).to_bytes(_HEADER, "little") + blob


def _unframe(buf: bytearray) -> list[Any]:
    """Pop the complete frames off the front of ``buf``."""
    out = []
    while len(buf) >= _HEADER:
        n = int.from_bytes(buf[:_HEADER], "little")
        if len(buf) < _HEADER + n:
            break
        out.append(marshal.loads(bytes(buf[_HEADER : _HEADER + n])))
        del buf[: _HEADER + n]
    return out


class WorkerError(RuntimeError):
    """The worker could not start its outputs (the reason is the worker's)."""


class OutputWorker:
    """The loop's side of the worker process.

    Parameters
    ----------
    log_cfg, metadata, clock_offset_ns
        As for `McapLogger` (``log_cfg`` None: no log).
    zenoh_cfg, corners, effective_config
        As for `ZenohOutput` (``zenoh_cfg`` None: no Zenoh).
    loop_cpus
        The control loop's CPUs, which the worker leaves alone.
    poll_s
        How often the worker takes what the loop wrote [s]: the loop's period, never below
        `POLL_S`.
    """

    def __init__(
        self,
        log_cfg: mlog.LogConfig | None,
        metadata: dict[str, dict[str, str]],
        clock_offset_ns: int,
        zenoh_cfg: ZenohConfig | None,
        corners: tuple[str, ...],
        effective_config: dict[str, Any],
        loop_cpus: tuple[int, ...] = (),
        poll_s: float = POLL_S,
    ) -> None:
        self._setup = pickle.dumps(
            {
                "loop_cpus": loop_cpus,
                "poll_s": max(POLL_S, poll_s),
                "log": log_cfg,
                "metadata": metadata,
                "offset_ns": clock_offset_ns,
                "zenoh": zenoh_cfg,
                "corners": corners,
                "config": effective_config,
            }
        )
        self.offset_ns = clock_offset_ns
        self.has_log = log_cfg is not None
        self.has_zenoh = zenoh_cfg is not None
        self._batch: list[tuple[int, int, Any]] = []
        self._pending = bytearray()
        self._back = bytearray()
        self._proc: subprocess.Popen[bytes] | None = None
        self._w = -1
        self._r = -1
        self._dead_since: float | None = None
        self.report: dict[str, Any] = {}
        """The worker's latest counters (``log`` and ``zenoh`` tables)."""
        self.lost_log = 0
        """Log records the loop could not hand to a worker."""
        self.lost_zenoh = 0
        self.respawns = 0
        self._closed = False

    # -- start and stop ----------------------------------------------------------------------

    def _spawn(self) -> None:
        data_r, data_w = os.pipe()
        back_r, back_w = os.pipe()
        with contextlib.suppress(OSError):  # a smaller pipe only means an earlier drop
            fcntl.fcntl(data_w, _F_SETPIPE_SZ, PIPE_BYTES)
        try:
            self._proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "estimator_svc.adapters.output_worker",
                    str(data_r),
                    str(back_w),
                ],
                pass_fds=(data_r, back_w),
                stdin=subprocess.DEVNULL,
                env=WORKER_MALLOC | dict(os.environ),
            )
        finally:
            os.close(data_r)
            os.close(back_w)
        self._w, self._r = data_w, back_r
        os.write(data_w, len(self._setup).to_bytes(_HEADER, "little") + self._setup)
        os.set_blocking(data_w, False)
        os.set_blocking(back_r, False)
        self._back.clear()
        self._dead_since = None

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Start the worker and wait until its log file is open and its Zenoh session up.

        Raises `WorkerError` with the worker's reason if it cannot start them.
        """
        self._spawn()
        t_end = time.monotonic() + timeout_s
        while "ready" not in self.report:
            left = t_end - time.monotonic()
            if left <= 0:
                self._kill()
                raise WorkerError(f"output worker not ready within {timeout_s:.0f} s")
            select.select([self._r], [], [], min(left, 0.1))
            if not self._read_back():
                self._reap()
                raise WorkerError(self.report.get("error") or "output worker exited at start")
            if "error" in self.report:
                self._reap()
                raise WorkerError(self.report["error"])

    def close(self, timeout_s: float = 15.0) -> None:
        """Hand over what is left, end the pipe and wait for the worker to finish its file."""
        if self._closed:
            return
        self._closed = True
        if self._proc is None:
            return
        if self._w >= 0:
            self.flush()
            with contextlib.suppress(OSError):
                os.set_blocking(self._w, True)
                if self._pending:
                    os.write(self._w, bytes(self._pending))
                self._pending.clear()
            os.close(self._w)
            self._w = -1
        t_end = time.monotonic() + timeout_s
        while self._proc.poll() is None and time.monotonic() < t_end:
            select.select([self._r], [], [], 0.1)
            self._read_back()
        self._read_back()
        if self._proc.poll() is None:
            log.error("output worker did not finish within %.0f s: killed", timeout_s)
            self._kill()
        self._reap()

    def _kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()

    def _reap(self) -> None:
        if self._proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(timeout=1.0)
        for fd in (self._w, self._r):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._w = self._r = -1

    # -- loop side ---------------------------------------------------------------------------

    def put(self, kind: int, t_mono_ns: int, values: Any) -> None:
        """Add one record to this period's batch (an MCAP topic or `PUB_ESTIMATE`/`PUB_STATUS`)."""
        self._batch.append((kind, t_mono_ns, values))

    def flush(self) -> None:
        """Hand this period's batch to the worker: one non-blocking write, never a wait."""
        batch = self._batch
        if not batch:
            return
        self._batch = []
        if self._w < 0:
            self._lose(batch)
            self._maybe_respawn()
            return
        if len(self._pending) > PENDING_LIMIT:
            self._lose(batch)
        else:
            try:
                self._pending += _frame(batch)
            except ValueError:  # a value marshal cannot carry: a bug, counted, not fatal
                self._lose(batch)
        try:
            n = os.write(self._w, self._pending)
        except BlockingIOError:
            return
        except OSError:  # EPIPE: the worker is gone
            self._worker_died()
            return
        del self._pending[:n]

    def _lose(self, batch: list[tuple[int, int, Any]]) -> None:
        for kind, _, _ in batch:
            if kind >= PUB_ESTIMATE:
                self.lost_zenoh += 1
            else:
                self.lost_log += 1

    def _worker_died(self) -> None:
        code = self._proc.poll() if self._proc is not None else None
        log.error("output worker exited (status %s): log and Zenoh data are dropped", code)
        self._reap()
        self._pending.clear()
        self._dead_since = time.monotonic()

    def _maybe_respawn(self) -> None:
        if self._closed or self._dead_since is None:
            return
        if time.monotonic() - self._dead_since < RESPAWN_S:
            return
        try:
            self._spawn()
            self.respawns += 1
            log.warning("output worker restarted")
        except OSError as exc:
            log.error("output worker not restarted: %s", exc)
            self._dead_since = time.monotonic()

    def _read_back(self) -> bool:
        """Take in the worker's reports; False once its pipe has ended."""
        if self._r < 0:
            return False
        alive = True
        while True:
            try:
                chunk = os.read(self._r, 65536)
            except BlockingIOError:
                break
            except OSError:
                alive = False
                break
            if not chunk:
                alive = False
                break
            self._back += chunk
        for msg in _unframe(self._back):
            self.report.update(msg)
        return alive

    def poll(self) -> None:
        """Read the worker's latest counters (cheap; call at the status period)."""
        if self._r >= 0 and not self._read_back() and not self._closed:
            self._worker_died()

    def counter(self, table: str, name: str) -> int:
        return int(self.report.get(table, {}).get(name, 0))


class WorkerLog:
    """The `McapLogger` interface the service uses, backed by the worker."""

    def __init__(self, worker: OutputWorker) -> None:
        self.worker = worker
        self.offset_ns = worker.offset_ns

    def record(self, topic: int, t_mono_ns: int, values: tuple[Any, ...]) -> None:
        self.worker.put(topic, t_mono_ns, values)

    def start(self) -> None:
        """Started with the worker."""

    def finish(self) -> None:
        self.worker.close()

    @property
    def dropped(self) -> int:
        return self.worker.counter("log", "dropped") + self.worker.lost_log

    @property
    def written(self) -> int:
        return self.worker.counter("log", "written")

    @property
    def write_errors(self) -> int:
        return self.worker.counter("log", "write_errors")

    @property
    def files(self) -> list[Any]:
        from pathlib import Path

        return [Path(p) for p in self.worker.report.get("log", {}).get("files", [])]


class WorkerZenoh:
    """The `ZenohOutput` interface the service uses, backed by the worker."""

    def __init__(self, worker: OutputWorker) -> None:
        self.worker = worker
        self.is_open = False

    def open(self) -> None:
        self.is_open = True  # the worker opened the session before it reported ready

    def publish_estimate(self, t_mono_ns: int, fields: dict[str, Any]) -> None:
        self.worker.put(PUB_ESTIMATE, t_mono_ns, dict(fields))

    def publish_status(self, t_mono_ns: int, fields: dict[str, Any]) -> None:
        self.worker.put(PUB_STATUS, t_mono_ns, fields)

    def publish_vehicle(self, t_mono_ns: int, fields: dict[str, Any]) -> None:
        self.worker.put(PUB_VEHICLE, t_mono_ns, dict(fields))

    def publish_reference(self, t_mono_ns: int, fields: dict[str, Any]) -> None:
        self.worker.put(PUB_REFERENCE, t_mono_ns, dict(fields))

    def close(self) -> None:
        self.is_open = False

    @property
    def dropped(self) -> int:
        return self.worker.counter("zenoh", "dropped") + self.worker.lost_zenoh

    @property
    def published(self) -> int:
        return self.worker.counter("zenoh", "published")


# -- the worker process ----------------------------------------------------------------------


def _counters(
    logger: mlog.McapLogger | None, zen: ZenohOutput | None, queue_peak: int = 0
) -> dict[str, Any]:
    msg: dict[str, Any] = {}
    if logger is not None:
        msg["log"] = {
            "queue_peak": queue_peak,
            "written": logger.written,
            "dropped": logger.dropped,
            "write_errors": logger.write_errors,
            "files": [str(p) for p in logger.files],
            "deleted": len(logger.deleted),
        }
    if zen is not None:
        msg["zenoh"] = {
            "published": zen.published,
            "dropped": zen.dropped,
            "queries": zen.queries,
            "matching": zen.matching,
        }
    return msg


class _Reports:
    """The worker's side of the back pipe: reports that never block the worker.

    A service that stops reading (a loop stuck in a long period, a caller that never
    polls) fills the pipe; a blocking write would then stall the worker, and with it the
    log and Zenoh, until the loop's pending buffer overflowed. Here a report that does not
    fit waits, part-written, for the pipe to drain, and the reports due meanwhile are
    skipped: each carries all counters, so the next one sent replaces them.
    """

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self._out = b""
        os.set_blocking(fd, False)

    def send(self, msg: dict[str, Any]) -> None:
        if not self._out:  # else this one is skipped
            self._out = _frame(msg)
        self.drain()

    def drain(self) -> None:
        with contextlib.suppress(BlockingIOError):
            while self._out:
                self._out = self._out[os.write(self.fd, self._out) :]

    def last(self, msg: dict[str, Any]) -> None:
        """The final counters, waiting for the pipe (the service reads it while it waits
        for this process to end)."""
        os.set_blocking(self.fd, True)
        self.drain()
        os.write(self.fd, _frame(msg))


def _read_setup(fd: int) -> dict[str, Any]:
    buf = b""
    while len(buf) < _HEADER:
        buf += os.read(fd, _HEADER - len(buf))
    n = int.from_bytes(buf, "little")
    blob = b""
    while len(blob) < n:
        chunk = os.read(fd, n - len(blob))
        if not chunk:
            raise EOFError("setup cut short")
        blob += chunk
    setup: dict[str, Any] = pickle.loads(blob)
    return setup


def _leave_the_loop_alone(loop_cpus: tuple[int, ...]) -> None:
    """Drop the loop's SCHED_FIFO and move off its CPUs (a worker inherits both)."""
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    online = set(range(os.cpu_count() or 1))
    others = online - set(loop_cpus)
    with contextlib.suppress(OSError):
        os.sched_setaffinity(0, others or online)


def worker_main(data_fd: int, back_fd: int) -> int:
    """The worker: open the outputs, then pass every record on until the pipe ends."""
    # Stop signals to the whole group (Ctrl-C, systemd's stop, its watchdog's SIGABRT) are
    # the service's: this process finishes the file once the service's end of the pipe closes.
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGABRT):
        signal.signal(sig, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    setup = _read_setup(data_fd)
    _leave_the_loop_alone(setup["loop_cpus"])
    logger: mlog.McapLogger | None = None
    zen: ZenohOutput | None = None
    try:
        if setup["log"] is not None:
            logger = mlog.McapLogger(setup["log"], setup["metadata"], setup["offset_ns"])
            logger.start()
        if setup["zenoh"] is not None:
            zen = ZenohOutput(setup["zenoh"], setup["corners"], setup["config"])
            zen.open()
    except Exception as exc:  # reported to the service, which fails its start with it
        os.write(back_fd, _frame({"error": f"{type(exc).__name__}: {exc}"}))
        if logger is not None:
            logger.finish()
        return 1
    os.write(back_fd, _frame({"ready": True}))
    reports = _Reports(back_fd)
    reports.send(_counters(logger, zen))
    queue_peak = 0
    buf = bytearray()
    last_report = time.monotonic()
    record = logger.record if logger is not None else None
    os.set_blocking(data_fd, False)
    ended = False
    poll_s = setup["poll_s"]
    while not ended:
        # Polled, not waited on: a write into a pipe nobody sleeps on wakes no one, which
        # keeps the loop's hand-over at a couple of microseconds.
        time.sleep(poll_s)
        while logger is None or logger.queued < INTAKE_RECORDS:
            try:
                chunk = os.read(data_fd, READ_BYTES)
            except BlockingIOError:
                break
            if not chunk:
                ended = True
                break
            buf += chunk
            for batch in _unframe(buf):
                for kind, t_ns, values in batch:
                    if kind < PUB_ESTIMATE:
                        if record is not None:
                            record(kind, t_ns, tuple(values))
                    elif zen is not None:
                        publish = {
                            PUB_ESTIMATE: zen.publish_estimate,
                            PUB_STATUS: zen.publish_status,
                            PUB_VEHICLE: zen.publish_vehicle,
                            PUB_REFERENCE: zen.publish_reference,
                        }[kind]
                        publish(t_ns, values)
        if logger is not None:
            queue_peak = max(queue_peak, logger.queued)
        now = time.monotonic()
        with contextlib.suppress(OSError):  # EPIPE: the service is gone; the data pipe ends next
            reports.drain()
            if now - last_report >= REPORT_S:
                last_report = now
                reports.send(_counters(logger, zen, queue_peak))
    if zen is not None:
        zen.close()
    if logger is not None:
        logger.finish()
    with contextlib.suppress(OSError):
        reports.last(_counters(logger, zen, queue_peak))
    return 0


if __name__ == "__main__":
    sys.exit(worker_main(int(sys.argv[1]), int(sys.argv[2])))
