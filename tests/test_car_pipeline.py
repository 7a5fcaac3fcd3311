"""The car pipeline on arbitrary inputs: whatever it is fed, what it publishes is physical."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from estimator_svc.adapters.can.mapping import resolve
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.car_pipeline import CarInputs, CarPipeline
from estimator_svc.runtime.service import build_pipeline

ROOT = Path(__file__).resolve().parents[1]

_cfg = cfg_mod.load(
    ROOT / "config" / "car.toml",
    overrides={"loop": {"period_ms": 10.0}, "log": {"enabled": False}},
)
_mapping = resolve(_cfg.can_spec())

finite = {"allow_nan": False, "allow_infinity": False}
period = st.fixed_dictionaries(
    {
        "wheel": st.lists(st.floats(-20.0, 400.0, **finite), min_size=4, max_size=4),
        "fresh": st.lists(st.booleans(), min_size=4, max_size=4),
        "brake": st.lists(st.floats(0.0, 6000.0, **finite), min_size=4, max_size=4),
        "drive": st.one_of(st.just(math.nan), st.floats(-4000.0, 4000.0, **finite)),
        "accel": st.floats(-15.0, 15.0, **finite),
        "speed": st.floats(0.0, 90.0, **finite),
        "valid": st.booleans(),
        "periods": st.integers(1, 80),
    }
)


def _physical(pipe: CarPipeline) -> None:
    for p in pipe.published:
        if math.isnan(p.xi):
            assert not p.valid  # no value yet: nothing may claim validity
            continue
        assert p.xi > 0.0
        assert 0.0 < p.mu <= 2.0
        assert p.xi_lo <= p.xi <= p.xi_hi
        assert p.xi_lo > 0.0


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(period, min_size=1, max_size=120))
def test_no_unphysical_value_whatever_the_inputs(steps: list[dict[str, object]]) -> None:
    pipe = build_pipeline(_cfg, _mapping)
    assert isinstance(pipe, CarPipeline)
    for s in steps:
        inp = CarInputs(
            wheel_radps=np.array(s["wheel"]),
            fresh=np.array(s["fresh"]),
            brake_nm=np.array(s["brake"]),
            drive_nm=float(s["drive"]),  # type: ignore[arg-type]
            accel_mps2=float(s["accel"]),  # type: ignore[arg-type]
            speed_mps=float(s["speed"]),  # type: ignore[arg-type]
            speed_fresh=True,
            valid=bool(s["valid"]),
        )
        res = pipe.step(inp, int(s["periods"]))  # type: ignore[call-overload]
        _physical(pipe)
        if res.reference is not None:
            assert math.isfinite(res.reference.speed_mps)
            assert math.isfinite(res.reference.sigma_mps) and res.reference.sigma_mps >= 0.0
        v = res.vehicle
        if v is not None and v.lowest is not None:
            assert v.lowest.valid and v.lowest.xi > 0.0


def test_a_steady_drive_on_random_noise_stays_physical() -> None:
    """Long runs of plausible inputs (the random search above covers the odd ones)."""
    rng = np.random.default_rng(3)
    pipe = build_pipeline(_cfg, _mapping)
    for k in range(3000):
        brake = max(0.0, 400.0 * math.sin(k / 150.0)) * np.array([0.35, 0.35, 0.15, 0.15])
        inp = CarInputs(
            wheel_radps=20.0 / 0.3 + rng.normal(0.0, 0.02, 4),
            fresh=np.ones(4, dtype=bool),
            brake_nm=brake * 2.0,
            drive_nm=math.nan,
            accel_mps2=float(-brake.sum() * 2.0 / 0.3 / 1700.0 + rng.normal(0.0, 0.05)),
            speed_mps=20.0,
            speed_fresh=True,
            valid=True,
        )
        pipe.step(inp, 1)
        _physical(pipe)
