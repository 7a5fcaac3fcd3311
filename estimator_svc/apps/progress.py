"""Progress bars (tqdm, from the ``analysis`` extra) that can be switched off and fed from
several stages; without tqdm installed there is simply no bar."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any


class _NoBar:
    """Stands in for a bar that is not drawn."""

    def update(self, units: int) -> None:
        pass

    def close(self) -> None:
        pass


def bar(total: int | None, desc: str, enabled: bool, **kwargs: Any) -> Any:
    """A tqdm bar on standard error, or one that draws nothing (disabled, standard error not a
    terminal, or tqdm not installed)."""
    if not (enabled and sys.stderr.isatty()):
        return _NoBar()
    try:
        from tqdm import tqdm
    except ImportError:
        return _NoBar()
    return tqdm(total=total, desc=desc, leave=False, dynamic_ncols=True, **kwargs)


class Progress:
    """One bar over a known number of work units.

    Parameters
    ----------
    total : int
        Work units in all.
    enabled : bool
        Draw the bar (on standard error) only if True and standard error is a terminal.
    desc : str
        Label of the bar.
    """

    def __init__(self, total: int, enabled: bool, desc: str) -> None:
        self._bar = bar(total, desc, enabled, unit="step")
        self._done_part = 0

    def advance(self, units: int) -> None:
        """Count ``units`` more done."""
        self._bar.update(units)

    def fraction_callback(self, part_units: int) -> Callable[[float], None]:
        """A callback that reports a fraction of a part of ``part_units`` units."""
        self._done_part = 0

        def report(fraction: float) -> None:
            done = int(fraction * part_units)
            if done > self._done_part:
                self._bar.update(done - self._done_part)
                self._done_part = done

        return report

    def complete_part(self, part_units: int) -> None:
        """Finish the part the last fraction callback reported on."""
        if part_units > self._done_part:
            self._bar.update(part_units - self._done_part)
        self._done_part = 0

    def close(self) -> None:
        """Remove the bar."""
        self._bar.close()
