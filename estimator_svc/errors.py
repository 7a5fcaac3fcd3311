"""Errors that every layer may raise and the command line reports in one line."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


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
