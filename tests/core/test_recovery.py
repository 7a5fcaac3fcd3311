"""xi recovery on synthetic inputs, and the surface classes."""

import math

import numpy as np
import pytest

from estimator_svc.core import recovery as rec
from estimator_svc.core.model import stribeck
from estimator_svc.core.params import paper_parameters

H = 1e-3
E1 = 686.7


def _ctx(sigma_s: float = 1e-4) -> rec.RecoveryContext:
    return rec.RecoveryContext(
        params=paper_parameters(),
        period_s=H,
        e1=E1,
        smoothing_s=0.02,
        dvr_ds=42.0,
        dz_ds=0.1456,
        sliding_sigma_mps=sigma_s,
        vr_slow_sigma_mps=0.0,
        vr_slow_time_s=0.2,
        self_gain=(0.0, 0.0),
        correction_smoothing_s=0.01,
        r_design=(sigma_s / E1) ** 2 / 10,
        block_steps=10,
    )


def _sig(nu: float, vr: float, z: float, settled: bool = True) -> rec.ObserverSignals:
    """An observer step with the given injection, slip and bristle state, a noise-free
    sliding output at zero and a wheel at 80 rad/s."""
    return rec.ObserverSignals(
        nu=nu, vr=vr, z=z, s_meas=0.0, s_hat=0.0, wheel_abs_radps=80.0, fresh=True, settled=settled
    )


def _run(xi_of, steps: int, vr: float = 0.5, z: float = 9e-4, settled: bool = True):
    cfg = rec.default_recovery_config()
    ctx = _ctx()
    st = rec.initial_recovery_state(cfg, 0.0, ctx)
    p = paper_parameters()
    out = []
    for k in range(steps):
        xi = xi_of(k * H)
        nu = E1 * xi * abs(vr) * z / stribeck(vr, p)
        st, e = rec.step(st, _sig(nu, vr, z, settled), cfg, ctx)
        out.append(e)
    return out


def test_integral_kf_recovers_a_constant_xi_and_follows_a_step() -> None:
    out = _run(lambda t: 4.0 if t < 1.0 else 1.0, 2000)
    # Exact synthetic f3 = xi phi: the Kalman filter converges on it asymptotically; 0.9 s
    # after the start (and 1 s after the change) it is within 1e-5 of the truth.
    assert out[900].xi == pytest.approx(4.0, rel=1e-5)
    assert out[1999].xi == pytest.approx(1.0, rel=1e-5)
    # The change is detected and re-learnt within 0.3 s.
    late = [abs(e.xi - 1.0) for e in out[1300:2000]]
    assert max(late) < 0.01
    assert out[900].valid and out[1999].valid
    assert out[1999].xi_lo <= 1.0 <= out[1999].xi_hi


def _consistent(
    st: np.ndarray, vr: float, steps: int, cfg: rec.RecoveryConfig, ctx: rec.RecoveryContext
) -> tuple[np.ndarray, rec.Estimate]:
    """``steps`` steps of injection consistent with xi = 2.5 at slip vr and z = 9e-4."""
    nu = E1 * 2.5 * vr * 9e-4 / stribeck(vr, paper_parameters())
    for _ in range(steps):
        st, e = rec.step(st, _sig(nu, vr, 9e-4, True), cfg, ctx)
    return st, e


def test_xi_is_held_and_flagged_when_not_observable() -> None:
    cfg = rec.default_recovery_config()
    ctx = _ctx()
    st = rec.initial_recovery_state(cfg, 0.0, ctx)
    st, e = _consistent(st, 0.5, 800, cfg, ctx)
    learnt = e.xi
    # The slip drops below the observability threshold (consistent data, 200 steps = ten
    # smoothing times) ...
    st, e = _consistent(st, 0.001, 200, cfg, ctx)
    held = e.xi
    assert held == pytest.approx(learnt, rel=1e-3)
    for _ in range(1500):
        # ... and then, whatever the injection says, xi does not move.
        st, e = rec.step(st, _sig(123.0, 0.001, 9e-4, True), cfg, ctx)
        assert not e.observable and not e.valid
    assert e.xi == held
    # and its uncertainty grows while the road is not seen.
    assert e.rel_std > 0.05


@pytest.mark.parametrize(
    ("xi", "cls"),
    [
        (1.0, rec.SurfaceClass.DRY),
        (2.5, rec.SurfaceClass.WET),
        (4.0, rec.SurfaceClass.SNOW),
        (8.0, rec.SurfaceClass.ICE),
        (1.5, rec.SurfaceClass.DRY),
        (1.6, rec.SurfaceClass.WET),
    ],
)
def test_surface_classes(xi: float, cls: rec.SurfaceClass) -> None:
    assert rec.classify_surface(xi, True) is cls
    assert rec.classify_surface(xi, False) is rec.SurfaceClass.UNKNOWN


def test_classify_rejects_non_finite() -> None:
    assert rec.classify_surface(math.nan, True) is rec.SurfaceClass.UNKNOWN


def test_config_validation_names_the_field() -> None:
    cfg = rec.default_recovery_config()
    with pytest.raises(ValueError, match="block_s"):
        rec.RecoveryConfig(**{**cfg.__dict__, "block_s": 0.0})
    with pytest.raises(ValueError, match="smoothing_s"):
        rec.RecoveryConfig(**{**cfg.__dict__, "smoothing_s": -1.0})
    assert np.isfinite(cfg.cusum_threshold)


def _run_states(xi_of, steps: int, vr: float = 0.5, z: float = 9e-4):
    """(changes detected so far, xi_hat) per step on exact synthetic data."""
    cfg = rec.default_recovery_config()
    ctx = _ctx()
    st = rec.initial_recovery_state(cfg, 0.0, ctx)
    p = paper_parameters()
    changes, xi_hat = [], []
    for k in range(steps):
        nu = E1 * xi_of(k * H) * abs(vr) * z / stribeck(vr, p)
        st, e = rec.step(st, _sig(nu, vr, z, True), cfg, ctx)
        changes.append(rec.changes(st))
        xi_hat.append(e.xi)
    return np.array(changes), np.array(xi_hat)


@pytest.mark.parametrize(("new", "jumps"), [(1.0, True), (400.0, False)])
def test_a_detected_step_starts_at_the_blocks_ratio_when_plausible(new: float, jumps: bool) -> None:
    changes, xi_hat = _run_states(lambda t: 4.0 if t < 1.0 else new, 1100)
    alarm = int(np.argmax(changes > changes[999]))
    assert alarm > 1000  # the step is detected after it happens
    moved = (xi_hat[alarm] - xi_hat[alarm - 1]) / (new - 4.0)
    if jumps:
        # The alarm block's ratio lies 40% of the way to the new level (its smoothed
        # injection is still turning); without the jump the estimate moves ~1% there.
        assert moved > 0.25
    else:
        # A tenfold step puts the alarm block's ratio near 40, outside the plausible range
        # (0.5-16): the re-opened filter finds the level from the next blocks instead.
        assert moved < 0.05
