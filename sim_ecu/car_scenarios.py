"""Whole-car driving scenarios as data, and the offline run of the car through one.

A car scenario fixes the road under each corner (piecewise-constant adhesion xi
per corner, with labels), the driver's total brake torque command and the drive
torque command at the driven wheels (both piecewise linear, behind the car's
actuator lags), the road grade (piecewise linear in time), the initial speed
and the car's parameters. The truth of a run is sampled per corner.

Where the road changes under a moving car, the rear axle meets the new surface
a wheelbase later than the front: wheelbase / speed, at the speed the scenario
plans for that moment.

Friction limits for orientation (the paper's tyre; a corner's force per unit
load is roughly bounded by h/xi plus the viscous sigma2 vr): about 0.45 on dry
asphalt (xi 1), 0.18 wet (2.5), 0.11 on snow (4). With the front axle carrying
60% of the weight and 70% of the braking, a 0.2 g acceleration of the
front-driven car needs a force per unit load near 0.38 on the front tyres, so
acceleration on wet is kept to about 0.05 g and on snow below that.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from .car import (
    CORNERS,
    DEFAULT_CAR_STEP_S,
    N_CORNERS,
    BodyState,
    CarInputs,
    CarIntegrator,
    CarParams,
    CarPlant,
    CornerState,
    car_initial_state,
    corner_view,
    cruise_torque_nm,
    default_car_params,
    resistance_force_n,
)

DRY_XI, WET_XI, SNOW_XI = 1.0, 2.5, 4.0
"""Road adhesion of the paper's surfaces [-] (larger is more slippery)."""

Points = tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class CarRoadSegment:
    """A stretch of road from ``start_s`` on, with the adhesion under each corner.

    Parameters
    ----------
    start_s : float
        Time the segment starts [s].
    xi : tuple of 4 float
        Adhesion under FL, FR, RL, RR [-].
    label : str
        Name of the surface (for listings and reports).
    """

    start_s: float
    xi: tuple[float, float, float, float]
    label: str


def uniform_road(start_s: float, xi: float, label: str) -> CarRoadSegment:
    """The same surface under every corner."""
    return CarRoadSegment(start_s, (xi, xi, xi, xi), label)


def split_road(start_s: float, xi_left: float, xi_right: float, label: str) -> CarRoadSegment:
    """Different surfaces under the left and the right wheels."""
    return CarRoadSegment(start_s, (xi_left, xi_right, xi_left, xi_right), label)


@dataclass(frozen=True)
class CarScenario:
    """One whole-car driving scenario.

    Parameters
    ----------
    name : str
        Name used on the command line.
    description : str
        One line for listings and reports.
    duration_s : float
        Length of the run [s].
    initial_speed_mps : float
        Vehicle speed at t = 0, wheels rolling freely [m/s].
    road : tuple of CarRoadSegment
        Surfaces in time order, the first starting at 0.
    brake_points : tuple of (time [s], torque [N m])
        Total brake torque command, piecewise linear, held after the last point.
    drive_points : tuple of (time [s], torque [N m])
        Drive torque command at the driven wheels, total, piecewise linear.
    grade_points : tuple of (time [s], grade [rad])
        Road grade (uphill positive), piecewise linear.
    params : CarParams
        The car.
    """

    name: str
    description: str
    duration_s: float
    initial_speed_mps: float
    road: tuple[CarRoadSegment, ...]
    brake_points: Points
    drive_points: Points
    grade_points: Points
    params: CarParams

    def __post_init__(self) -> None:
        if not self.road or self.road[0].start_s != 0.0:
            raise ValueError(f"scenario {self.name}: the road must start at t = 0")
        starts = [seg.start_s for seg in self.road]
        if starts != sorted(starts) or len(set(starts)) != len(starts):
            raise ValueError(
                f"scenario {self.name}: road segments must be in strictly increasing time order"
            )
        for seg in self.road:
            if len(seg.xi) != N_CORNERS or any(not (math.isfinite(x) and x > 0.0) for x in seg.xi):
                raise ValueError(f"scenario {self.name}: every xi must be four finite values > 0")
        for name in ("brake_points", "drive_points", "grade_points"):
            points = getattr(self, name)
            times = [t for t, _ in points]
            if not times or times != sorted(times):
                raise ValueError(f"scenario {self.name}: {name} must be in time order")
            if any(not (math.isfinite(t) and math.isfinite(x)) for t, x in points):
                raise ValueError(f"scenario {self.name}: {name} must be finite")
        if any(x < 0.0 for _, x in self.brake_points):
            raise ValueError(f"scenario {self.name}: brake torque commands must be >= 0")
        if any(abs(x) >= math.pi / 4 for _, x in self.grade_points):
            raise ValueError(f"scenario {self.name}: road grades must be below 45 degrees")
        if not (self.duration_s > 0.0 and self.initial_speed_mps > 0.0):
            raise ValueError(f"scenario {self.name}: duration and initial speed must be > 0")

    def xi_at(self, t_s: float) -> tuple[float, float, float, float]:
        """Road adhesion under each corner at time t [-]."""
        xi = self.road[0].xi
        for seg in self.road:
            if seg.start_s <= t_s:
                xi = seg.xi
        return xi

    def brake_command_at(self, t_s: float) -> float:
        """Total brake torque command at time t [N m]."""
        return float(_interp(self.brake_points, np.array([t_s]))[0])

    def drive_command_at(self, t_s: float) -> float:
        """Drive torque command at time t [N m]."""
        return float(_interp(self.drive_points, np.array([t_s]))[0])

    def grade_at(self, t_s: float) -> float:
        """Road grade at time t [rad]."""
        return float(_interp(self.grade_points, np.array([t_s]))[0])

    def inputs_at(self, t_s: float) -> CarInputs:
        """Everything that drives the car at time t."""
        return CarInputs(
            self.brake_command_at(t_s),
            self.drive_command_at(t_s),
            self.xi_at(t_s),
            self.grade_at(t_s),
        )

    def surface_changes(self) -> tuple[float, ...]:
        """Times at which the adhesion under some corner changes [s]."""
        return tuple(seg.start_s for seg in self.road[1:])


def _interp(points: Points, t_s: np.ndarray) -> np.ndarray:
    return np.interp(t_s, [t for t, _ in points], [x for _, x in points])


@dataclass(frozen=True)
class CarTruth:
    """The car's trajectory sampled on a fixed grid; per-corner arrays are (K, 4) in the
    order FL, FR, RL, RR.

    Attributes
    ----------
    t_s : ndarray (K,)
        Sample times [s].
    v_mps : ndarray (K,)
        Vehicle speed [m/s].
    a_mps2 : ndarray (K,)
        Longitudinal acceleration dv/dt [m/s^2].
    grade_rad : ndarray (K,)
        Road grade, uphill positive [rad].
    brake_cmd_nm, drive_cmd_nm : ndarray (K,)
        Total brake torque command and drive torque command [N m].
    engine_torque_nm : ndarray (K,)
        Engine torque that delivers the drive torque in the engaged gear [N m].
    gear : ndarray of int (K,)
        Engaged gear (1 = first).
    hub_speed_radps, wheel_speed_radps : ndarray (K, 4)
        Hub and ring (tread) angular speeds [rad/s].
    twist_rad : ndarray (K, 4)
        Torsional twist ring - hub [rad].
    z_m : ndarray (K, 4)
        LuGre bristle deflection [m].
    xi : ndarray (K, 4)
        Road adhesion under each corner [-].
    normal_load_n : ndarray (K, 4)
        Normal load [N].
    friction_force_n : ndarray (K, 4)
        Longitudinal tyre force, positive when braking [N].
    mu : ndarray (K, 4)
        Friction in use, friction force / normal load [-].
    brake_torque_nm, drive_torque_nm : ndarray (K, 4)
        Brake and drive torque at each wheel, after the actuator and drivetrain lags [N m].
    slip_velocity_mps : ndarray (K, 4)
        v - r wr [m/s].
    scenario : CarScenario
        The scenario run.
    """

    t_s: np.ndarray
    v_mps: np.ndarray
    a_mps2: np.ndarray
    grade_rad: np.ndarray
    brake_cmd_nm: np.ndarray
    drive_cmd_nm: np.ndarray
    engine_torque_nm: np.ndarray
    gear: np.ndarray
    hub_speed_radps: np.ndarray
    wheel_speed_radps: np.ndarray
    twist_rad: np.ndarray
    z_m: np.ndarray
    xi: np.ndarray
    normal_load_n: np.ndarray
    friction_force_n: np.ndarray
    mu: np.ndarray
    brake_torque_nm: np.ndarray
    drive_torque_nm: np.ndarray
    slip_velocity_mps: np.ndarray
    scenario: CarScenario = field(repr=False)

    @property
    def drive_torque_total_nm(self) -> np.ndarray:
        """Drive torque at the driven wheels, total, after the drivetrain lag [N m]."""
        return np.sum(self.drive_torque_nm, axis=1)

    def arrays(self) -> dict[str, np.ndarray]:
        """Every sampled array by field name."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "scenario"}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], scenario: CarScenario) -> CarTruth:
        """Rebuild a truth from `arrays` (a cache)."""
        names = [f.name for f in fields(cls) if f.name != "scenario"]
        return cls(**{name: arrays[name] for name in names}, scenario=scenario)

    def decimate(self, factor: int) -> CarTruth:
        """Every ``factor``-th sample."""
        return CarTruth.from_arrays(
            {k: v[::factor] for k, v in self.arrays().items()}, self.scenario
        )


CAR_TRUTH_SERIES = (
    ("v_mps", "v_mps"),
    ("a_mps2", "a_mps2"),
    ("grade_rad", "grade_rad"),
    ("brake_cmd_nm", "brake_cmd_nm"),
    ("drive_cmd_nm", "drive_cmd_nm"),
    ("engine_torque_nm", "engine_torque_nm"),
    ("gear", "gear"),
)
"""Vehicle-level columns of a recorded car truth: (column, CarTruth field)."""

CAR_TRUTH_CORNER_SERIES = (
    ("ww_{c}_radps", "hub_speed_radps"),
    ("wr_{c}_radps", "wheel_speed_radps"),
    ("th_{c}_rad", "twist_rad"),
    ("z_{c}_m", "z_m"),
    ("xi_{c}", "xi"),
    ("fz_{c}_n", "normal_load_n"),
    ("fx_{c}_n", "friction_force_n"),
    ("mu_{c}", "mu"),
    ("tb_{c}_nm", "brake_torque_nm"),
    ("td_{c}_nm", "drive_torque_nm"),
    ("vr_{c}_mps", "slip_velocity_mps"),
)
"""Per-corner columns of a recorded car truth: (column pattern, CarTruth field)."""

CAR_TRUTH_COLUMNS = (
    "t_s",
    *(name for name, _ in CAR_TRUTH_SERIES),
    *(pattern.format(c=c) for pattern, _ in CAR_TRUTH_CORNER_SERIES for c in CORNERS),
)
"""Columns of a recorded car truth (``sim-ecu record``), per-corner ones grouped by quantity."""


def car_truth_table(truth: CarTruth, index: np.ndarray | None = None) -> np.ndarray:
    """The truth as rows of `CAR_TRUTH_COLUMNS` (the samples at ``index``, all by default)."""
    k = np.arange(truth.t_s.size) if index is None else index
    series = [getattr(truth, name)[k] for _, name in CAR_TRUTH_SERIES]
    corners = [getattr(truth, name)[k] for _, name in CAR_TRUTH_CORNER_SERIES]
    return np.column_stack([truth.t_s[k], *series, *corners])


def run_car(
    scenario: CarScenario,
    sample_rate_hz: float,
    internal_step_s: float = DEFAULT_CAR_STEP_S,
    t_end_s: float | None = None,
    progress: Callable[[float], None] | None = None,
) -> CarTruth:
    """Integrate the car through a scenario and sample it.

    Parameters
    ----------
    scenario : CarScenario
        The scenario.
    sample_rate_hz : float
        Rate at which the trajectory is sampled [Hz]; the integrator's step is the largest
        step <= ``internal_step_s`` that divides the sample period.
    internal_step_s : float
        Largest integrator step [s].
    t_end_s : float, optional
        End of the run [s]; the scenario's duration by default.
    progress : callable, optional
        Called with the fraction done, about every 1% of the run.
    """
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0.0):
        raise ValueError(f"sample rate must be finite and > 0, got {sample_rate_hz!r}")
    params = scenario.params
    plant = CarPlant(params)
    integrator = CarIntegrator(plant)
    period = 1.0 / sample_rate_hz
    sub = max(1, math.ceil(period / internal_step_s - 1e-9))
    h = period / sub
    t_end = scenario.duration_s if t_end_s is None else t_end_s
    n = int(round(t_end / period))
    ts = period * np.arange(n + 1)
    # Inputs at every step's midpoint, computed at once: the loop only reads them.
    t_mid = (np.arange(n * sub) + 0.5) * h
    brake = _interp(scenario.brake_points, t_mid).tolist()
    drive = _interp(scenario.drive_points, t_mid).tolist()
    grade = _interp(scenario.grade_points, t_mid).tolist()
    starts = np.array([seg.start_s for seg in scenario.road])
    segment = (np.searchsorted(starts, t_mid, side="right") - 1).tolist()
    road_xi = [seg.xi for seg in scenario.road]
    q = car_initial_state(params, scenario.initial_speed_mps, scenario.drive_command_at(0.0))
    xs = np.empty((n + 1, q.size))
    xs[0] = q
    report_every = max(1, n // 100)
    j = 0
    for k in range(n):
        for _ in range(sub):
            u = CarInputs(brake[j], drive[j], road_xi[segment[j]], grade[j])
            q = integrator.step(q, h, u)
            j += 1
        xs[k + 1] = q
        if progress is not None and k % report_every == 0:
            progress(k / n)
    return _sampled_truth(scenario, plant, ts, xs, h)


def _sampled_truth(
    scenario: CarScenario, plant: CarPlant, ts: np.ndarray, xs: np.ndarray, h: float
) -> CarTruth:
    params = scenario.params
    # The adhesion at a sample is the value the car ran with just before it.
    xi = np.array([scenario.xi_at(max(t - 0.5 * h, 0.0)) for t in ts])
    grade = _interp(scenario.grade_points, ts)
    accel = np.empty(ts.size)
    fz = np.empty((ts.size, N_CORNERS))
    mu = np.empty((ts.size, N_CORNERS))
    vr = np.empty((ts.size, N_CORNERS))
    for k in range(ts.size):
        forces = plant.forces(xs[k], CarInputs(0.0, 0.0, tuple(xi[k]), float(grade[k])))
        accel[k] = forces.accel_mps2
        fz[k], mu[k], vr[k] = forces.normal_load_n, forces.mu, forces.slip_velocity_mps
    corners = corner_view(xs)
    v = xs[:, BodyState.V]
    drive_total = xs[:, BodyState.TD]
    gear = params.gearbox.gears(v)
    return CarTruth(
        t_s=ts,
        v_mps=v,
        a_mps2=accel,
        grade_rad=grade,
        brake_cmd_nm=_interp(scenario.brake_points, ts),
        drive_cmd_nm=_interp(scenario.drive_points, ts),
        engine_torque_nm=params.gearbox.engine_torque_nm(drive_total, gear),
        gear=gear,
        hub_speed_radps=corners[:, CornerState.WW],
        wheel_speed_radps=corners[:, CornerState.WR],
        twist_rad=corners[:, CornerState.TH],
        z_m=corners[:, CornerState.Z],
        xi=xi,
        normal_load_n=fz,
        friction_force_n=fz * mu,
        mu=mu,
        brake_torque_nm=corners[:, CornerState.TB],
        drive_torque_nm=drive_total[:, None] * params.drive_share[None, :],
        slip_velocity_mps=vr,
        scenario=scenario,
    )


# -- the built-in scenarios -------------------------------------------------------------------

TORQUE_RAMP_S = 0.5
"""How long the driver takes to change the brake or drive torque between levels [s]."""


@dataclass(frozen=True)
class _Phase:
    """A stretch of driving: hold an acceleration (positive drives, negative brakes)."""

    duration_s: float
    accel_g: float


def _plan(
    params: CarParams,
    v0_mps: float,
    phases: Sequence[_Phase],
    grade: Callable[[float], float],
) -> tuple[Points, Points, list[tuple[float, float]]]:
    """Brake and drive torque commands for a sequence of phases.

    Each phase's torque is what a steady acceleration at the phase's planned mean speed
    needs against the resistances (on the grade at the phase's middle): a drive torque if
    that force is positive, else a brake torque, reached over `TORQUE_RAMP_S` from the
    previous phase's (the first phase's is held from t = 0). Returns the brake points, the
    drive points and the planned (start time, speed) of each phase.
    """
    # Force at the ground per unit of drive or brake torque command [1/m].
    drive_gain = float(np.sum(params.drive_share / params.radius_m))
    brake_gain = float(np.sum(params.brake_share / params.radius_m))
    brake: list[tuple[float, float]] = []
    drive: list[tuple[float, float]] = []
    planned: list[tuple[float, float]] = []
    t, v = 0.0, v0_mps
    for ph in phases:
        a = ph.accel_g * params.gravity_mps2
        v_mid = v + 0.5 * a * (ph.duration_s - TORQUE_RAMP_S)
        force = params.mass_kg * a + resistance_force_n(
            params, v_mid, grade(t + 0.5 * ph.duration_s)
        )
        drive_nm, brake_nm = max(force, 0.0) / drive_gain, max(-force, 0.0) / brake_gain
        if not drive:
            drive.append((0.0, drive_nm))
            brake.append((0.0, brake_nm))
        else:
            drive += [(t, drive[-1][1]), (t + TORQUE_RAMP_S, drive_nm)]
            brake += [(t, brake[-1][1]), (t + TORQUE_RAMP_S, brake_nm)]
        planned.append((t, v))
        v += a * (ph.duration_s - TORQUE_RAMP_S)
        t += ph.duration_s
    return tuple(brake), tuple(drive), planned


def _car_normal(params: CarParams) -> CarScenario:
    v0 = 17.0
    phases = (
        _Phase(1.5, 0.0),
        _Phase(3.0, 0.15),
        _Phase(2.0, 0.0),
        _Phase(3.0, -0.12),
        _Phase(2.5, 0.0),
        _Phase(3.0, 0.05),
        _Phase(2.0, 0.0),
        _Phase(3.0, -0.10),
        _Phase(4.0, 0.0),
    )
    grade_points = (
        (0.0, 0.0),
        (2.0, 0.0),
        (4.0, math.atan(0.02)),
        (8.0, math.atan(0.02)),
        (10.0, 0.0),
        (16.0, 0.0),
        (18.0, math.atan(-0.015)),
        (21.0, math.atan(-0.015)),
        (23.0, 0.0),
    )

    def grade(t: float) -> float:
        return float(_interp(grade_points, np.array([t]))[0])

    brake, drive, planned = _plan(params, v0, phases, grade)
    change_s = 11.0
    v_change = planned[4][1]  # the cruise between the dry and the wet part
    rear_s = change_s + params.wheelbase_m / v_change
    return CarScenario(
        name="car-normal",
        description=(
            "Whole car, normal driving on dry then wet: 0.15 g / 0.05 g acceleration, "
            "0.12 g / 0.10 g braking, cruising between, grades of +2% and -1.5%"
        ),
        duration_s=sum(ph.duration_s for ph in phases),
        initial_speed_mps=v0,
        road=(
            uniform_road(0.0, DRY_XI, "dry"),
            CarRoadSegment(change_s, (WET_XI, WET_XI, DRY_XI, DRY_XI), "wet front, dry rear"),
            uniform_road(round(rear_s, 3), WET_XI, "wet"),
        ),
        brake_points=brake,
        drive_points=drive,
        grade_points=grade_points,
        params=params,
    )


def _car_split_mu(params: CarParams) -> CarScenario:
    v0 = 22.0
    phases = (
        _Phase(1.5, 0.0),
        _Phase(3.0, -0.06),
        _Phase(1.5, 0.0),
        _Phase(3.0, -0.13),
        _Phase(1.5, 0.0),
        _Phase(3.0, 0.03),
        _Phase(1.5, 0.0),
    )
    grade_points = ((0.0, 0.0),)
    brake, drive, _ = _plan(params, v0, phases, lambda t: 0.0)
    return CarScenario(
        name="car-split-mu",
        description=(
            "Whole car on split mu, dry left and snow right: 0.06 g then 0.13 g braking, "
            "0.03 g acceleration"
        ),
        duration_s=sum(ph.duration_s for ph in phases),
        initial_speed_mps=v0,
        road=(split_road(0.0, DRY_XI, SNOW_XI, "dry left, snow right"),),
        brake_points=brake,
        drive_points=drive,
        grade_points=grade_points,
        params=params,
    )


HARD_BRAKE_RAMP_S = 0.5
HARD_BRAKE_HOLD_S = 0.15
HARD_BRAKE_RELEASE_S = 0.1
HARD_BRAKE_SEGMENT_S = 2.5
"""Each surface of the hard-braking scenario: a brake ramp starting 0.5 s into the segment,
held briefly at its peak and released, then cruising until the next surface [s]."""


def _car_hard_braking(params: CarParams) -> CarScenario:
    # (xi, label, peak total brake torque [N m], speed when the car reaches the surface [m/s]);
    # each peak is about 1.2 times the torque at which the front tyres' slip runs away.
    surfaces = (
        (DRY_XI, "dry", 2900.0, 28.0),
        (WET_XI, "wet", 1300.0, 25.2),
        (SNOW_XI, "snow", 1000.0, 23.9),
    )
    brake: list[tuple[float, float]] = [(0.0, 0.0)]
    drive: list[tuple[float, float]] = []
    road: list[CarRoadSegment] = []
    for i, (xi, label, peak_nm, v_mps) in enumerate(surfaces):
        t0 = HARD_BRAKE_SEGMENT_S * i
        t_brake = t0 + 0.5
        t_peak = t_brake + HARD_BRAKE_RAMP_S
        t_release = t_peak + HARD_BRAKE_HOLD_S
        t_off = t_release + HARD_BRAKE_RELEASE_S
        if i == 0:
            road.append(uniform_road(0.0, xi, label))
        else:
            # The surface changes while cruising; the rear axle meets it a wheelbase later.
            before = surfaces[i - 1][1]
            road.append(
                CarRoadSegment(t0, (xi, xi, *road[-1].xi[2:]), f"{label} front, {before} rear")
            )
            road.append(uniform_road(round(t0 + params.wheelbase_m / v_mps, 3), xi, label))
        cruise = cruise_torque_nm(params, v_mps, 0.0)
        drive += [(t0, cruise), (t_brake - 0.1, cruise), (t_brake, 0.0)]
        drive += [(t_off, 0.0), (t_off + TORQUE_RAMP_S, cruise)]
        brake += [(t_brake, 0.0), (t_peak, peak_nm), (t_release, peak_nm), (t_off, 0.0)]
    return CarScenario(
        name="car-hard-braking",
        description=(
            "Whole car: brake ramps into the sliding regime of the front tyres on dry, wet and snow"
        ),
        duration_s=HARD_BRAKE_SEGMENT_S * len(surfaces),
        initial_speed_mps=surfaces[0][3],
        road=tuple(road),
        brake_points=tuple(brake),
        drive_points=tuple(drive),
        grade_points=((0.0, 0.0),),
        params=params,
    )


def _car_scenarios() -> dict[str, CarScenario]:
    params = default_car_params()
    built = (_car_normal(params), _car_split_mu(params), _car_hard_braking(params))
    return {sc.name: sc for sc in built}


CAR_SCENARIOS: dict[str, CarScenario] = _car_scenarios()
"""Built-in whole-car scenarios by name."""


def get_car_scenario(name: str) -> CarScenario:
    """Look a whole-car scenario up by name, with a message listing the known ones."""
    try:
        return CAR_SCENARIOS[name]
    except KeyError:
        raise ValueError(
            f"unknown car scenario {name!r}; known: {', '.join(CAR_SCENARIOS)}"
        ) from None
