"""Shared fixtures: plant trajectories are expensive, so each is computed once per session."""

from __future__ import annotations

import functools
import math
import os
import threading
import time
from collections.abc import Callable

import pytest

from sim_ecu.car_scenarios import CarTruth
from sim_ecu.ecu import SAMPLE_RATE_HZ, cached_truth
from sim_ecu.scenarios import Truth, get_scenario, run_plant

# The HIL suite needs a real vcan link: tests/hil/test_hil_vcan.py runs it (inside
# user-mode-linux where the host has none) with HIL_INSIDE=1.
collect_ignore = [] if os.environ.get("HIL_INSIDE") == "1" else ["hil/inside"]


@functools.cache
def truth_of(name: str, rate_hz: float) -> Truth:
    """Plant trajectory of a built-in scenario, sampled at rate_hz (cached; at the ECU's
    rate also on disk, where the simulated ECU finds it)."""
    if rate_hz == SAMPLE_RATE_HZ:
        return cached_truth(get_scenario(name))
    return run_plant(get_scenario(name), rate_hz)


@pytest.fixture(scope="session")
def paper_truth_1khz() -> Truth:
    return truth_of("paper", 1000.0)


DEADLINE_S = 30.0
"""Only bounds a failing test: how long something that must happen is waited for. Nothing
passes or fails on how fast it happens."""


def wait_for(condition: Callable[[], object], what: str) -> None:
    """Poll ``condition`` until it holds; fail if it never does within `DEADLINE_S`."""
    t_end = time.monotonic() + DEADLINE_S
    while not condition():
        if time.monotonic() > t_end:
            raise AssertionError(f"not within {DEADLINE_S:g} s: {what}")
        time.sleep(0.01)


def returns(call: Callable[[], None]) -> None:
    """Run ``call`` in a thread of its own and fail if it has not returned within
    `DEADLINE_S`: a call that waits on something the test holds never returns."""
    failed: list[BaseException] = []

    def run() -> None:
        try:
            call()
        except BaseException as exc:  # handed to the test's thread
            failed.append(exc)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(DEADLINE_S)
    assert not t.is_alive(), f"{call} did not return within {DEADLINE_S:g} s"
    if failed:
        raise failed[0]


@functools.cache
def car_truth_of(name: str) -> CarTruth:
    """Trajectory of a built-in whole-car scenario at the ECU's 1 kHz (cached in memory and
    on disk, where the simulated ECU finds it)."""
    from sim_ecu.car_ecu import cached_car_truth
    from sim_ecu.car_scenarios import get_car_scenario

    return cached_car_truth(get_car_scenario(name))


CAR_TEST_DRIVE_S = 3.0


@functools.cache
def car_test_drive() -> CarTruth:
    """A short drive of the whole car at 1 kHz that passes through every ABS mode: cruise,
    full throttle, coasting, braking hard enough to slip, on split mu (dry left, snow right)
    and a grade rising from 0 to 3%."""
    from sim_ecu.car import cruise_torque_nm, default_car_params
    from sim_ecu.car_scenarios import DRY_XI, SNOW_XI, CarScenario, run_car, split_road

    params = default_car_params()
    cruise = cruise_torque_nm(params, 20.0, 0.0)
    scenario = CarScenario(
        name="test-drive",
        description="",
        duration_s=CAR_TEST_DRIVE_S,
        initial_speed_mps=20.0,
        road=(split_road(0.0, DRY_XI, SNOW_XI, "dry left, snow right"),),
        brake_points=((0.0, 0.0), (1.6, 0.0), (1.9, 700.0), (2.7, 700.0), (2.8, 0.0)),
        drive_points=((0.0, cruise), (0.5, cruise), (0.7, 600.0), (1.2, 600.0), (1.3, 0.0)),
        grade_points=((0.0, 0.0), (CAR_TEST_DRIVE_S, math.atan(0.03))),
        params=params,
    )
    return run_car(scenario, 1000.0)


def record_service(log: dict[str, object], seconds: float) -> tuple[object, object]:
    """Run the service in real time on the paper drive's frames (a virtual bus, realistic
    noise, the scheduled bus's skew) with ``[log]`` set to ``log`` for ``seconds``; the
    configuration and the MCAP it wrote."""
    from estimator_svc.runtime import config as cfg_mod
    from estimator_svc.runtime.service import Service
    from sim_ecu.ecu import EcuConfig, SimulatedEcu
    from sim_ecu.scenarios import NoiseModel, default_sensors
    from sim_ecu.scheduled_bus import ScheduledBus, frame_table

    cfg = cfg_mod.load(overrides={"log": {"enabled": True, **log}})
    svc = Service(cfg)
    ecu = SimulatedEcu(
        EcuConfig(get_scenario("paper"), default_sensors(NoiseModel.REALISTIC)),
        truth_of("paper", 1e3),
    )
    svc.bus = ScheduledBus(frame_table(ecu, svc.mapping.can_filters()), skew=1e-3)
    svc.run(seconds)
    assert svc.mcap is not None
    (mcap,) = svc.mcap.files
    return cfg, mcap
