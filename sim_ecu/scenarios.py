"""Driving scenarios as data, and the offline run of the plant through one.

A scenario fixes the road (piecewise-constant adhesion xi with labels), the
driver's brake torque command (piecewise linear, behind the plant's
first-order actuator lag), the initial speed, the sensors (noise model,
level, seed, sample rates) and any plant parameters that differ from the
observer's (to test it on a vehicle it was not tuned for).

Lock torques for orientation (steady LuGre force near mu_s FN / xi, FN = 5003 N,
r = 0.3 m): about 750 N m on dry asphalt, 300 N m wet, 190 N m on snow, 95 N m
on ice. Brake torques below these keep the tyre at low slip; above them the
wheel decelerates into the sliding regime.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .plant import (
    DEFAULT_INTERNAL_STEP_S,
    PlantParams,
    PlantState,
    QuarterCarPlant,
    default_plant_params,
    initial_state,
)


class NoiseModel(enum.Enum):
    """How measurement noise is generated."""

    NONE = "none"
    PAPER = "paper"
    """Independent uniform multiplicative noise of +/- level on each output sample."""
    REALISTIC = "realistic"
    """Gaussian sensor noise plus the DBC's quantisation."""


REALISTIC_SPEED_SIGMA_MPS = 0.1
REALISTIC_WHEEL_SIGMA_RADPS = 0.02
"""Sensor noise a gateway sees (MODEL.md)."""

PAPER_NOISE_LEVEL = 0.05
"""The paper's +/-5% multiplicative output noise."""


@dataclass(frozen=True)
class SensorSpec:
    """Sensor noise and sample rates of a scenario.

    Parameters
    ----------
    model : NoiseModel
        Noise model.
    level : float
        Relative noise level for `NoiseModel.PAPER` [-]; ignored otherwise.
    seed : int
        Seed of the noise generator.
    speed_rate_hz, wheel_rate_hz, brake_rate_hz : float
        Sample rates of the vehicle speed, wheel speed and brake torque signals [Hz].
    speed_lsb_mps, wheel_lsb_radps, brake_lsb_nm : float
        Quantisation steps of the signals under `NoiseModel.REALISTIC`.
    """

    model: NoiseModel
    level: float
    seed: int
    speed_rate_hz: float
    wheel_rate_hz: float
    brake_rate_hz: float
    speed_lsb_mps: float
    wheel_lsb_radps: float
    brake_lsb_nm: float

    def __post_init__(self) -> None:
        for name in (
            "speed_rate_hz",
            "wheel_rate_hz",
            "brake_rate_hz",
            "speed_lsb_mps",
            "wheel_lsb_radps",
            "brake_lsb_nm",
        ):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0.0):
                raise ValueError(
                    f"sensor {name} must be finite and > 0, got {getattr(self, name)!r}"
                )
        if not (math.isfinite(self.level) and self.level >= 0.0):
            raise ValueError(f"sensor noise level must be finite and >= 0, got {self.level!r}")


@dataclass(frozen=True)
class RoadSegment:
    """A stretch of road from ``start_s`` on with adhesion ``xi``."""

    start_s: float
    xi: float
    label: str


@dataclass(frozen=True)
class Scenario:
    """One driving scenario.

    Parameters
    ----------
    name : str
        Name used on the command line.
    description : str
        One line for listings and reports.
    duration_s : float
        Length of the run [s].
    initial_speed_mps : float
        Vehicle speed at t = 0, wheel free rolling [m/s].
    road : tuple of RoadSegment
        Surfaces in time order, the first starting at 0.
    brake_points : tuple of (time [s], torque [N m])
        Piecewise-linear brake torque command, held after the last point.
    sensors : SensorSpec
        Noise and sample rates.
    plant_changes : tuple of (field, value)
        Plant parameters that differ from the paper's vehicle.
    actuator_lag_s : float
        Brake actuator time constant [s].
    observer_start : tuple of float, optional
        Initial estimate [v, ww, wr, th, z] to start the observer from (the
        paper's offset start); None starts it from the first measurement.
    """

    name: str
    description: str
    duration_s: float
    initial_speed_mps: float
    road: tuple[RoadSegment, ...]
    brake_points: tuple[tuple[float, float], ...]
    sensors: SensorSpec
    plant_changes: tuple[tuple[str, float], ...] = ()
    actuator_lag_s: float = 0.02
    observer_start: tuple[float, float, float, float, float] | None = None

    def __post_init__(self) -> None:
        if not self.road or self.road[0].start_s != 0.0:
            raise ValueError(f"scenario {self.name}: the road must start at t = 0")
        starts = [seg.start_s for seg in self.road]
        if starts != sorted(starts) or len(set(starts)) != len(starts):
            raise ValueError(
                f"scenario {self.name}: road segments must be in strictly increasing time order"
            )
        if any(not (seg.xi > 0.0 and math.isfinite(seg.xi)) for seg in self.road):
            raise ValueError(f"scenario {self.name}: every xi must be finite and > 0")
        times = [t for t, _ in self.brake_points]
        if not times or times != sorted(times):
            raise ValueError(f"scenario {self.name}: brake points must be in time order")
        if not (self.duration_s > 0.0 and self.initial_speed_mps > 0.0):
            raise ValueError(f"scenario {self.name}: duration and initial speed must be > 0")

    def xi_at(self, t_s: float) -> float:
        """Road adhesion at time t [-]."""
        xi = self.road[0].xi
        for seg in self.road:
            if seg.start_s <= t_s:
                xi = seg.xi
        return xi

    def brake_command_at(self, t_s: float) -> float:
        """Brake torque command at time t [N m]."""
        times = [t for t, _ in self.brake_points]
        torques = [q for _, q in self.brake_points]
        return float(np.interp(t_s, times, torques))

    def plant_params(self) -> PlantParams:
        """The plant parameters of this scenario."""
        return default_plant_params(self.actuator_lag_s).with_changes(**dict(self.plant_changes))

    def with_sensors(self, **changes: object) -> Scenario:
        """A copy with some sensor fields replaced."""
        from dataclasses import replace

        return replace(self, sensors=replace(self.sensors, **changes))  # type: ignore[arg-type]

    def surface_changes(self) -> tuple[float, ...]:
        """Times at which xi changes [s]."""
        return tuple(seg.start_s for seg in self.road[1:])


def default_sensors(model: NoiseModel = NoiseModel.NONE, seed: int = 1) -> SensorSpec:
    """Sensors at 1 kHz with the resolutions of dbc/friction_estimator.dbc."""
    return SensorSpec(
        model=model,
        level=PAPER_NOISE_LEVEL if model is NoiseModel.PAPER else 0.0,
        seed=seed,
        speed_rate_hz=1000.0,
        wheel_rate_hz=1000.0,
        brake_rate_hz=1000.0,
        speed_lsb_mps=0.01 / 3.6,
        wheel_lsb_radps=0.005,
        brake_lsb_nm=0.25,
    )


def _pulse(
    start: float, ramp_s: float, hold_s: float, release_s: float, peak_nm: float
) -> list[tuple[float, float]]:
    """A brake application: ramp up, hold, release."""
    return [
        (start, 0.0),
        (start + ramp_s, peak_nm),
        (start + ramp_s + hold_s, peak_nm),
        (start + ramp_s + hold_s + release_s, 0.0),
    ]


def _scenarios() -> dict[str, Scenario]:
    snow, wet, dry, ice = 4.0, 2.5, 1.0, 8.0
    sensors = default_sensors()
    paper = Scenario(
        name="paper",
        description="Rath et al. 2014: snow -> wet -> dry at low slip under a steady 150 N m brake",
        duration_s=9.0,
        initial_speed_mps=30.0,
        road=(
            RoadSegment(0.0, snow, "snow"),
            RoadSegment(3.0, wet, "wet"),
            RoadSegment(6.0, dry, "dry"),
        ),
        brake_points=((0.0, 0.0), (0.3, 150.0)),
        sensors=sensors,
        observer_start=(25.0, 100.0, 100.0, 0.0, 0.001),
    )
    hard_points: list[tuple[float, float]] = [(0.0, 0.0)]
    hard_road = []
    for i, (xi, label, peak) in enumerate(
        ((snow, "snow", 280.0), (wet, "wet", 430.0), (dry, "dry", 1000.0))
    ):
        t0 = 2.5 * i
        hard_road.append(RoadSegment(t0, xi, label))
        hard_points += _pulse(t0 + 0.3, 0.5, 0.15, 0.1, peak)
    hard = Scenario(
        name="hard-braking",
        description=(
            "Brake ramps past the lock torque on snow, wet and dry: slip into the sliding regime"
        ),
        duration_s=7.5,
        initial_speed_mps=30.0,
        road=tuple(hard_road),
        brake_points=tuple(hard_points),
        sensors=sensors,
    )
    jump = Scenario(
        name="mu-jump",
        description=(
            "Dry -> snow step during a 250 N m brake: the tyre enters the sliding regime on snow"
        ),
        duration_s=4.0,
        initial_speed_mps=30.0,
        road=(RoadSegment(0.0, dry, "dry"), RoadSegment(2.0, snow, "snow")),
        brake_points=((0.0, 0.0), (0.3, 250.0), (2.6, 250.0), (2.8, 100.0)),
        sensors=sensors,
    )
    ice_sc = Scenario(
        name="ice",
        description="Ice (xi = 8): 60 N m at low slip, then 120 N m past the lock torque",
        duration_s=5.0,
        initial_speed_mps=25.0,
        road=(RoadSegment(0.0, ice, "ice"),),
        brake_points=((0.0, 0.0), (0.3, 60.0), (3.0, 60.0), (3.2, 120.0), (4.0, 120.0), (4.2, 0.0)),
        sensors=sensors,
    )
    stribeck = Scenario(
        name="paper-vs6.57",
        description=(
            "The paper scenario on a tyre whose Stribeck velocity is 6.57 m/s "
            "(observer assumes 12.5)"
        ),
        duration_s=paper.duration_s,
        initial_speed_mps=paper.initial_speed_mps,
        road=paper.road,
        brake_points=paper.brake_points,
        sensors=sensors,
        plant_changes=(("stribeck_mps", 6.57),),
        observer_start=paper.observer_start,
    )
    return {s.name: s for s in (paper, hard, jump, ice_sc, stribeck)}


SCENARIOS: dict[str, Scenario] = _scenarios()
"""Built-in scenarios by name."""

CORE_SCENARIOS = ("paper", "hard-braking", "mu-jump", "ice")
"""The scenarios every benchmark covers."""


def get_scenario(name: str) -> Scenario:
    """Look a scenario up by name, with a message listing the known ones."""
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None


TRUTH_COLUMNS = (
    "t_s",
    "v_mps",
    "ww_radps",
    "wr_radps",
    "th_rad",
    "z_m",
    "tb_nm",
    "tb_cmd_nm",
    "xi",
    "f3_mps",
    "mu",
    "fx_n",
)
"""Columns of a recorded ground truth (``sim-ecu record``)."""


@dataclass(frozen=True)
class Truth:
    """The plant's trajectory sampled on a fixed grid.

    Attributes
    ----------
    t_s : ndarray (K,)
        Sample times [s].
    x : ndarray (K, 6)
        Plant state [v, ww, wr, th, z, tb] at each sample.
    brake_cmd_nm : ndarray (K,)
        Brake torque command [N m].
    xi : ndarray (K,)
        Road adhesion [-].
    f3 : ndarray (K,)
        Unknown input xi |vr| z / h [m/s].
    mu : ndarray (K,)
        Friction coefficient h(vr) / xi [-].
    friction_force_n : ndarray (K,)
        Longitudinal tyre force [N].
    """

    t_s: np.ndarray
    x: np.ndarray
    brake_cmd_nm: np.ndarray
    xi: np.ndarray
    f3: np.ndarray
    mu: np.ndarray
    friction_force_n: np.ndarray
    scenario: Scenario = field(repr=False)

    @property
    def slip_velocity_mps(self) -> np.ndarray:
        """v - r wr [m/s]."""
        r = self.scenario.plant_params().radius_m
        return self.x[:, PlantState.V] - r * self.x[:, PlantState.WR]

    def decimate(self, factor: int) -> Truth:
        """Every ``factor``-th sample."""
        sl = slice(None, None, factor)
        return Truth(
            self.t_s[sl],
            self.x[sl],
            self.brake_cmd_nm[sl],
            self.xi[sl],
            self.f3[sl],
            self.mu[sl],
            self.friction_force_n[sl],
            self.scenario,
        )


def run_plant(
    scenario: Scenario,
    sample_rate_hz: float,
    internal_step_s: float = DEFAULT_INTERNAL_STEP_S,
    t_start_s: float = 0.0,
    t_end_s: float | None = None,
    state0: np.ndarray | None = None,
    xi_override: Callable[[float], float] | None = None,
    progress: Callable[[float], None] | None = None,
) -> Truth:
    """Integrate the plant through a scenario and sample it.

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    sample_rate_hz : float
        Rate at which the trajectory is sampled [Hz]; the integrator's step
        is the largest step <= ``internal_step_s`` that divides the sample period.
    internal_step_s : float
        Largest integrator step [s].
    t_start_s, t_end_s : float
        Time span [s]; t_end defaults to the scenario's duration.
    state0 : ndarray (6,), optional
        Plant state at t_start (free rolling at the initial speed if omitted).
    xi_override : callable, optional
        Road adhesion as a function of time, instead of the scenario's road
        (the Cramer-Rao bound perturbs xi this way).
    progress : callable, optional
        Called with the fraction done, about every 1% of the run.
    """
    params = scenario.plant_params()
    plant = QuarterCarPlant(params)
    period = 1.0 / sample_rate_hz
    sub = max(1, math.ceil(period / internal_step_s - 1e-9))
    h = period / sub
    t_end = scenario.duration_s if t_end_s is None else t_end_s
    n = int(round((t_end - t_start_s) / period))
    xi_of = xi_override if xi_override is not None else scenario.xi_at
    q = (
        initial_state(scenario.initial_speed_mps, params)
        if state0 is None
        else np.array(state0, dtype=float)
    )
    ts = t_start_s + period * np.arange(n + 1)
    xs = np.empty((n + 1, len(PlantState)))
    xs[0] = q
    report_every = max(1, n // 100)
    for k in range(n):
        t = ts[k]
        for j in range(sub):
            tm = t + (j + 0.5) * h
            q = plant.step(q, h, scenario.brake_command_at(tm), xi_of(tm))
        xs[k + 1] = q
        if progress is not None and k % report_every == 0:
            progress(k / n)
    # xi at a sample is the value the plant ran with just before it.
    xi = np.array([xi_of(max(t - 0.5 * h, 0.0)) for t in ts])
    cmd = np.array([scenario.brake_command_at(t) for t in ts])
    f3 = np.empty(n + 1)
    mu = np.empty(n + 1)
    fx = np.empty(n + 1)
    for k in range(n + 1):
        forces = plant.forces(xs[k], xi[k])
        f3[k] = forces.unknown_input_mps
        mu[k] = forces.stribeck / xi[k]
        fx[k] = forces.friction_force_n
    return Truth(ts, xs, cmd, xi, f3, mu, fx, scenario)
