"""The car pipeline offline over a simulated car's sampled sensors, scored per corner.

`run_car_pipeline` feeds `runtime.car_pipeline.CarPipeline` with `CarInputs` built from a
`sim_ecu.car_sensors.CarMeasurements` at the pipeline's own period (no CAN: the decoded
values the receive path would hold), and `car_metrics` scores each corner against the
`sim_ecu.car_scenarios.CarTruth`: per plateau of that corner's xi, the median error and the
band coverage of the valid samples, and the share of the plateau published valid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from estimator_svc.core import estimator as est_mod
from estimator_svc.core.design import declared_noise
from estimator_svc.core.ground_speed import GroundSpeedConfig, default_ground_speed_config
from estimator_svc.core.model import ModelKind
from estimator_svc.core.params import QuarterVehicleParams, paper_parameters
from estimator_svc.core.vehicle import CORNERS, CornerParams, VehicleParams
from estimator_svc.runtime.car_pipeline import CarInputs, CarPipeline
from estimator_svc.runtime.service import REFERENCE_JITTER_MPS
from sim_ecu.car import CarParams, DrivenAxle
from sim_ecu.car_scenarios import CarTruth
from sim_ecu.car_sensors import CarMeasurements, CarSensorSpec

MAX_CATCH_UP = 50


def vehicle_of(car: CarParams) -> VehicleParams:
    """What the estimator is told of a simulated car (its true geometry and resistances)."""
    front = car.front_static_share
    shares = (0.5 * front, 0.5 * front, 0.5 * (1 - front), 0.5 * (1 - front))
    driven = {
        DrivenAxle.FRONT: (True, True, False, False),
        DrivenAxle.REAR: (False, False, True, True),
        DrivenAxle.ALL: (True, True, True, True),
    }[car.driven_axle]
    return VehicleParams(
        mass_kg=car.mass_kg,
        wheelbase_m=car.wheelbase_m,
        cg_height_m=car.cg_height_m,
        corners=tuple(  # type: ignore[arg-type]
            CornerParams(t.radius_m, s, 1.0) for t, s in zip(car.tyres, shares, strict=True)
        ),
        driven=driven,
        rolling_resistance=car.rolling_coefficient,
        air_drag_kg_per_m=car.drag_kg_per_m,
    )


def build_car_estimator(
    rate_hz: float, wheel_sigma_radps: float, accel_sigma_mps2: float, model: QuarterVehicleParams
) -> est_mod.Estimator:
    """The corner model's estimator at a rate, as the service builds it for a car."""
    noise = declared_noise(REFERENCE_JITTER_MPS, wheel_sigma_radps)
    noise = type(noise)(**{**noise.__dict__, "accel_sigma_mps2": accel_sigma_mps2})
    cfg = est_mod.default_config(
        est_mod.EstimatorKind.IMPLICIT_STA, rate_hz, noise, ModelKind.CORNER
    )
    return est_mod.build_estimator(cfg, model)


@dataclass(frozen=True)
class CarRun:
    """Per-step records of the car pipeline over a drive; per-corner arrays are (K, 4)."""

    t_s: np.ndarray
    xi: np.ndarray
    xi_lo: np.ndarray
    xi_hi: np.ndarray
    mu: np.ndarray
    valid: np.ndarray
    speed_mps: np.ndarray
    """The ground speed the corners used [m/s] (K,)."""
    speed_sigma_mps: np.ndarray
    lowest_xi: np.ndarray
    """The car's lowest-friction valid xi (NaN where none is valid) (K,)."""


def ground_speed_of(sensors: CarSensorSpec, car: CarParams) -> GroundSpeedConfig:
    """What the ground-speed filter is told of a simulated car's sensors (their declared
    noise, the GNSS latency), on the defaults' random walks and tyre assumptions. An ideal
    sensor is declared with a small floor: no filter may assume an exact one."""
    radius = float(np.mean([t.radius_m for t in car.tyres]))
    return replace(
        default_ground_speed_config(),
        accel_sigma_mps2=max(sensors.accel_sigma_mps2, 1e-3),
        accel_rate_hz=sensors.accel_rate_hz,
        wheel_sigma_mps=max(sensors.wheel_sigma_radps * radius, 1e-3),
        independent_sigma_mps=max(sensors.gnss_sigma_mps, 1e-3),
        independent_latency_s=sensors.gnss_latency_s,
    )


def run_car_pipeline(
    meas: CarMeasurements,
    car: CarParams,
    sensors: CarSensorSpec,
    rate_hz: float,
    independent: bool = False,
    model: QuarterVehicleParams | None = None,
) -> CarRun:
    """Run the car pipeline over a simulated car's measurements (every corner estimated).

    Parameters
    ----------
    meas : CarMeasurements
        The sensors at ``rate_hz``.
    car : CarParams
        The simulated car (its geometry is what the estimator is told).
    sensors : CarSensorSpec
        The sensors that made ``meas`` (their noise is what the estimator is told).
    rate_hz : float
        The pipeline's rate [Hz].
    independent : bool
        Use the GNSS speed as an independent ground speed (else the speed is the pipeline's
        own, from the accelerometer and the wheels).
    model : QuarterVehicleParams, optional
        The tyre model the observer assumes (the paper's if omitted).
    """
    gcfg = ground_speed_of(sensors, car)
    model = model if model is not None else paper_parameters()
    wheel_sigma_radps = max(sensors.wheel_sigma_radps, 1e-3)
    est = build_car_estimator(rate_hz, wheel_sigma_radps, gcfg.accel_sigma_mps2, model)
    pipe = CarPipeline(est, vehicle_of(car), CORNERS, gcfg, independent, MAX_CATCH_UP)
    k_total = meas.t_s.shape[0]
    out = {n: np.full((k_total, 4), math.nan) for n in ("xi", "lo", "hi", "mu")}
    valid = np.zeros((k_total, 4), dtype=bool)
    speed = np.full(k_total, math.nan)
    sigma = np.full(k_total, math.nan)
    lowest = np.full(k_total, math.nan)
    seen_gnss = False
    for k in range(k_total):
        fresh_gnss = bool(meas.fresh_gnss[k])
        seen_gnss |= fresh_gnss
        inp = CarInputs(
            wheel_radps=meas.wheel_speed_radps[k],
            fresh=np.full(4, bool(meas.fresh_wheel[k])),
            brake_nm=meas.brake_torque_nm[k],
            drive_nm=float(meas.drive_torque_nm[k]),
            accel_mps2=float(meas.long_accel_mps2[k]),
            speed_mps=float(meas.gnss_speed_mps[k] if independent else meas.vehicle_speed_mps[k]),
            speed_fresh=fresh_gnss if independent else bool(meas.fresh_speed[k]),
            valid=seen_gnss or not independent,
        )
        res = pipe.step(inp, 1)
        for i, p in enumerate(res.estimates):
            out["xi"][k, i], out["lo"][k, i], out["hi"][k, i] = p.xi, p.xi_lo, p.xi_hi
            out["mu"][k, i] = p.mu
            valid[k, i] = p.valid
        if res.reference is not None:
            speed[k], sigma[k] = res.reference.speed_mps, res.reference.sigma_mps
        if res.vehicle is not None and res.vehicle.lowest is not None:
            lowest[k] = res.vehicle.lowest.xi
    return CarRun(
        t_s=meas.t_s,
        xi=out["xi"],
        xi_lo=out["lo"],
        xi_hi=out["hi"],
        mu=out["mu"],
        valid=valid,
        speed_mps=speed,
        speed_sigma_mps=sigma,
        lowest_xi=lowest,
    )


@dataclass(frozen=True)
class CornerPlateau:
    """One corner's score over one plateau of its own xi."""

    corner: str
    start_s: float
    end_s: float
    xi: float
    median_err: float | None
    """Median of |xi_hat - xi| / xi over the valid samples (None: none valid)."""
    coverage: float | None
    """Fraction of the valid samples whose band holds the truth."""
    valid_fraction: float
    valid_samples: int


def corner_plateaus(truth: CarTruth, run: CarRun) -> list[CornerPlateau]:
    """Each corner's plateaus (stretches of constant true xi) and their scores."""
    out = []
    n = min(truth.t_s.shape[0], run.t_s.shape[0])
    for i, corner in enumerate(CORNERS):
        xi_true = truth.xi[:n, i]
        edges = np.flatnonzero(np.diff(xi_true) != 0.0) + 1
        starts = np.concatenate([[0], edges])
        ends = np.concatenate([edges, [n]])
        for a, b in zip(starts, ends, strict=True):
            sel = slice(a, b)
            v = run.valid[sel, i]
            x = xi_true[a]
            err = np.abs(run.xi[sel, i] - x) / x
            inside = (run.xi_lo[sel, i] <= x) & (x <= run.xi_hi[sel, i])
            out.append(
                CornerPlateau(
                    corner=corner,
                    start_s=float(truth.t_s[a]),
                    end_s=float(truth.t_s[b - 1]),
                    xi=float(x),
                    median_err=float(np.median(err[v])) if v.any() else None,
                    coverage=float(inside[v].mean()) if v.any() else None,
                    valid_fraction=float(v.mean()),
                    valid_samples=int(v.sum()),
                )
            )
    return out


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges [a, b) of the runs of True in a 1-D ``mask``."""
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    starts = np.flatnonzero(edges == 1).tolist()
    ends = np.flatnonzero(edges == -1).tolist()
    return list(zip(starts, ends, strict=True))


def sustained(mask: np.ndarray, min_samples: int) -> np.ndarray:
    """The samples of ``mask`` that belong to a run of at least ``min_samples`` in a row."""
    out = np.zeros_like(mask)
    for a, b in runs(mask):
        if b - a >= min_samples:
            out[a:b] = True
    return out
