"""The period of a car: its corners in one batch step, on a ground speed it estimates itself.

`CarPipeline.step` is `Pipeline.step` for several corners (``estimator.corners``), with the
same rules for catch-up, restart, divergence and holding. Per period, on the decoded
`CarInputs`:

1. the ground speed (`core.ground_speed`): the accelerometer's reading, the corners' fresh
   wheel speeds (each weighted by the friction it uses, from its torque and load), and the
   independent speed where there is one;
2. each corner's normal load (`core.vehicle.normal_loads_n`, under the specific force less
   the accelerometer's bias) and net torque (brake minus its share of the drive torque);
3. every corner mapped onto the one observer design (`core.vehicle.CornerMap`) and stepped
   in one batch (the corner model: the speed follows the car's acceleration, the slip is read
   against the ground speed, whose standard deviation widens each corner's band);
4. each corner's estimate published only where it is consistent: a friction level mu_hat
   below the friction the tyre is using (|F_x| / F_z from its torque) is not valid;
5. the car's friction per axle and the lowest (`pipeline.VehicleEstimate`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from estimator_svc.core import estimator as est_mod
from estimator_svc.core import ground_speed as gs
from estimator_svc.core import observer as obs
from estimator_svc.core.recovery import Estimate, SurfaceClass
from estimator_svc.core.vehicle import (
    CORNERS,
    FRONT,
    CornerMap,
    VehicleParams,
    drive_torque_from_forces_nm,
    net_torques_nm,
    normal_loads_n,
    road_torque_nm,
    used_friction,
    used_friction_from_accel,
)

from .pipeline import (
    NOTHING_YET,
    STATE_LIMIT,
    ObserverView,
    PeriodResult,
    Published,
    VehicleEstimate,
    lowest_friction,
    published_of,
)

SPIN_SMOOTHING_S = 0.01
"""Time constant of the wheels' angular accelerations' smoothing [s]."""
INITIAL_SPEED_SIGMA_MPS = 0.5
"""Uncertainty of the first ground speed, taken from the fastest wheel [m/s]."""


class CarInputs(NamedTuple):
    """One period's decoded inputs of a car (SI units), the corners in configuration order."""

    wheel_radps: np.ndarray
    """Each estimated corner's wheel speed [rad/s]."""
    fresh: np.ndarray
    """Whether each wheel speed has a sample the pipeline has not seen."""
    brake_nm: np.ndarray
    """Each corner's brake torque, its share of a shared brake input and its gain applied [N m]."""
    drive_nm: float
    """Total torque at the driven wheels [N m] (NaN: not on the bus, from the force balance)."""
    accel_mps2: float
    """The longitudinal accelerometer's reading (the specific force) [m/s^2]."""
    speed_mps: float
    """The vehicle-speed input [m/s] (NaN where none is mapped)."""
    speed_fresh: bool
    valid: bool
    """Whether every input the car needs is valid now."""


def _vehicle_estimate(corners: tuple[str, ...], pubs: tuple[Published, ...]) -> VehicleEstimate:
    pairs = list(zip(corners, pubs, strict=True))
    front = lowest_friction([(c, p) for c, p in pairs if c.startswith("F")])
    rear = lowest_friction([(c, p) for c, p in pairs if c.startswith("R")])
    low = lowest_friction(pairs)
    return VehicleEstimate(
        front=front[1] if front else None,
        rear=rear[1] if rear else None,
        lowest=low[1] if low else None,
        lowest_corner=low[0] if low else None,
    )


class CarPipeline:
    """Several corners of one car stepped period by period on decoded inputs.

    Parameters
    ----------
    estimator : Estimator
        The corner model's estimator (`core.model.ModelKind.CORNER`), shared by every corner.
    vehicle : VehicleParams
        The car.
    corners : tuple of str
        The estimated corners.
    ground_speed : GroundSpeedConfig
        The ground-speed filter's tuning.
    independent : bool
        Whether the vehicle-speed input is a ground speed (used in the filter) or an ABS's
        reference (checked only: it is the wheels again).
    max_catch_up : int
        As for `Pipeline`.
    speed_quantum_mps : float
        Resolution of the vehicle-speed input [m/s], for the test that tells an ABS
        reference declared independent (0: no test).
    """

    def __init__(
        self,
        estimator: est_mod.Estimator,
        vehicle: VehicleParams,
        corners: tuple[str, ...],
        ground_speed: gs.GroundSpeedConfig,
        independent: bool,
        max_catch_up: int,
        speed_quantum_mps: float = 0.0,
    ) -> None:
        self.estimator = estimator
        self.vehicle = vehicle
        self.corners = corners
        self.index = np.array([CORNERS.index(c) for c in corners])
        self.front = FRONT[self.index]
        self.ground_speed = ground_speed
        self.independent = independent
        self.max_catch_up = max_catch_up
        self.speed_quantum_mps = speed_quantum_mps
        self.period_s = estimator.config.period_s
        self.cmap = CornerMap.of(vehicle, estimator.params)
        self.radius = vehicle.radius_m[self.index]
        self.state: est_mod.EstimatorState | None = None
        self._spin_now: np.ndarray | None = None
        """Each wheel's angular acceleration this period (`_spin`) [rad/s^2]."""
        self._forget_wheels()
        self.gs_state: gs.GroundSpeedState | None = None
        self.reference: gs.GroundSpeed | None = None
        self.derived = gs.DerivedCheck(0, 0)
        """The wheel-derived test of a speed declared independent."""
        self.published: tuple[Published, ...] = (NOTHING_YET,) * len(corners)
        self.invalid_periods = 0
        self.restarts = 0
        self.observer_resets = 0
        self.estimates = 0

    @property
    def started(self) -> bool:
        return self.state is not None

    @property
    def speed_looks_wheel_derived(self) -> bool:
        """Whether the speed declared independent follows the wheels as an ABS reference."""
        return gs.looks_wheel_derived(self.derived)

    @property
    def published_corners(self) -> tuple[Published, ...]:
        return self.published

    def _all(self, values: np.ndarray) -> np.ndarray:
        """Per-corner values of the whole car (FL, FR, RL, RR) for the estimated corners."""
        return values[self.index]

    def _reference(self, inp: CarInputs, h: float, torque: np.ndarray, load: np.ndarray) -> None:
        """Step the ground speed over ``h`` [s] on this period's inputs."""
        cfg = self.ground_speed
        surface = inp.wheel_radps * self.radius
        if self.gs_state is None:
            v0 = inp.speed_mps if self.independent else float(np.max(surface))
            self.gs_state = gs.initial_state(cfg, v0, INITIAL_SPEED_SIGMA_MPS, inp.accel_mps2)
        accel = self.reference.accel_mps2 if self.reference is not None else inp.accel_mps2
        spin = self._spin(inp, h)
        # The road's torque on each wheel from its own angular acceleration: a wheel spinning
        # back up after a hard brake's release is pulled by the road (it still slips) with
        # next to no brake torque left.
        road = road_torque_nm(self.vehicle, self._full(torque), accel, self._inertia, spin)
        used = (np.abs(road) / (self.vehicle.radius_m * self._full(load)))[self.index]
        speed = float(self.gs_state.x[0])
        weights = gs.wheel_weights(cfg, speed, used, road[self.index], h)
        fresh = inp.fresh
        if self.independent and inp.speed_fresh and fresh.all() and self.speed_quantum_mps > 0:
            self.derived = gs.check_derived(
                self.derived,
                inp.speed_mps,
                surface,
                gs.expected_slip_mps(speed, road[self.index], used),
                self.speed_quantum_mps,
            )
        wheels = gs.WheelWeights(*(w[fresh] for w in weights))
        independent = inp.speed_mps if (self.independent and inp.speed_fresh) else None
        self.gs_state, self.reference = gs.step(
            self.gs_state, cfg, h, inp.accel_mps2, surface[fresh], wheels, independent
        )

    def _spin(self, inp: CarInputs, h: float) -> np.ndarray:
        """Each wheel's angular acceleration [rad/s^2] as a four-corner array: the difference
        of its last two fresh samples, smoothed over `SPIN_SMOOTHING_S` (a difference at
        1 kHz multiplies the speed's noise by 1400); the car's a_x / r where a wheel has no
        two samples yet."""
        self._since_wheel += h
        fresh = inp.fresh & np.isfinite(self._last_wheel)
        raw = (inp.wheel_radps[fresh] - self._last_wheel[fresh]) / self._since_wheel[fresh]
        alpha = np.minimum(1.0, self._since_wheel[fresh] / SPIN_SMOOTHING_S)
        old = self._wheel_accel[fresh]
        self._wheel_accel[fresh] = np.where(np.isfinite(old), old + alpha * (raw - old), raw)
        self._last_wheel[inp.fresh] = inp.wheel_radps[inp.fresh]
        self._since_wheel[inp.fresh] = 0.0
        accel = self.reference.accel_mps2 if self.reference is not None else inp.accel_mps2
        out = accel / self.vehicle.radius_m
        known = np.isfinite(self._wheel_accel)
        out[self.index[known]] = self._wheel_accel[known]
        self._spin_now = out
        return out

    def _forget_wheels(self) -> None:
        n = len(self.corners)
        self._last_wheel = np.full(n, math.nan)
        self._since_wheel = np.zeros(n)
        self._wheel_accel = np.full(n, math.nan)
        self._spin_now = None

    @property
    def _inertia(self) -> float:
        return self.estimator.params.wheel_inertia_kgm2

    def _full(self, values: np.ndarray) -> np.ndarray:
        """The estimated corners' values in a four-corner array (the others at zero)."""
        out = np.zeros(len(CORNERS))
        out[self.index] = values
        return out

    def _measurement(
        self, inp: CarInputs, torque: np.ndarray, load: np.ndarray, fresh: bool | np.ndarray
    ) -> obs.Measurement:
        ref = self.reference
        assert ref is not None
        n = len(self.corners)
        loads = self._full(load)
        mapped = self.cmap.torque(self._full(torque), loads, ref.accel_mps2, self._spin_now)[
            self.index
        ]
        wheel = self.cmap.wheel(self._full(inp.wheel_radps))[self.index]
        return obs.Measurement(
            v_mps=np.full(n, ref.speed_mps),
            wr_radps=wheel,
            tb_nm=mapped,
            fresh_sliding=np.broadcast_to(fresh, (n,)).copy(),
            ax_mps2=np.full(n, ref.accel_mps2),
            v_sigma_mps=np.full(n, ref.sigma_mps),
        )

    def _loads_and_torques(self, inp: CarInputs) -> tuple[np.ndarray, np.ndarray]:
        vp = self.vehicle
        bias = self.reference.bias_mps2 if self.reference is not None else 0.0
        force = inp.accel_mps2 - bias
        load = normal_loads_n(vp, force)[self.index]
        drive = inp.drive_nm
        if not math.isfinite(drive):
            speed = self.reference.speed_mps if self.reference is not None else 0.0
            drive = drive_torque_from_forces_nm(vp, force, speed, self._full(inp.brake_nm))
        torque = net_torques_nm(vp, self._full(inp.brake_nm), drive)[self.index]
        return load, torque

    def step(self, inputs: CarInputs, periods: int) -> PeriodResult:
        """Run one period on its inputs; ``periods`` have elapsed since the last call."""
        est = self.estimator
        out = None
        restarted = False
        diverged = None
        load = torque = None
        if inputs.valid:
            gap = periods + self.invalid_periods
            load, torque = self._loads_and_torques(inputs)
            if self.state is None or gap > self.max_catch_up + 1:
                if self.state is not None:
                    self.restarts += 1
                self.gs_state = None
                self.reference = None
                self._forget_wheels()
                self._reference(inputs, gap * self.period_s, torque, load)
                self.state = est_mod.initial_state(
                    est, self._measurement(inputs, torque, load, True)
                )
                restarted = True
            else:
                self._reference(inputs, gap * self.period_s, torque, load)
                if gap > 1:
                    stale = self._measurement(inputs, torque, load, False)
                    for _ in range(gap - 1):
                        self.state, out = est_mod.step(self.state, stale, est)
                meas = self._measurement(inputs, torque, load, inputs.fresh)
                self.state, out = est_mod.step(self.state, meas, est)
                if not _healthy(out):
                    diverged = out.x
                    self.observer_resets += 1
                    self.state = est_mod.initial_state(
                        est, self._measurement(inputs, torque, load, True)
                    )
                    out = None
            self.invalid_periods = 0
        elif self.state is not None:
            self.invalid_periods += periods
        view = None
        if out is not None and load is not None and torque is not None:
            self.published = self._publish(out.estimate, torque, load, inputs.wheel_radps)
            self.estimates += 1
            view = ObserverView(
                out.x[0],
                float(np.asarray(out.e_sliding)[0]),
                float(np.asarray(out.nu)[0]),
                float(np.asarray(out.estimate.f3)[0]),
            )
        else:
            self.published = tuple(p.held() for p in self.published)
        pubs = self.published
        return PeriodResult(
            inputs,
            pubs,
            out is not None,
            view,
            restarted,
            diverged,
            reference=self.reference,
            vehicle=_vehicle_estimate(self.corners, pubs),
        )

    def _publish(
        self, e: Estimate, torque: np.ndarray, load: np.ndarray, wheel: np.ndarray
    ) -> tuple[Published, ...]:
        """Each corner's estimate, valid only where its friction covers the friction in use:
        mu_hat = h(v_r) / xi is the grip's level, to which the tyre's viscous part
        sigma2 |v_r| adds at the corner's slip velocity v_r."""
        ref = self.reference
        assert ref is not None
        full_t, full_l = self._full(torque), self._full(load)
        # The friction in use by two measures: from each corner's torque, and from the
        # accelerometer's total force shared as the torques are. The larger one counts.
        used = np.maximum(
            used_friction(self.vehicle, full_t, full_l, ref.accel_mps2, self._inertia),
            used_friction_from_accel(
                self.vehicle,
                full_t,
                np.where(full_l > 0, full_l, 1.0),
                ref.specific_force_mps2,
                ref.speed_mps,
            ),
        )[self.index]
        viscous = self.estimator.params.lugre_viscous_s_per_m * np.abs(
            ref.speed_mps - wheel * self.radius
        )
        ok = ~(np.asarray(e.mu) + viscous < used)
        pubs = []
        for i, p in enumerate(_per_corner(e)):
            if p.valid and not ok[i]:
                # The tyre uses more friction than the estimate says it has: the model does
                # not explain these data, whatever its band says.
                p = p._replace(valid=False, surface=SurfaceClass.UNKNOWN)
            pubs.append(p)
        return tuple(pubs)


def _per_corner(e: Estimate) -> list[Published]:
    """Each corner's published form of a batch estimate."""
    cols = [np.asarray(f).tolist() for f in e]
    return [published_of(Estimate(*row)) for row in zip(*cols, strict=True)]


def _healthy(out: est_mod.EstimatorOutput) -> bool:
    """Whether every corner's state and estimate are finite and within physical bounds."""
    e = out.estimate
    valid = np.asarray(e.valid)
    xi = np.asarray(e.xi)
    return bool(
        np.abs(out.x).max() < STATE_LIMIT
        and np.all(np.isfinite(np.asarray(out.nu)))
        and np.all(~valid | np.isfinite(xi))
    )
