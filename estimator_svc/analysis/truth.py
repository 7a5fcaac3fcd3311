"""Putting estimates recorded at their own times beside a ground truth, and the truth's
plateaus (road segments)."""

from __future__ import annotations

import numpy as np

from sim_ecu.scenarios import Scenario


def plateaus(scenario: Scenario, end_s: float | None = None) -> list[tuple[float, float, str]]:
    """The scenario's road segments as (start [s], end [s], label), cut at ``end_s`` (a run
    shorter than the scenario, or a repeated scenario counted once)."""
    starts = [s.start_s for s in scenario.road]
    ends = starts[1:] + [scenario.duration_s]
    segs = [(a, b, s.label) for a, b, s in zip(starts, ends, scenario.road, strict=True)]
    if end_s is None:
        return segs
    return [(a, min(b, end_s), label) for a, b, label in segs if a < end_s]


def latest_at(record_t_s: np.ndarray, truth_t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each truth sample, the index of the last record at or before it, and whether there
    was none yet (the index then points at the first record, which must not be used).

    Parameters
    ----------
    record_t_s : ndarray (N,)
        Times of the records, increasing [s].
    truth_t_s : ndarray (K,)
        Times of the truth samples, on the same clock [s].
    """
    k = np.clip(np.searchsorted(record_t_s, truth_t_s, side="right") - 1, 0, len(record_t_s) - 1)
    return k, record_t_s[k] > truth_t_s
