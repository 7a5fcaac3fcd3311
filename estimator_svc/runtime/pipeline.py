"""The estimator's period: decoded inputs and elapsed periods in, the period's result out.

`Pipeline.step` is what the live service, the HIL runs and playback share. It holds
no bus, no clock and no sink: the caller hands it one period's `Inputs` and the number
of periods since the last call, and publishes the `PeriodResult` wherever it wants.

* While the inputs are valid, the observer steps once per elapsed period: after an
  overrun the missed periods are stepped on the held inputs (openpilot's Ratekeeper
  catch-up), and after more than ``max_catch_up`` periods without a step the observer
  restarts from the measurements.
* While the inputs are invalid nothing is stepped: the last estimate is published again
  with its valid and observable flags cleared, never extrapolated.
* A non-finite or diverging observer state (beyond `STATE_LIMIT`) re-initialises the
  observer from the measurements; that period publishes nothing new.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Protocol

import numpy as np

from estimator_svc.core import estimator as est_mod
from estimator_svc.core import observer as obs
from estimator_svc.core.recovery import Estimate, SurfaceClass, classify_surface

STATE_LIMIT = 1e6
"""Observer state components beyond this are divergence (speeds are below 1e2 m/s and
rad/s, the bristle state below 1e-2 m)."""


class Inputs(NamedTuple):
    """One period's decoded inputs (SI units), as the receive path holds them."""

    v_mps: float
    """Vehicle speed [m/s] (the last good value; NaN before the first)."""
    wheel_radps: float
    """Wheel speed of the estimated corner [rad/s]."""
    brake_nm: float
    """Brake torque of the estimated corner [N m]."""
    valid: bool
    """Whether every input is valid now."""
    fresh_wheel: bool
    """Whether the wheel speed has a sample the observer has not seen."""


class Published(NamedTuple):
    """The estimate as published in a period (new, or the last one held)."""

    xi: float
    xi_lo: float
    xi_hi: float
    """90% band of xi [-]."""
    mu: float
    confidence: float
    """100 - the relative standard deviation of xi in percent, in [0, 100]."""
    observable: bool
    valid: bool
    surface: SurfaceClass

    @property
    def xi_band(self) -> float:
        """Half-width of the 90% band [-]."""
        return 0.5 * (self.xi_hi - self.xi_lo)

    def held(self) -> Published:
        """The same values with the flags cleared: what is published while nothing is new."""
        return self._replace(observable=False, valid=False, surface=SurfaceClass.UNKNOWN)


NOTHING_YET = Published(
    xi=math.nan,
    xi_lo=math.nan,
    xi_hi=math.nan,
    mu=math.nan,
    confidence=0.0,
    observable=False,
    valid=False,
    surface=SurfaceClass.UNKNOWN,
)


class ObserverView(NamedTuple):
    """The observer's internals after a step, for the log."""

    x: np.ndarray
    """State estimate in the model's coordinates."""
    e_sliding: float
    nu: float
    f3: float


class VehicleEstimate(NamedTuple):
    """The car's friction from its corners: per axle, and the lowest.

    Each is the corner of lowest friction (highest xi) among the valid ones of its set, with
    that corner's band: the conservative reading of a split road. None where no corner of the
    set is valid.
    """

    front: Published | None
    rear: Published | None
    lowest: Published | None
    lowest_corner: str | None


class PeriodResult(NamedTuple):
    """What one period did."""

    inputs: Any
    """The period's `Inputs` (one corner) or `car_pipeline.CarInputs` (a car)."""
    estimates: tuple[Published, ...]
    """The published estimate of each corner, in the configuration's corner order."""
    stepped: bool
    """Whether the observer stepped (a new estimate) in this period."""
    observer: ObserverView | None
    """The first corner's observer internals, where it stepped."""
    restarted: bool
    """Whether the observer (re)started from the measurements in this period."""
    diverged: np.ndarray | None
    """The state that diverged, if the observer was re-initialised in this period."""
    reference: Any = None
    """The ground speed the corners used (`core.ground_speed.GroundSpeed`), for a car."""
    vehicle: VehicleEstimate | None = None

    @property
    def estimate(self) -> Published:
        """The first (or only) corner's estimate."""
        return self.estimates[0]


class PeriodPipeline(Protocol):
    """What the service and playback need of a pipeline (`Pipeline`, `CarPipeline`)."""

    restarts: int
    observer_resets: int
    estimates: int

    @property
    def started(self) -> bool: ...

    @property
    def published_corners(self) -> tuple[Published, ...]: ...

    def step(self, inputs: Any, periods: int) -> PeriodResult: ...


def lowest_friction(pubs: list[tuple[str, Published]]) -> tuple[str, Published] | None:
    """The valid estimate of highest xi (lowest friction), with its corner; None if none is
    valid."""
    valid = [(c, p) for c, p in pubs if p.valid]
    return max(valid, key=lambda cp: cp[1].xi) if valid else None


def _healthy(out: est_mod.EstimatorOutput) -> bool:
    """Whether the observer's state and estimate are finite and within physical bounds."""
    e = out.estimate
    # NaN compares false, so one bound catches non-finite values too.
    return bool(
        np.abs(out.x).max() < STATE_LIMIT
        and abs(float(out.nu)) < math.inf
        and (not e.valid or abs(float(e.xi)) < math.inf)
    )


def published_of(e: Estimate) -> Published:
    """The published form of one corner's estimate."""
    valid = bool(e.valid)
    return Published(
        xi=float(e.xi),
        xi_lo=float(e.xi_lo),
        xi_hi=float(e.xi_hi),
        mu=float(e.mu),
        confidence=max(0.0, min(100.0, 100.0 * (1.0 - float(e.rel_std)))),
        observable=bool(e.observable),
        valid=valid,
        surface=classify_surface(float(e.xi), valid),
    )


class Pipeline:
    """The estimator stepped period by period on decoded inputs.

    Parameters
    ----------
    estimator : Estimator
        The built estimator (design and recovery constants).
    max_catch_up : int
        Periods without a step that are caught up on the held inputs; after a longer
        stretch the observer restarts from the measurements.
    """

    def __init__(self, estimator: est_mod.Estimator, max_catch_up: int) -> None:
        self.estimator = estimator
        self.max_catch_up = max_catch_up
        self.state: est_mod.EstimatorState | None = None
        """The estimator's state (None before the first valid inputs)."""
        self.published = NOTHING_YET
        self.invalid_periods = 0
        """Periods since the inputs were last valid (while started)."""
        self.restarts = 0
        """Restarts after an outage longer than ``max_catch_up`` periods."""
        self.observer_resets = 0
        """Re-initialisations after a non-finite or diverging state."""
        self.estimates = 0
        """Periods that published a new estimate."""

    @property
    def started(self) -> bool:
        return self.state is not None

    @property
    def published_corners(self) -> tuple[Published, ...]:
        """The last published estimate of each corner (this one's alone)."""
        return (self.published,)

    def step(self, inputs: Inputs, periods: int) -> PeriodResult:
        """Run one period on its inputs; ``periods`` have elapsed since the last call."""
        est = self.estimator
        out = None
        restarted = False
        diverged = None
        if inputs.valid:
            # Periods since the observer last stepped: 1, more after an overrun or an outage.
            gap = periods + self.invalid_periods
            if self.state is None or gap > self.max_catch_up + 1:
                if self.state is not None:
                    self.restarts += 1
                self.state = est_mod.initial_state(est, _measurement(inputs, True))
                restarted = True
            else:
                stale = _measurement(inputs, False)
                for _ in range(gap - 1):
                    self.state, out = est_mod.step(self.state, stale, est)
                self.state, out = est_mod.step(
                    self.state, _measurement(inputs, inputs.fresh_wheel), est
                )
                if not _healthy(out):
                    diverged = out.x
                    self.observer_resets += 1
                    self.state = est_mod.initial_state(est, _measurement(inputs, True))
                    out = None
            self.invalid_periods = 0
        elif self.state is not None:
            self.invalid_periods += periods
        view = None
        if out is not None:
            self.published = published_of(out.estimate)
            self.estimates += 1
            view = ObserverView(out.x, float(out.e_sliding), float(out.nu), float(out.estimate.f3))
            pub = self.published
        else:
            pub = self.published = self.published.held()
        return PeriodResult(inputs, (pub,), out is not None, view, restarted, diverged)


def _measurement(inputs: Inputs, fresh: bool) -> obs.Measurement:
    return obs.Measurement(inputs.v_mps, inputs.wheel_radps, inputs.brake_nm, fresh)
