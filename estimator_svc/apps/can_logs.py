"""Recorded CAN frames as they come from the field: by content, in any case of suffix, with
malformed lines skipped and counted.

* An MCAP is known by its magic bytes, whatever its name.
* A candump log (``(1700000000.000000) can0 123#0011...``) is known by its first frame line,
  whatever its name (``.log``, ``.candump``, ``.txt``). Lines that are not frames (a comment,
  a truncated line, ``(nan)``, ``#ZZ``) are skipped and counted; python-can parses the rest.
  So are python-can's CSV logs (its ASC and TRC readers skip such lines themselves).
* Anything else goes to python-can's reader for its suffix, lower-cased. Where that reader
  fails on the content, reading stops there with `LogError`: one line saying what and where.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from estimator_svc.adapters.mcap_log import CAN_FORMATS, on_the_microsecond
from estimator_svc.errors import UsageError, one_line

MCAP_MAGIC = b"\x89MCAP"

CANDUMP_LINE = re.compile(
    r"\s*\(\d+(?:\.\d*)?\)\s+\S+\s+[0-9A-Fa-f]{1,8}#"
    r"(?:#[0-9A-Fa-f])?(?:(?:[0-9A-Fa-f]{2})*|[Rr]\d{0,2})(?:\s+[RrTt])?\s*"
)
"""One frame line of ``candump -L``, whole: a finite decimal stamp, an interface, a hex ID, and
whole bytes of hex data (FD: ``##F`` then data; remote: ``R`` and a length)."""

CSV_LINE = re.compile(
    r"\s*[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?,(?:0[xX])?[0-9A-Fa-f]{1,8},[01],[01],[01],\d{1,2},"
    r"[A-Za-z0-9+/]*={0,2}\s*"
)
"""One frame line of python-can's CSV format (after its header line): timestamp, hex ID, the
extended, remote and error flags, the length, and the data in base64."""

SNIFF_LINES = 20
"""Lines looked at for a candump frame before a text file counts as not candump."""


class LogError(ValueError):
    """A recording that cannot be read (or read on): the message is one line."""


@dataclass
class Skipped:
    """Lines of a candump log that were not frames."""

    lines: int = 0
    first_line: int | None = None
    """1-based number of the first skipped line."""


def kind_of(path: Path) -> str:
    """``"mcap"``, ``"candump"`` or the lower-case suffix python-can reads it by."""
    with path.open("rb") as f:
        head = f.read(4096)
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        text = ""
    lines = [line for line in text.splitlines()[:SNIFF_LINES] if line.strip()]
    if lines and any(CANDUMP_LINE.fullmatch(line) for line in lines):
        return "candump"
    return path.suffix.lower()


def _frame_lines(
    path: Path, pattern: re.Pattern[str], skipped: Skipped, header: int = 0
) -> Iterator[str]:
    """The lines of a text log that are whole frames (and its first ``header`` lines)."""
    with path.open("r", encoding="utf-8", errors="replace") as f:
        for number, line in enumerate(f, start=1):
            if number <= header or pattern.fullmatch(line.rstrip("\n")):
                yield line
            elif line.strip():
                skipped.lines += 1
                if skipped.first_line is None:
                    skipped.first_line = number


def frames_of(path: Path, skipped: Skipped | None = None) -> Iterator[can.Message]:
    """The frames of a CAN log (not an MCAP), in file order."""
    kind = kind_of(path)
    if kind == "mcap":
        raise LogError(f"{path.name}: an MCAP, not a CAN log")
    skipped = skipped if skipped is not None else Skipped()
    if kind == "candump":
        reader: Iterable[can.Message] = can.CanutilsLogReader(
            _frame_lines(path, CANDUMP_LINE, skipped)  # type: ignore[arg-type]
        )
        yield from reader
        return
    if kind == ".csv":  # python-can's reader stops at the first line it cannot split
        lines = _frame_lines(path, CSV_LINE, skipped, header=1)
        yield from _read(path, lambda: can.CSVReader(lines))  # type: ignore[arg-type]
        return
    readers = can.io.player.MESSAGE_READERS
    if kind not in readers:
        known = ", ".join(sorted(k for k in readers if k))
        raise LogError(f"{path.name}: not a CAN log python-can reads ({known}, or candump text)")
    yield from _read(path, lambda: readers[kind](str(path)))


def _well_formed(msg: Any) -> bool:
    """Whether a reader's message has a numeric time, an integer ID and bytes of data (a
    damaged sqlite log can hold NULLs and text in any column)."""
    return (
        isinstance(msg, can.Message)
        and isinstance(msg.timestamp, int | float)
        and isinstance(msg.arbitration_id, int)
        and isinstance(msg.data, bytes | bytearray)
    )


def _read(path: Path, open_reader: Callable[[], Any]) -> Iterator[can.Message]:
    """The frames of a python-can reader, or `LogError` where it (or opening it) fails on the
    content."""
    count = 0
    try:
        with open_reader() as reader:
            for msg in reader:
                if not _well_formed(msg):
                    raise ValueError(f"frame {count + 1} has no time, ID or data")
                count += 1
                yield msg
    except Exception as exc:  # a damaged file fails in each reader's own way: ValueError,
        # struct.error, zlib.error (BLF), BLFParseError, sqlite3.Error, ImportError (MF4), ...
        what = one_line(str(exc)) or type(exc).__name__
        raise LogError(f"{path.name}: unreadable after {count} frames ({what})") from None


EXPORT_FORMATS = {("log" if k == "candump" else k): v for k, v in CAN_FORMATS.items()}
"""``export --format``: the recorder's formats, candump spelt ``log`` as its suffix is; the
suffix is how python-can's `can.Logger` picks its writer."""


def write_log(frames: Iterable[can.Message], out: Path) -> int:
    """Write frames to ``out`` through python-can's writer for its suffix, their times to the
    microsecond; returns how many. ``out`` appears whole or not at all, and not at all
    without a frame (`UsageError`: a file that was there stays as it was)."""
    from estimator_svc.files import atomic_path

    count = 0
    # The temporary name keeps the suffix, by which python-can picks the writer.
    with atomic_path(out) as tmp, can.Logger(str(tmp)) as writer:
        for msg in frames:
            msg.timestamp = on_the_microsecond(msg.timestamp)
            writer.on_message_received(msg)
            count += 1
        if count == 0:
            raise UsageError("no frame to write")
    return count


def export_mcap(mcap_path: Path, out: Path, fmt: str) -> int:
    """Write the frames a service MCAP received (``/can/rx``, with their receive times) to
    ``out`` as a CAN log in ``fmt`` (`EXPORT_FORMATS`), through python-can's writer for it;
    returns how many. `UsageError` for an ``out`` not named as the format is, or an MCAP
    without a received frame."""
    from .playback import received_frames

    if out.suffix.lower() != EXPORT_FORMATS[fmt]:
        raise UsageError(f"--out {out} must end in {EXPORT_FORMATS[fmt]} for {fmt}")
    try:
        return write_log(received_frames(mcap_path), out)
    except UsageError:
        raise UsageError(
            f"{mcap_path} has no received frame (/can/rx): nothing to export"
        ) from None
