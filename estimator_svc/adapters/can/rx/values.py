"""Per signal: the DBC's invalid value, its range and finiteness.

A mapped signal carrying its ``GenSigInvalidValue`` (or a raw code its value table names as
no value: a fault, no data, unknown) or lying outside its DBC range
makes its input unavailable at once, until a good value arrives; so does a value that
is not finite after conversion.
"""

from __future__ import annotations

import math

from ..mapping import Binding
from .stats import RxStats


def physical(binding: Binding, raw: float, stats: RxStats) -> float | None:
    """The raw value in the observer's unit, or None (counted) if it is not usable."""
    check = binding.signal
    if (check.invalid_raw is not None and raw == check.invalid_raw) or (
        check.unavailable_raw and int(raw) in check.unavailable_raw
    ):
        stats.invalid_values += 1
        return None
    phys = check.physical(float(raw))
    if not check.in_range(phys):
        stats.out_of_range += 1
        return None
    value = phys * binding.factor
    if not math.isfinite(value):
        stats.non_finite += 1
        return None
    return value
