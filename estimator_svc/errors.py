"""Errors that every layer may raise and the command line reports in one line."""

from __future__ import annotations

import argparse
import math
import tempfile
from collections.abc import Callable
from pathlib import Path


class ConfigError(ValueError):
    """A configuration that the service refuses; the message names the key.

    Parameters
    ----------
    key : str
        The configuration key at fault, dotted (``loop.period_ms``); empty for the file
        itself.
    reason : str
        What is wrong, folded into one line.
    """

    def __init__(self, key: str, reason: str) -> None:
        reason = " ".join(reason.splitlines())  # one line, whatever a library's text holds
        super().__init__(f"{key}: {reason}" if key else reason)
        self.key = key
        self.reason = reason


def number_in(
    lo: float,
    hi: float,
    *,
    lo_open: bool = False,
    integer: bool = False,
) -> Callable[[str], float]:
    """An argparse ``type`` for a finite number in [lo, hi] (or (lo, hi] with ``lo_open``):
    a value outside it, nan, inf or text is a user error, answered in one line at parse time.
    """

    def parse(text: str) -> float:
        try:
            value = float(int(text)) if integer else float(text)
        except ValueError:
            kind = "an integer" if integer else "a number"
            raise argparse.ArgumentTypeError(f"must be {kind}, got {text!r}") from None
        inside = (lo < value if lo_open else lo <= value) and value <= hi
        if not (math.isfinite(value) and inside):
            left = "(" if lo_open else "["
            low, high = (f"{int(lo)}", f"{int(hi)}") if integer else (f"{lo:g}", f"{hi:g}")
            raise argparse.ArgumentTypeError(f"must be in {left}{low}, {high}], got {text}")
        return int(value) if integer else value

    return parse


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def out_problem(path: Path, folder: bool) -> str | None:
    """Why ``path`` cannot take this command's output (a folder, or a file), checked before the
    work starts so that no result is lost at the end; None if it can."""
    if folder and path.exists() and not path.is_dir():
        return f"--out {path} exists and is not a folder"
    if not folder and path.is_dir():
        return f"{path} is a folder, not a file"
    base = _nearest_existing(path if folder else path.parent)
    if not base.is_dir():
        return f"{path}: {base} is not a folder"
    try:  # what the file system says, not the permission bits (root passes those)
        with tempfile.TemporaryFile(dir=base):
            pass
    except OSError as exc:
        return f"{path}: cannot write in {base} ({exc.strerror or exc})"
    return None
