"""ECU and service on the in-process virtual bus, scored like the offline run."""

from __future__ import annotations

import numpy as np

from estimator_svc.bus_run import run_on_virtual_bus
from estimator_svc.core.estimator import EstimatorKind
from estimator_svc.simulate import declared_noise, estimate, metrics_of
from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario

from .conftest import truth_of


def test_bus_run_matches_the_offline_estimate_on_snow() -> None:
    sc = get_scenario("paper")
    truth = truth_of("paper", 1000.0)
    spec = default_sensors(NoiseModel.REALISTIC, seed=1)
    noise = declared_noise(sc, spec)
    run = run_on_virtual_bus(
        sc,
        spec,
        seconds=2.5,
        truth=truth,
        overrides={
            "estimator": {
                "speed_sigma_mps": noise.speed_sigma_mps,
                "wheel_sigma_radps": noise.wheel_sigma_radps,
            }
        },
    )
    # One estimate frame per wake-up of the loop: a loaded machine misses periods (counted
    # as overruns) and never sends a burst for them, so frames and wake-ups match exactly
    # however loaded the machine is; the missed periods do not stop the run. The service
    # runs 2.55 s (2550 periods); a stall at the very end is counted by no later wake-up
    # (a loaded CI run counted 2492), so 0.25 s of it are allowed for.
    loop = run.summary["loop"]
    assert run.estimate_frames == loop["wakeups"]
    assert loop["wakeups"] + loop["overruns"] >= 2300
    assert run.summary["rx"]["bad_frames"] == 0
    snow_bus = run.metrics().plateaus[0]
    _, off = estimate(sc, truth, spec, EstimatorKind.IMPLICIT_STA, 1000.0)
    snow_off = metrics_of(sc, truth, off).plateaus[0]
    assert snow_bus.median_err is not None and snow_off.median_err is not None
    # Offline the median error on snow is ~0.2%; over the bus the samples are the same but
    # the service may see a frame one period late or two in one period. 1 percentage point
    # is several times the spread between runs seen on this host.
    assert snow_bus.median_err < 0.01
    assert abs(snow_bus.median_err - snow_off.median_err) < 0.01
    assert snow_bus.valid_fraction > 0.7
    g = run.on_truth_grid()
    assert np.all(np.isfinite(g["xi"][g["valid"]]))
