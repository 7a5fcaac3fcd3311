"""Accuracy metrics of an estimate of xi against the ground truth.

A plateau is a stretch of constant road adhesion (one road segment of the
scenario). Per plateau:

* ``median_err``, ``p95_err``: of |xi_hat - xi| / xi over the samples at
  which the estimator reports xi as observable;
* ``p95_settled_err``: the 95th percentile over the observable samples after
  the settling time (the spread once converged; the convergence itself is
  measured by the settling time);
* ``median_err_valid``: the same over the samples published as valid;
* ``observable_fraction``, ``valid_fraction``: of the plateau's samples;
* ``settling_s``: from the reference time (the later of the plateau start
  and its first observable sample, counting only samples at which the
  observer is settled where that is given) until the estimate stays within
  `SETTLE_BAND` for the rest of the plateau's observable samples; None if it
  never does. (At start-up, before the brake is applied, noise on the slip
  estimate can flag a sample observable while the observer has not converged:
  the clock does not start there.)
* ``delay_s``: after a surface change, the time until xi_hat (through a
  centred running median of `DELAY_MEDIAN_S`, which removes chattering spikes
  and adds no lag to a monotone step) first crosses half way from the old to
  the new value; None if it never does;
* ``chattering_per_s``: total variation of xi_hat per second over the
  settled part of the plateau (the second half if it never settles);
* ``coverage``: fraction of valid samples whose band contains the truth.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

SETTLE_BAND = 0.10
"""Relative error within which the estimate counts as settled [-]."""

DELAY_MEDIAN_S = 0.05
"""Window of the running median applied before measuring the delay [s]."""


def _running_median(x: np.ndarray, half: int) -> np.ndarray:
    """Centred running median over 2 half + 1 samples (shorter at the ends)."""
    if half <= 0:
        return x
    padded = np.pad(x, half, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
    return np.median(windows, axis=1)


@dataclass(frozen=True)
class PlateauMetrics:
    """Accuracy on one plateau (see the module docstring)."""

    label: str
    start_s: float
    end_s: float
    xi: float
    observable_fraction: float
    valid_fraction: float
    median_err: float | None
    p95_err: float | None
    p95_settled_err: float | None
    median_err_valid: float | None
    settling_s: float | None
    delay_s: float | None
    chattering_per_s: float | None
    coverage: float | None
    valid_samples: int

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form."""
        return asdict(self)


@dataclass(frozen=True)
class RunMetrics:
    """Accuracy over one run."""

    plateaus: tuple[PlateauMetrics, ...]
    observable_fraction: float
    valid_fraction: float
    coverage: float | None
    non_finite: int
    observer_settled_s: float | None = None
    """Time of the first observable sample of a settled observer [s]: where the first
    plateau's settling clock starts (None without the settled flag, or if never)."""

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form."""
        return {
            "plateaus": [p.as_dict() for p in self.plateaus],
            "observable_fraction": self.observable_fraction,
            "valid_fraction": self.valid_fraction,
            "coverage": self.coverage,
            "non_finite": self.non_finite,
            "observer_settled_s": self.observer_settled_s,
        }


def _q(values: np.ndarray, pct: float) -> float | None:
    return float(np.percentile(values, pct)) if values.size else None


def plateau_metrics(
    t_s: np.ndarray,
    xi_true: np.ndarray,
    xi_hat: np.ndarray,
    xi_lo: np.ndarray,
    xi_hi: np.ndarray,
    observable: np.ndarray,
    valid: np.ndarray,
    start_s: float,
    end_s: float,
    label: str,
    previous_xi: float | None,
    settled: np.ndarray | None = None,
) -> PlateauMetrics:
    """Metrics of one plateau [start_s, end_s); ``settled`` (optional) gates the
    settling clock's start."""
    m = (t_s >= start_s) & (t_s < end_s)
    idx = np.flatnonzero(m)
    xi = float(np.median(xi_true[m]))
    err = np.abs(xi_hat - xi_true) / xi_true
    obs = m & observable
    val = m & valid
    obs_idx = np.flatnonzero(obs)
    settling: float | None = None
    settled_from: float | None = None
    chatter_from = start_s + 0.5 * (end_s - start_s)
    ref_idx = obs_idx if settled is None else np.flatnonzero(obs & settled)
    if ref_idx.size:
        t_ref = max(start_s, float(t_s[ref_idx[0]]))
        bad = obs_idx[err[obs_idx] > SETTLE_BAND]
        if bad.size == 0:
            settling = 0.0
            chatter_from = t_ref
            settled_from = t_ref
        elif bad[-1] != obs_idx[-1]:
            # Errors before the reference (an observer still converging) cost no time.
            settling = max(float(t_s[bad[-1]]) - t_ref, 0.0)
            chatter_from = max(float(t_s[bad[-1]]), t_ref)
            settled_from = chatter_from
    delay: float | None = None
    if previous_xi is not None and previous_xi != xi and idx.size > 1:
        half = 0.5 * (previous_xi + xi)
        dt = float(t_s[1] - t_s[0])
        smooth = _running_median(xi_hat[idx], int(round(0.5 * DELAY_MEDIAN_S / dt)))
        crossed = (smooth - half) * np.sign(xi - previous_xi) >= 0.0
        if crossed.any():
            delay = float(t_s[idx[np.argmax(crossed)]] - start_s)
    seg = m & (t_s >= chatter_from)
    seg_idx = np.flatnonzero(seg)
    chatter: float | None = None
    if seg_idx.size > 2:
        span = float(t_s[seg_idx[-1]] - t_s[seg_idx[0]])
        if span > 0.0:
            chatter = float(np.sum(np.abs(np.diff(xi_hat[seg_idx]))) / span)
    coverage = None
    if val.any():
        inside = (xi_lo[val] <= xi_true[val]) & (xi_true[val] <= xi_hi[val])
        coverage = float(np.mean(inside))
    return PlateauMetrics(
        label=label,
        start_s=start_s,
        end_s=end_s,
        xi=xi,
        observable_fraction=float(obs.sum() / max(m.sum(), 1)),
        valid_fraction=float(val.sum() / max(m.sum(), 1)),
        median_err=_q(err[obs], 50.0),
        p95_err=_q(err[obs], 95.0),
        p95_settled_err=None if settled_from is None else _q(err[obs & (t_s > settled_from)], 95.0),
        median_err_valid=_q(err[val], 50.0),
        settling_s=settling,
        delay_s=delay,
        chattering_per_s=chatter,
        coverage=coverage,
        valid_samples=int(val.sum()),
    )


def run_metrics(
    t_s: np.ndarray,
    xi_true: np.ndarray,
    xi_hat: np.ndarray,
    xi_lo: np.ndarray,
    xi_hi: np.ndarray,
    observable: np.ndarray,
    valid: np.ndarray,
    segments: list[tuple[float, float, str]],
    extra_non_finite: int = 0,
    settled: np.ndarray | None = None,
) -> RunMetrics:
    """Metrics of a run over its road segments [(start, end, label), ...]; ``settled``
    (the observer's convergence flag, optional) gates the settling clock's start."""
    plateaus = []
    previous: float | None = None
    for start, end, label in segments:
        pm = plateau_metrics(
            t_s,
            xi_true,
            xi_hat,
            xi_lo,
            xi_hi,
            observable,
            valid,
            start,
            end,
            label,
            previous,
            settled,
        )
        plateaus.append(pm)
        previous = pm.xi
    coverage = None
    if valid.any():
        coverage = float(
            np.mean((xi_lo[valid] <= xi_true[valid]) & (xi_true[valid] <= xi_hi[valid]))
        )
    non_finite = int(np.count_nonzero(~np.isfinite(xi_hat[1:]))) + extra_non_finite
    settled_at = None
    if settled is not None and (observable & settled).any():
        settled_at = float(t_s[np.argmax(observable & settled)])
    return RunMetrics(
        tuple(plateaus),
        float(np.mean(observable)),
        float(np.mean(valid)),
        coverage,
        non_finite,
        settled_at,
    )
