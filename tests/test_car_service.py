"""A whole car through the service: the simulated car's frames in, every corner, the car's
friction and its ground speed out on CAN, driven period by period with an explicit clock."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from estimator_svc.core.vehicle import CORNERS
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.car_pipeline import CarPipeline
from estimator_svc.runtime.service import DERIVED_SPEED_NOTICE, Service
from sim_ecu.car_ecu import CarEcu, CarEcuConfig
from sim_ecu.car_scenarios import get_car_scenario
from sim_ecu.car_sensors import default_car_sensors
from sim_ecu.scenarios import NoiseModel

from .conftest import car_truth_of
from .test_service import MS, ScriptedBus

ROOT = Path(__file__).resolve().parents[1]
PERIOD_MS = 10.0
"""The loop at 100 Hz: the 7.5 s drive in 750 periods."""


def _drive(
    scenario: str, reference: dict[str, object], gnss: bool, speed_signal: str | None = None
) -> tuple[Service, ScriptedBus, CarEcu]:
    overrides: dict[str, object] = {
        "bus": {"interface": "virtual"},
        "loop": {"period_ms": PERIOD_MS},
        "log": {"enabled": False},
        "zenoh": {"enabled": False},
        "reference": reference,
    }
    if speed_signal is not None:
        overrides["inputs"] = {"vehicle_speed": {"signal": speed_signal}}
    cfg = cfg_mod.load(ROOT / "config" / "car.toml", overrides=overrides)
    sc = get_car_scenario(scenario)
    ecu = CarEcu(
        CarEcuConfig(sc, default_car_sensors(NoiseModel.REALISTIC, 1), gnss=gnss),
        car_truth_of(scenario),
    )
    bus = ScriptedBus()
    svc = Service(cfg, bus=bus)
    frames = iter(ecu.schedule())
    pending = next(frames, None)
    n = int(round(sc.duration_s * 1000.0 / PERIOD_MS))
    for k in range(n):
        t = k * PERIOD_MS * 1e-3
        while pending is not None and pending[0] <= t + 1e-9:
            bus.rx.append(ecu.frame(pending[2], pending[0]))
            pending = next(frames, None)
        svc.keeper.index = k
        svc.tick(int(k * PERIOD_MS * MS), 1, t)
    return svc, bus, ecu


@pytest.fixture(scope="module")
def hard_braking() -> tuple[Service, ScriptedBus, CarEcu]:
    return _drive("car-hard-braking", {"vehicle_speed": "wheel-derived"}, gnss=False)


def _decoded(svc: Service, bus: ScriptedBus, which: str) -> list[tuple[int, dict[str, float]]]:
    """The frames of an output in the order sent: (index among all sent, field -> value)."""
    tx = getattr(svc.mapping, which)
    assert tx is not None
    rows = []
    for i, m in enumerate(bus.sent):
        if m.arbitration_id == tx.frame_id:
            sig = tx.db.decode(m.data, decode_choices=False)
            rows.append((i, {f: float(sig[name]) for f, name in tx.fields.items()}))
    return rows


def test_every_corner_is_published_physical_and_right_in_hard_braking(
    hard_braking: tuple[Service, ScriptedBus, CarEcu],
) -> None:
    svc, bus, ecu = hard_braking
    frames = _decoded(svc, bus, "estimate")
    per_corner = {c: [f for _, f in frames if int(f["corner"]) == i] for i, c in enumerate(CORNERS)}
    # One frame per corner per period.
    assert {len(v) for v in per_corner.values()} == {int(round(7.5 * 1000 / PERIOD_MS))}
    for corner, rows in per_corner.items():
        xi = np.array([r["xi"] for r in rows])
        valid = np.array([r["valid"] for r in rows]) == 1
        mu = np.array([r["mu"] for r in rows])
        # Physical wherever a value is carried (the DBC's invalid value decodes as out of
        # range, so only the decoded range is checked for those).
        assert np.all(xi[valid] > 0.0) and np.all((mu[valid] > 0.0) & (mu[valid] <= 2.0))
        assert valid.sum() >= 20, corner
        # The bench (bench/car_accuracy.py) measures a median error of 1 to 3% per corner
        # and plateau at 100 Hz; any valid frame within 10% leaves room for the DBC's
        # resolution and a different noise draw, and catches a wrong load or mapping
        # (the rear corners' inertia mapping alone was 12% off).
        t = np.arange(len(rows)) * PERIOD_MS * 1e-3
        k = np.minimum((t * 1000.0).astype(int), ecu.truth.t_s.size - 1)
        truth = ecu.truth.xi[k, CORNERS.index(corner)]
        err = np.abs(xi[valid] - truth[valid]) / truth[valid]
        assert np.median(err) < 0.05, corner
        assert np.max(err) < 0.10, corner


def test_the_car_friction_is_the_lowest_valid_corner(
    hard_braking: tuple[Service, ScriptedBus, CarEcu],
) -> None:
    svc, bus, _ = hard_braking
    est = _decoded(svc, bus, "estimate")
    veh = _decoded(svc, bus, "vehicle")
    checked = 0
    for i, v in veh:
        # The four corner frames of the same period precede its vehicle frame.
        period = [f for j, f in est if j < i][-4:]
        valid = [f["xi"] for f in period if int(f["valid"]) == 1]
        if int(v["valid_lowest"]) != 1:
            assert not valid
            continue
        # The lowest friction is the highest xi; both encoded at the DBC's 0.01.
        assert v["xi_lowest"] == pytest.approx(max(valid), abs=0.011)
        checked += 1
    assert checked >= 20


def test_the_ground_speed_follows_the_car_within_its_band(
    hard_braking: tuple[Service, ScriptedBus, CarEcu],
) -> None:
    svc, bus, ecu = hard_braking
    frames = _decoded(svc, bus, "ground_speed")
    assert len(frames) >= 50
    every = svc.ground_every
    errs = []
    sig = []
    for n, (_, f) in enumerate(frames):
        t = n * every * PERIOD_MS * 1e-3
        v = ecu.truth.v_mps[min(int(t * 1000.0), ecu.truth.t_s.size - 1)]
        errs.append(f["speed"] / 3.6 - v)
        sig.append(f["sigma"])
    errs_a = np.abs(np.array(errs[5:]))
    # The bench measures an rms error of 0.003 m/s and at most 0.011 m/s on this drive at
    # 100 Hz; a frame is compared with the truth at its period's time (at 0.5 g, 0.05 m/s
    # apart over one period) and the speed's DBC resolution is 0.01 km/h.
    assert float(np.max(errs_a)) < 0.08
    assert all(math.isfinite(s) and s > 0.0 for s in sig)


def test_an_abs_reference_declared_independent_is_reported_once(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with caplog.at_level("WARNING"):
        _drive("car-hard-braking", {"vehicle_speed": "independent"}, gnss=False)
    told = [r for r in caplog.records if DERIVED_SPEED_NOTICE in r.getMessage()]
    assert len(told) == 1


def test_a_gnss_speed_declared_independent_is_not_reported(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with caplog.at_level("WARNING"):
        svc, _, _ = _drive(
            "car-hard-braking",
            {"vehicle_speed": "independent", "independent_latency_s": 0.1},
            gnss=True,
            speed_signal="GnssSpeed.GnssSpeed",
        )
    assert not [r for r in caplog.records if DERIVED_SPEED_NOTICE in r.getMessage()]
    # The test did compare (each GNSS sample at 10 Hz while every wheel slips in the three
    # brakings), and the GNSS speed never sat on a wheel combination.
    assert isinstance(svc.pipeline, CarPipeline)
    chk = svc.pipeline.derived
    assert chk.samples >= 15 and chk.agreeing == 0
