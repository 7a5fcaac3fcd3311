"""Everything the service sees and does, logged to MCAP for Foxglove and for playback.

Channels (JSON, each with a JSON Schema so Foxglove plots fields by path):

* ``/can/rx``, ``/can/tx``: raw frames, mirroring ROS ``can_msgs/msg/Frame``
  (timestamp, id, is_extended, is_fd, is_error, dlc, data as base64);
* ``/inputs``: the decoded observer inputs and their validity;
* ``/estimate``: what the estimate frame carries;
* ``/observer``: state estimate, sliding error, injection, f3_hat;
* ``/loop``: the period's index, wake-up lateness, periods stepped, overruns
  (written after the period's other records: playback replays the frames logged
  before it in that period);
* ``/log``: the service's own log lines (``foxglove.Log``).

Metadata: the effective configuration, the SHA-256 of each DBC file, the
software version.

The loop never waits on the disk: it appends plain tuples to a bounded
deque (a full deque drops the record and counts it); a writer thread turns
them into JSON and MCAP records every `WRITE_INTERVAL_S`, closes a chunk at
least every ``flush_s`` (so a crash loses at most that much) and rotates
the file by size and by age. ``finish`` on shutdown writes the index.
`recover` rebuilds an indexed file from a truncated one.
"""

from __future__ import annotations

import base64
import collections
import contextlib
import hashlib
import json
import logging
import os
import re
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Protocol

from mcap.data_stream import RecordBuilder
from mcap.writer import CompressionType, Writer

WRITE_INTERVAL_S = 0.1
WRITE_SLICE = 64
"""Records written between yields of the interpreter to the loop."""
RETRY_S = 1.0
"""After a write error, how often a new file is tried [s]."""
log = logging.getLogger("estimator_svc.log")

QUEUE_LIMIT = 200_000
"""Records buffered at most (a few seconds at 1 kHz) before the loop drops them."""

_TIME = {
    "type": "object",
    "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
}


def _schema(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"type": "object", "title": title, "properties": props}


def _num(*names: str) -> dict[str, Any]:
    return {n: {"type": ["number", "null"]} for n in names}


def _bool(*names: str) -> dict[str, Any]:
    return {n: {"type": "boolean"} for n in names}


FRAME_SCHEMA = _schema(
    "friction_estimator.CanFrame",
    {
        "timestamp": _TIME,
        "id": {"type": "integer"},
        "is_extended": {"type": "boolean"},
        "is_fd": {"type": "boolean"},
        "is_error": {"type": "boolean"},
        "dlc": {"type": "integer"},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
)
TOPICS: dict[str, dict[str, Any]] = {
    "/can/rx": FRAME_SCHEMA,
    "/can/tx": FRAME_SCHEMA,
    "/inputs": _schema(
        "friction_estimator.Inputs",
        {**_num("v_mps", "wr_radps", "tb_nm", "slip_mps"), **_bool("valid", "fresh_wheel")},
    ),
    "/estimate": _schema(
        "friction_estimator.Estimate",
        {
            **_num("xi", "xi_lo", "xi_hi", "mu", "confidence", "xi_band"),
            **_bool("observable", "valid"),
            "surface": {"type": "integer"},
            "state": {"type": "string"},
            "corner": {"type": "string"},
        },
    ),
    "/observer": _schema(
        "friction_estimator.Observer",
        {
            "x": {"type": "array", "items": {"type": "number"}},
            **_num("e_sliding", "nu", "f3_hat"),
        },
    ),
    "/loop": _schema(
        "friction_estimator.Loop",
        {
            "index": {"type": "integer"},
            **_num("lateness_us"),
            "periods": {"type": "integer"},
            "overruns": {"type": "integer"},
        },
    ),
    "/log": _schema(
        "foxglove.Log",
        {
            "timestamp": _TIME,
            "level": {"type": "integer"},
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": {"type": "integer"},
        },
    ),
}
_ARRAY = {"type": "array", "items": {"type": ["number", "null"]}}
TOPICS.update(
    {
        "/car/inputs": _schema(
            "friction_estimator.CarInputs",
            {
                "wheel_radps": _ARRAY,
                "brake_nm": _ARRAY,
                **_num("drive_nm", "accel_mps2", "speed_mps"),
                "valid": {"type": "boolean"},
            },
        ),
        "/reference": _schema(
            "friction_estimator.GroundSpeed",
            _num(
                "speed_mps",
                "sigma_mps",
                "accel_mps2",
                "specific_force_mps2",
                "bias_mps2",
                "grade_mps2",
            ),
        ),
        "/vehicle": _schema(
            "friction_estimator.Vehicle",
            {
                **_num("xi_front", "xi_rear", "xi_lowest", "band_lowest"),
                **_bool("valid_front", "valid_rear", "valid_lowest"),
                "lowest_corner": {"type": ["string", "null"]},
            },
        ),
    }
)
TOPIC_IDS = {name: i for i, name in enumerate(TOPICS)}
RX, TX, INPUTS, ESTIMATE, OBSERVER, LOOP, LOG, CAR_INPUTS, REFERENCE, VEHICLE = range(len(TOPICS))
_FOXGLOVE_LEVEL = {logging.DEBUG: 1, logging.INFO: 2, logging.WARNING: 3, logging.ERROR: 4}


def _time(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _frame(values: tuple[Any, ...]) -> dict[str, Any]:
    ts_ns, can_id, ext, fd, err, data = values
    return {
        "timestamp": _time(ts_ns),
        "id": can_id,
        "is_extended": ext,
        "is_fd": fd,
        "is_error": err,
        "dlc": len(data),
        "data": base64.b64encode(data).decode(),
    }


def on_the_microsecond(t_s: float) -> float:
    """A receive time as CAN logs keep it: to the microsecond (candump's and ASC's digits; ASC
    stores times from its first frame, so a finer remainder would round differently there)."""
    return round(t_s * 1e6) / 1e6


def frame_time(sec: int, nsec: int) -> float:
    """A logged frame's time [s] from its ``timestamp`` record (sec, nsec), computed one way
    wherever a frame is rebuilt, so that every copy of it rounds alike."""
    return sec + nsec * 1e-9


def _message(values: tuple[Any, ...]) -> Any:
    """A received frame's record as the `can.Message` it was, its time to the microsecond."""
    import can

    ts_ns, can_id, ext, fd, err, data = values
    return can.Message(
        timestamp=on_the_microsecond(frame_time(*divmod(ts_ns, 1_000_000_000))),
        arbitration_id=can_id,
        is_extended_id=ext,
        is_fd=fd,
        is_error_frame=err,
        data=data,
        channel="can0",
    )


def _clean(x: float) -> float | None:
    return None if x != x else x  # NaN is not JSON


def _encode(topic: int, values: tuple[Any, ...]) -> dict[str, Any]:
    if topic in (RX, TX):
        return _frame(values)
    if topic == INPUTS:
        v, w, tb, slip, valid, fresh = values
        return {
            "v_mps": _clean(v),
            "wr_radps": _clean(w),
            "tb_nm": _clean(tb),
            "slip_mps": _clean(slip),
            "valid": valid,
            "fresh_wheel": fresh,
        }
    if topic == ESTIMATE:
        xi, lo, hi, mu, conf, band, obs, valid, surface, state, corner = values
        return {
            "xi": _clean(xi),
            "xi_lo": _clean(lo),
            "xi_hi": _clean(hi),
            "mu": _clean(mu),
            "confidence": _clean(conf),
            "xi_band": _clean(band),
            "observable": obs,
            "valid": valid,
            "surface": surface,
            "state": state,
            "corner": corner,
        }
    if topic == CAR_INPUTS:
        wheel, brake, drive, accel, speed, valid = values
        return {
            "wheel_radps": [_clean(w) for w in wheel],
            "brake_nm": [_clean(b) for b in brake],
            "drive_nm": _clean(drive),
            "accel_mps2": _clean(accel),
            "speed_mps": _clean(speed),
            "valid": valid,
        }
    if topic == REFERENCE:
        names = TOPICS["/reference"]["properties"]
        return {k: _clean(v) for k, v in zip(names, values, strict=True)}
    if topic == VEHICLE:
        names = TOPICS["/vehicle"]["properties"]
        return {
            k: (_clean(v) if isinstance(v, float) else v)
            for k, v in zip(names, values, strict=True)
        }
    if topic == OBSERVER:
        x, e, nu, f3 = values
        return {
            "x": [float(c) for c in x],
            "e_sliding": _clean(e),
            "nu": _clean(nu),
            "f3_hat": _clean(f3),
        }
    if topic == LOOP:
        index, late, periods, overruns = values
        return {"index": index, "lateness_us": late, "periods": periods, "overruns": overruns}
    t_ns, level, message, name, file, line = values
    return {
        "timestamp": _time(t_ns),
        "level": _FOXGLOVE_LEVEL.get(level, 5 if level >= logging.CRITICAL else 2),
        "message": message,
        "name": name,
        "file": file,
        "line": line,
    }


class _PackedChunkIndexes:
    """A file's chunk index records, serialised as each chunk closes.

    mcap's `Writer` keeps one ``ChunkIndex`` object per chunk (856 B with its dict
    of per-channel offsets) until ``finish`` writes them to the summary: the worker's memory
    grew by that much per chunk for the life of a file. The same records serialised take
    about 155 bytes each. ``finish`` only calls ``write`` on each item of its list, so one
    of these standing first in the list stands in for every chunk packed so far, and the
    file comes out byte for byte the same (tests/test_mcap_log.py checks).
    """

    def __init__(self) -> None:
        self.data = bytearray()

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self.data)


def _pack_chunk_indexes(writer: Writer) -> None:
    """Move the chunk indexes the writer holds as objects into its packed record."""
    indexes = getattr(writer, "_Writer__chunk_indices", None)
    if not indexes:
        return  # none yet (or an mcap without that list: it keeps its own)
    if not isinstance(indexes[0], _PackedChunkIndexes):
        indexes.insert(0, _PackedChunkIndexes())
    if len(indexes) == 1:
        return
    builder = RecordBuilder()
    for index in indexes[1:]:
        index.write(builder)
    indexes[0].data += builder.end()
    del indexes[1:]


LIBRARY = "estimator-svc"
"""The MCAP header's library field of the service's own logs."""
_STAMP = r"\d{8}T\d{6}-\d{3,}"
"""The part of a log's name after ``PREFIX-``: UTC time and a sequence number."""


def log_name(prefix: str, stamp: str, n: int) -> str:
    """The name of the service's n-th log file opened at ``stamp`` (``%Y%m%dT%H%M%S``)."""
    return f"{prefix}-{stamp}-{n:03d}.mcap"


def mcap_library(path: Path) -> str | None:
    """The library named in an MCAP file's header, or None if it does not start as an MCAP."""
    from mcap.records import Header
    from mcap.stream_reader import StreamReader

    try:
        with path.open("rb") as f:
            first = next(iter(StreamReader(f, skip_magic=False).records), None)
    except Exception:  # anything that does not parse as an MCAP header is not ours
        return None
    return first.library if isinstance(first, Header) else None


def own_logs(directory: Path, prefix: str) -> list[Path]:
    """The service's own logs in ``directory``: named ``PREFIX-<UTC time>-NNN.mcap`` and
    headed as written by `McapLogger`. Files a user put there (another name, a recovered or
    played-back MCAP, a file that is not an MCAP) never qualify."""
    pattern = re.compile(re.escape(prefix) + "-" + _STAMP + r"\.mcap")
    out = []
    for p in directory.iterdir():
        named = pattern.fullmatch(p.name) and p.is_file() and not p.is_symlink()
        if named and mcap_library(p) == LIBRARY:
            out.append(p)
    return out


def _mtime(p: Path) -> float:
    return p.stat().st_mtime


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@dataclass(frozen=True)
class LogConfig:
    """The ``[log]`` table."""

    enabled: bool
    directory: Path
    prefix: str
    chunk_kib: int
    flush_s: float
    rotate_mib: float
    rotate_s: float
    min_free_mib: float = 0.0
    """Free space kept on the log's file system: the oldest logs (of this prefix) are deleted
    when a file is opened below it."""
    can_format: str = "none"
    """Also record the received frames as a CAN log beside each MCAP (`CAN_FORMATS`)."""


CAN_FORMATS = {"blf": ".blf", "asc": ".asc", "candump": ".log"}
"""``[log] can_format``: the suffix of each CAN log python-can writes."""


def can_log_of(mcap: Path, fmt: str) -> Path:
    """The CAN log recorded beside a service MCAP: its name with the format's suffix."""
    return mcap.with_suffix(CAN_FORMATS[fmt])


def _can_writer(path: Path, fmt: str) -> Any:
    """python-can's writer of ``fmt`` on a new file (opened to create, never over another)."""
    import can

    if fmt == "blf":
        return can.BLFWriter(path.open("xb"))
    stream = path.open("x", encoding="ascii", newline="\n")
    return can.ASCWriter(stream) if fmt == "asc" else can.CanutilsLogWriter(stream, "can0")


class McapLogger:
    """Bounded, non-blocking MCAP recorder with a writer thread.

    Parameters
    ----------
    cfg : LogConfig
        Where and how to write.
    metadata : dict of str to dict of str
        MCAP metadata records written at the start of every file.
    clock_offset_ns : int
        Wall clock minus monotonic clock at start-up: records are stamped on the
        monotonic clock and logged at that time plus the offset (a wall-clock jump
        during the run moves nothing).
    clock : callable returning float, optional
        The writer's clock [s] for the flush, rotation and retry intervals (default
        `time.monotonic`; a test steps a fake one).
    """

    def __init__(
        self,
        cfg: LogConfig,
        metadata: dict[str, dict[str, str]],
        clock_offset_ns: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cfg = cfg
        self.clock = clock
        self.metadata = metadata
        self.offset_ns = clock_offset_ns
        self._queue: collections.deque[tuple[int, int, tuple[Any, ...]]] = collections.deque()
        self.dropped = 0
        self.written = 0
        self.write_errors = 0
        self.files: list[Path] = []
        self.deleted: list[Path] = []
        """Old logs deleted to keep the free-space floor."""
        self.floor_unmet = 0
        """Times the floor could not be met by deleting our own old logs (nothing deleted)."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._stream: BinaryIO | None = None
        self._writer: Writer | None = None
        self._opened_at = 0.0
        self._flushed_at = 0.0
        self._channel_ids: list[int] = []
        self._failed_at = -RETRY_S
        self.opener: Any = lambda path: path.open("xb")  # never over an existing file
        """How a file is opened (a test swaps in a file that fills up)."""
        self._can: Any = None
        """python-can's writer of the CAN log beside the open MCAP (``can_format``)."""

    # -- loop side ---------------------------------------------------------------------------

    def record(self, topic: int, t_mono_ns: int, values: tuple[Any, ...]) -> None:
        """Queue one record (never blocks; drops and counts when the queue is full)."""
        if len(self._queue) >= QUEUE_LIMIT:
            self.dropped += 1
            return
        self._queue.append((topic, t_mono_ns, values))

    @property
    def queued(self) -> int:
        """Records waiting for the writer thread."""
        return len(self._queue)

    # -- writer side -------------------------------------------------------------------------

    def start(self) -> None:
        """Open the first file (errors here are the caller's: a log that cannot start at all
        is a configuration problem) and start the writer thread."""
        self.cfg.directory.mkdir(parents=True, exist_ok=True)
        self._open_file()
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def _keep_free_space(self) -> None:
        """Delete the oldest of our own logs until the free-space floor holds.

        Only files this service wrote are candidates (`own_logs`: our name pattern and our
        MCAP header), never the open one. When deleting all of them would still not reach the
        floor, nothing is deleted: the floor cannot be met by us, and a user's disk is theirs.
        """
        floor = self.cfg.min_free_mib * 2**20
        if floor <= 0:
            return
        try:
            free = shutil.disk_usage(self.cfg.directory).free
            if free >= floor:
                return
            old = sorted(own_logs(self.cfg.directory, self.cfg.prefix), key=_mtime)
            reclaimable = sum(p.stat().st_size for p in old)
            if free + reclaimable < floor:
                self.floor_unmet += 1
                log.warning(
                    "cannot keep %g MiB free in %s (%.1f MiB free, %.1f MiB in our old logs):"
                    " nothing deleted",
                    self.cfg.min_free_mib,
                    self.cfg.directory,
                    free / 2**20,
                    reclaimable / 2**20,
                )
                return
            while old and shutil.disk_usage(self.cfg.directory).free < floor:
                victim = old.pop(0)
                size = victim.stat().st_size
                victim.unlink()
                self.deleted.append(victim)
                for suffix in CAN_FORMATS.values():  # its CAN log, recorded with it
                    pair = victim.with_suffix(suffix)
                    if pair.is_file() and not pair.is_symlink():
                        size += pair.stat().st_size
                        pair.unlink()
                        self.deleted.append(pair)
                log.warning(
                    "deleted the old log %s (%.1f MiB) to keep %g MiB free",
                    victim,
                    size / 2**20,
                    self.cfg.min_free_mib,
                )
        except OSError:
            self.write_errors += 1

    def _open_file(self) -> None:
        self._keep_free_space()
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        n = len(self.files)
        fmt = self.cfg.can_format
        path = self.cfg.directory / log_name(self.cfg.prefix, stamp, n)
        # A restarted service or worker, within the same second: the next number.
        while path.exists() or (fmt != "none" and can_log_of(path, fmt).exists()):
            n += 1
            path = self.cfg.directory / log_name(self.cfg.prefix, stamp, n)
        self._stream = self.opener(path)
        if fmt != "none":
            self._can = _can_writer(can_log_of(path, fmt), fmt)
        w = Writer(
            self._stream, chunk_size=self.cfg.chunk_kib * 1024, compression=CompressionType.ZSTD
        )
        w.start(profile="", library=LIBRARY)
        self._channel_ids = []
        for name, schema in TOPICS.items():
            sid = w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            self._channel_ids.append(w.register_channel(name, "json", sid))
        for name, data in self.metadata.items():
            w.add_metadata(name, data)
        self._writer = w
        self.files.append(path)
        self._opened_at = self._flushed_at = self.clock()

    def _close_file(self) -> None:
        try:
            if self._writer is not None:
                self._writer.finish()
        except OSError:
            self.write_errors += 1
        finally:
            self._writer = None
            self._abandon_file()

    def _close_can(self) -> None:
        writer, self._can = self._can, None
        if writer is not None:
            try:
                writer.stop()
            except (OSError, ValueError):
                self.write_errors += 1

    def _write_batch(self) -> None:
        w = self._writer
        ids = self._channel_ids
        q = self._queue
        n = 0
        while q:
            n += 1
            if n % WRITE_SLICE == 0:
                time.sleep(0)  # let the loop in between slices
            topic, t_ns, values = q.popleft()
            if w is None:
                self.dropped += 1
                continue
            log_ns = t_ns + self.offset_ns
            data = json.dumps(_encode(topic, values)).encode()
            w.add_message(ids[topic], log_time=log_ns, data=data, publish_time=log_ns)
            self.written += 1
            if topic == RX and self._can is not None:
                self._can.on_message_received(_message(values))

    def _run(self) -> None:
        while not self._stop.wait(WRITE_INTERVAL_S):
            self._cycle()
        self._cycle()
        self._close_file()

    def _cycle(self) -> None:
        now = self.clock()
        if self._writer is None:
            # After a write error (a full disk, a vanished folder): retry every RETRY_S, and
            # drop (and count) what comes meanwhile.
            self._write_batch()
            if now - self._failed_at < RETRY_S:
                return
            try:
                self._open_file()
            except OSError:
                self._failed_at = now
                self.write_errors += 1
                return
        try:
            self._write_batch()
            if self._writer is not None and now - self._flushed_at >= self.cfg.flush_s:
                self._writer.flush()  # closes the chunk: a crash loses at most flush_s
                if self._can is not None and hasattr(self._can, "file"):
                    self._can.file.flush()  # a text log's lines so far (BLF: at its close)
                self._flushed_at = now
            if self._writer is not None:
                _pack_chunk_indexes(self._writer)
            size = self._stream.tell() if self._stream is not None else 0
            if size >= self.cfg.rotate_mib * 2**20 or now - self._opened_at >= self.cfg.rotate_s:
                self._close_file()
                self._open_file()
        except OSError:
            # The file's state is unknown after a failed write: abandon it (mcap-recover
            # restores what reached the disk) and start a new one when writing works again.
            self.write_errors += 1
            self._failed_at = now
            self._abandon_file()

    def _abandon_file(self) -> None:
        self._writer = None
        self._close_can()
        if self._stream is not None:
            with contextlib.suppress(OSError):
                self._stream.close()
            self._stream = None

    def finish(self) -> None:
        """Write what is queued, the index and the summary; stop the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)


class Recorder(Protocol):
    """What takes the log's records: `McapLogger`, or the output worker's `WorkerLog`."""

    offset_ns: int

    def record(self, topic: int, t_mono_ns: int, values: tuple[Any, ...]) -> None: ...


class McapLogHandler(logging.Handler):
    """Puts the service's log lines on the ``/log`` channel."""

    def __init__(self, logger: Recorder) -> None:
        super().__init__()
        self.mcap = logger

    def emit(self, record: logging.LogRecord) -> None:
        t_mono = time.monotonic_ns()
        self.mcap.record(
            LOG,
            t_mono,
            (
                t_mono + self.mcap.offset_ns,
                record.levelno,
                record.getMessage(),
                record.name,
                record.pathname,
                record.lineno,
            ),
        )


class RecoverError(ValueError):
    """A file `recover` cannot rebuild anything from (not an MCAP, or nothing readable)."""


def recover(src: Path, dst: Path) -> dict[str, int]:
    """Rebuild a valid, indexed MCAP from a truncated one (what was fully written survives).

    The result is written to a temporary file beside ``dst`` and renamed to ``dst`` only when
    complete; ``dst`` must not be ``src`` (the caller checks, since both may be links).
    Returns counts of the messages, channels and metadata records copied.

    Raises
    ------
    RecoverError
        If ``src`` does not start as an MCAP, or holds no message that can be read.
    """
    from mcap.records import Channel, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    if mcap_library(src) is None:
        raise RecoverError(f"{src} is not an MCAP file (no MCAP header)")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out_channel: dict[int, int] = {}
    counts = {"messages": 0, "channels": 0, "metadata": 0}
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.part")
    try:
        with src.open("rb") as f_in, tmp.open("xb") as f_out:
            w = Writer(f_out, compression=CompressionType.ZSTD)
            w.start(profile="", library=f"{LIBRARY} mcap-recover")
            out_schema: dict[int, int] = {}
            try:
                for rec in StreamReader(f_in, skip_magic=False).records:
                    if isinstance(rec, Header):
                        continue
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                        out_schema[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                    elif isinstance(rec, Channel) and rec.id not in out_channel:
                        channels[rec.id] = rec
                        out_channel[rec.id] = w.register_channel(
                            rec.topic,
                            rec.message_encoding,
                            out_schema.get(rec.schema_id, 0),
                            rec.metadata,
                        )
                        counts["channels"] += 1
                    elif isinstance(rec, Message) and rec.channel_id in out_channel:
                        w.add_message(
                            out_channel[rec.channel_id],
                            rec.log_time,
                            rec.data,
                            rec.publish_time,
                            rec.sequence,
                        )
                        counts["messages"] += 1
                    elif isinstance(rec, Metadata):
                        w.add_metadata(rec.name, rec.metadata)
                        counts["metadata"] += 1
            except Exception:  # the truncated or corrupt tail: everything before it is kept
                pass
            w.finish()
        if counts["messages"] == 0:
            raise RecoverError(f"{src} holds no readable message: nothing to recover")
        os.replace(tmp, dst)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return counts
