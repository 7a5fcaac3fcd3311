"""Writing a user's output files: whole or not at all."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(dst: Path) -> Iterator[Path]:
    """A temporary path beside ``dst`` to write to; renamed to ``dst`` only on success.

    An interrupted or failed write leaves ``dst`` as it was (the partial file is removed), and
    so does a writer that chose to write nothing. The temporary name keeps ``dst``'s suffix,
    for writers that choose a format by it.
    """
    tmp = part_name(dst)
    try:
        yield tmp
        if tmp.exists():
            os.replace(tmp, dst)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def part_name(dst: Path) -> Path:
    """The hidden name a file is written under until it is whole (its suffix kept)."""
    return dst.with_name(f".{dst.stem}.{os.getpid()}.part{dst.suffix}")
