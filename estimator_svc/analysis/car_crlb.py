"""Causal Cramer-Rao bounds on each corner's xi for a whole simulated car, speed not given.

A gateway sees the four wheel speeds, the accelerometer, the brake and drive torques and,
on some cars, a GNSS speed; the car's vehicle-speed signal is the wheels again (an ABS
reference carries no information of its own). The bound on corner c's xi over one of its
plateaus [t0, t1) uses every sample from the run's start to t1 (the causal bound of
`MODEL.md`): theta = (xi_c on the plateau, the initial speed, the accelerometer's bias),
the other corners' and plateaus' xi and the torques taken as known (which can only lower
the bound). The sensitivities dy/dtheta of the outputs y = [the four wheel speeds, the
specific force, (the GNSS speed)] come from finite differences of plant runs sharing one
integrator step; the noise per sample is each sensor's declared noise and resolution at the
estimator's rate, the GNSS at its own rate.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import numpy as np

from estimator_svc.analysis.crlb import SPEED_STEP_MPS, XI_STEP
from estimator_svc.core.vehicle import CORNERS
from sim_ecu.car import N_CORNERS
from sim_ecu.car_scenarios import CarRoadSegment, CarScenario, CarTruth, run_car
from sim_ecu.car_sensors import CarSensorSpec

CRB_STEP_S = 5e-4
"""Integrator step of the perturbed runs [s] (dividing every rate used)."""


@dataclass(frozen=True)
class CornerBound:
    """The causal bound on one corner's xi over one of its plateaus."""

    corner: str
    start_s: float
    end_s: float
    xi: float
    relative_sd: float
    """sqrt([F^-1]_xixi) / xi [-]."""

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


@dataclass(frozen=True)
class _Plateau:
    corner: int
    start_s: float
    end_s: float
    xi: float
    segments: tuple[int, ...]
    """Indices of the road segments whose xi under this corner the plateau is."""


def _plateaus(scenario: CarScenario) -> list[_Plateau]:
    """Each corner's runs of road segments with one xi under it."""
    starts = [seg.start_s for seg in scenario.road]
    ends = starts[1:] + [scenario.duration_s]
    out = []
    for c in range(N_CORNERS):
        run: list[int] = []
        for k, seg in enumerate(scenario.road):
            if run and scenario.road[run[-1]].xi[c] != seg.xi[c]:
                out.append(
                    _Plateau(
                        c, starts[run[0]], ends[run[-1]], scenario.road[run[0]].xi[c], tuple(run)
                    )
                )
                run = []
            run.append(k)
        out.append(
            _Plateau(c, starts[run[0]], ends[run[-1]], scenario.road[run[0]].xi[c], tuple(run))
        )
    return out


def _with_xi_scaled(scenario: CarScenario, p: _Plateau, scale: float) -> CarScenario:
    road = []
    for k, seg in enumerate(scenario.road):
        if k in p.segments:
            xi = list(seg.xi)
            xi[p.corner] *= scale
            seg = CarRoadSegment(seg.start_s, (xi[0], xi[1], xi[2], xi[3]), seg.label)
        road.append(seg)
    return replace(scenario, road=tuple(road))


def _outputs(tr: CarTruth) -> np.ndarray:
    """[w_FL, w_FR, w_RL, w_RR, f, v] per sample (K, 6): v is the GNSS channel (its rows
    off the GNSS's samples carry no information and get an infinite variance)."""
    g = tr.scenario.params.gravity_mps2
    f = tr.a_mps2 + g * np.sin(tr.grade_rad)
    return np.column_stack([tr.wheel_speed_radps, f, tr.v_mps])


@dataclass(frozen=True)
class CarSensitivity:
    """The outputs' sensitivities over a whole drive, sampled at the estimator's rate."""

    rate_hz: float
    t_s: np.ndarray
    """Sample times (K,) [s]."""
    speed: np.ndarray
    """dy/dv(0), (K, 6)."""
    plateaus: tuple[tuple[_Plateau, np.ndarray], ...]
    """Each corner's plateau and dy/dxi over the drive, (K, 6)."""


def car_sensitivities(scenario: CarScenario, rate_hz: float) -> CarSensitivity:
    """Finite-difference sensitivities of a drive's outputs (2 + one plant run per plateau
    of every corner)."""

    def run(sc: CarScenario) -> np.ndarray:
        return _outputs(run_car(sc, rate_hz, CRB_STEP_S))[1:]

    y0 = run(scenario)
    faster = replace(scenario, initial_speed_mps=scenario.initial_speed_mps + SPEED_STEP_MPS)
    dv = (run(faster) - y0) / SPEED_STEP_MPS
    per = tuple(
        (p, (run(_with_xi_scaled(scenario, p, 1.0 + XI_STEP)) - y0) / (XI_STEP * p.xi))
        for p in _plateaus(scenario)
    )
    t = (np.arange(y0.shape[0]) + 1) / rate_hz
    return CarSensitivity(rate_hz, t, dv, per)


def car_bounds(sens: CarSensitivity, sensors: CarSensorSpec, gnss: bool) -> list[CornerBound]:
    """The causal bound on every corner's xi over each of its plateaus.

    Parameters
    ----------
    sens : CarSensitivity
        The drive's sensitivities (`car_sensitivities`).
    sensors : CarSensorSpec
        The sensors' noise and rates (the bias's value does not matter: it is a parameter).
        The wheel speeds and the accelerometer are read once per period of the estimator
        (never faster than their own rates).
    gnss : bool
        Whether a GNSS speed is on the bus (at its own rate).
    """
    k = sens.t_s.shape[0]
    rate_hz = sens.rate_hz
    bias = np.zeros((k, 6))
    bias[:, 4] = 1.0
    var = np.empty((k, 6))
    var[:, :4] = _variance(
        sensors.wheel_sigma_radps, sensors.wheel_lsb_radps, sensors.wheel_rate_hz, rate_hz
    )
    var[:, 4] = _variance(
        sensors.accel_sigma_mps2, sensors.accel_lsb_mps2, sensors.accel_rate_hz, rate_hz
    )
    var[:, 5] = math.inf
    if gnss:
        every = max(1, int(round(rate_hz / sensors.gnss_rate_hz)))
        var[every - 1 :: every, 5] = sensors.gnss_sigma_mps**2 + sensors.gnss_lsb_mps**2 / 12.0
    out = []
    for p, dxi in sens.plateaus:
        upto = sens.t_s <= p.end_s + 0.5 / rate_hz
        s = np.stack([dxi, sens.speed, bias], axis=-1)[upto]
        fisher = np.einsum("koi,ko,koj->ij", s, 1.0 / var[upto], s)
        try:
            sd = math.sqrt(max(float(np.linalg.inv(fisher)[0, 0]), 0.0))
        except np.linalg.LinAlgError:
            sd = math.inf
        out.append(CornerBound(CORNERS[p.corner], p.start_s, p.end_s, p.xi, sd / p.xi))
    return out


def _variance(sigma: float, lsb: float, sensor_rate_hz: float, rate_hz: float) -> float:
    """A sensor's noise variance per sample read at ``rate_hz``; a sensor slower than the
    estimator repeats its samples, so each read carries only the share of a fresh one."""
    per_sample = sigma * sigma + lsb * lsb / 12.0
    if per_sample <= 0.0:
        raise ValueError("a Cramer-Rao bound needs sensor noise")
    return per_sample * max(1.0, rate_hz / sensor_rate_hz)
