"""Errors that every layer may raise and the command line reports in one line."""

from __future__ import annotations

import argparse
import math
import tempfile
from collections.abc import Callable
from pathlib import Path

MESSAGE_LIMIT = 300
"""Longest text of a library's error quoted in one of our lines [characters]."""


def one_line(text: str, limit: int = MESSAGE_LIMIT) -> str:
    """A library's error text as one printable line: whitespace runs folded to a space, other
    unprintable characters (bytes of a damaged file quoted back) as ``?``, cut at ``limit``."""
    folded = " ".join(text.split())
    clean = "".join(c if c.isprintable() else "?" for c in folded)
    return clean if len(clean) <= limit else clean[: limit - 3] + "..."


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


class UsageError(ValueError):
    """A user's mistake that a command finds after parsing (a path, a file's content, a
    value): reported in one line with exit status 2."""


USAGE = 2
"""Exit status for a user's mistake (as argparse uses for a bad option)."""
FAULT = 1
"""Exit status for a fault while working."""
INTERRUPTED = 130
"""Exit status after Ctrl-C (128 + SIGINT, as a shell reports it)."""
DEBUG_ENV = "ESTIMATOR_SVC_DEBUG"
"""Set (to 1) by ``--debug``, for the processes a command starts."""


def add_debug_option(
    parser: argparse.ArgumentParser,
    sub: argparse._SubParsersAction,
) -> None:
    """``--debug``, before or after the sub-command (call once every sub-command is added)."""
    text = "show the traceback of an unexpected error"
    parser.add_argument("--debug", action="store_true", help=text)
    for cmd in sub.choices.values():  # SUPPRESS: not given there, the top level's value stands
        cmd.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=text)


def error_boundary(prog: str, command: Callable[[], int], debug: bool) -> int:
    """Run a command, answering whatever escapes it in one line on standard error: a user's
    mistake (`ConfigError` as ``PROG: config error: ...``, `UsageError`) with status 2,
    Ctrl-C with 130, anything else as a fault with status 1. With ``debug``, faults keep their
    traceback."""
    from estimator_svc.console import error_line as say

    try:
        return command()
    except KeyboardInterrupt:
        say(f"{prog}: interrupted")
        return INTERRUPTED
    except ConfigError as exc:  # the same words in every command, as journald shows them
        if debug:
            raise
        say(f"{prog.split()[0]}: config error: {exc}")
        return USAGE
    except UsageError as exc:
        if debug:
            raise
        say(f"{prog}: {exc}")
        return USAGE
    except Exception as exc:
        if debug:
            raise
        text = one_line(str(exc)) or "no message"
        say(f"{prog}: {type(exc).__name__}: {text} (--debug shows where)")
        return FAULT
