"""Run the estimator offline over sampled measurements.

Used by ``estimator-svc simulate``, the benchmarks and the tests. The loop
calls exactly the core's ``estimator.step``, one observer period at a time.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from estimator_svc.core import estimator as est_mod
from estimator_svc.core import observer as obs
from estimator_svc.core.design import NoiseSpec, SlidingOutput
from estimator_svc.core.model import ModelKind
from estimator_svc.core.params import QuarterVehicleParams


@dataclass(frozen=True)
class EstimatorRun:
    """Per-step record of one estimator run (arrays of length K)."""

    t_s: np.ndarray
    x_hat: np.ndarray
    """Estimate as the paper's five states [v, ww, wr, th, z], shape (K, 5)."""
    nu: np.ndarray
    f3_hat: np.ndarray
    xi: np.ndarray
    xi_lo: np.ndarray
    xi_hi: np.ndarray
    mu: np.ndarray
    rel_std: np.ndarray
    observable: np.ndarray
    valid: np.ndarray
    settled: np.ndarray
    e_sliding: np.ndarray
    in_sliding_set: np.ndarray
    acquisitions: int
    surface_changes: int


def model_state(est: est_mod.Estimator, x5: tuple[float, ...] | np.ndarray) -> np.ndarray:
    """Map a five-state vector [v, ww, wr, th, z] to the estimator's model coordinates."""
    x5 = np.asarray(x5, dtype=float)
    if est.design.ss.kind is ModelKind.FULL:
        return x5
    return np.array([x5[0], x5[2], x5[4]])


def run_estimator(
    est: est_mod.Estimator,
    t_s: np.ndarray,
    v_mps: np.ndarray,
    wr_radps: np.ndarray,
    tb_nm: np.ndarray,
    fresh_sliding: np.ndarray,
    x0_full: tuple[float, ...] | np.ndarray | None = None,
    progress: Callable[[int], None] | None = None,
) -> EstimatorRun:
    """Step the estimator over measurements taken at its own period.

    Parameters
    ----------
    est : Estimator
        Built estimator.
    t_s : ndarray (K,)
        Step times [s].
    v_mps, wr_radps, tb_nm : ndarray (K,)
        Measurements (held between samples).
    fresh_sliding : ndarray of bool (K,)
        Whether the sliding output has a fresh sample at each step.
    x0_full : sequence of 5 floats, optional
        Initial estimate [v, ww, wr, th, z]; from the first measurement if omitted.
    progress : callable, optional
        Called with the number of steps done, every 1000 steps.
    """
    k_total = t_s.shape[0]
    first = obs.Measurement(float(v_mps[0]), float(wr_radps[0]), float(tb_nm[0]), True)
    x0 = None if x0_full is None else model_state(est, x0_full)
    st = est_mod.initial_state(est, first, x0)
    out = {name: np.empty(k_total) for name in ("nu", "f3", "xi", "lo", "hi", "mu", "rel", "e")}
    flags = {name: np.zeros(k_total, dtype=bool) for name in ("obs", "valid", "settled", "inset")}
    x_hat = np.empty((k_total, 5))
    x_hat[0] = est_mod.full_state(est, st.x, float(tb_nm[0]), 0.0)
    for name in out:
        out[name][0] = np.nan
    out["xi"][0] = est.recovery.xi_prior
    for k in range(1, k_total):
        m = obs.Measurement(
            float(v_mps[k]), float(wr_radps[k]), float(tb_nm[k]), bool(fresh_sliding[k])
        )
        st, o = est_mod.step(st, m, est)
        e = o.estimate
        out["nu"][k] = o.nu
        out["f3"][k] = e.f3
        out["xi"][k] = e.xi
        out["lo"][k] = e.xi_lo
        out["hi"][k] = e.xi_hi
        out["mu"][k] = e.mu
        out["rel"][k] = e.rel_std
        out["e"][k] = o.e_sliding
        flags["obs"][k] = bool(e.observable)
        flags["valid"][k] = bool(e.valid)
        flags["settled"][k] = bool(o.settled)
        flags["inset"][k] = bool(o.in_sliding_set)
        x_hat[k] = est_mod.full_state(est, o.x, float(tb_nm[k]), float(e.f3))
        if progress is not None and k % 1000 == 0:
            progress(1000)
    return EstimatorRun(
        t_s=t_s,
        x_hat=x_hat,
        nu=out["nu"],
        f3_hat=out["f3"],
        xi=out["xi"],
        xi_lo=out["lo"],
        xi_hi=out["hi"],
        mu=out["mu"],
        rel_std=out["rel"],
        observable=flags["obs"],
        valid=flags["valid"],
        settled=flags["settled"],
        e_sliding=out["e"],
        in_sliding_set=flags["inset"],
        acquisitions=int(st.acquisitions),
        surface_changes=int(st.changes),
    )


def build(
    kind: est_mod.EstimatorKind,
    rate_hz: float,
    noise: NoiseSpec,
    params: QuarterVehicleParams,
    model: ModelKind = ModelKind.RIGID,
    sliding: SlidingOutput = SlidingOutput.WHEEL_SPEED,
    joint: bool = False,
) -> est_mod.Estimator:
    """Build an estimator with the project's defaults (and the joint filter beside the
    observer if ``joint``)."""
    cfg = est_mod.default_config(kind, rate_hz, noise, model, sliding)
    return est_mod.build_estimator(est_mod.with_joint(cfg) if joint else cfg, params)
