"""ECU and service on the in-process virtual bus, and the service alone on the ECU's frames
released on time, scored like the offline run."""

from __future__ import annotations

import numpy as np

from estimator_svc.apps.bus_run import run_on_scheduled_bus, run_on_virtual_bus
from estimator_svc.apps.simulate import estimate, metrics_of, sensor_noise
from estimator_svc.core.estimator import EstimatorKind
from sim_ecu.ecu import PLANT_MESSAGES
from sim_ecu.scenarios import NoiseModel, SensorSpec, default_sensors, get_scenario

from .conftest import truth_of

# On the virtual bus the ECU's thread, the listener's and the service's share one
# interpreter. On a slow host (the observer step measured 52 us one day here, 30 us on
# another) a 1 kHz loop there missed 40-80% of its periods, and the estimate then moved by
# the missed periods, not by the bus: 500 Hz with the ECU sending every 2 ms halves the
# load, and the estimate's accuracy is checked on the scheduled bus, which has no threads.
PERIOD_MS = 2.0


def _overrides(spec: SensorSpec, period_ms: float) -> dict[str, dict[str, float]]:
    noise = sensor_noise(get_scenario("paper"), spec)
    return {
        "loop": {"period_ms": period_ms},
        "estimator": {
            "speed_sigma_mps": noise.speed_sigma_mps,
            "wheel_sigma_radps": noise.wheel_sigma_radps,
        },
    }


def test_the_virtual_bus_carries_every_period_as_one_estimate_frame() -> None:
    sc = get_scenario("paper")
    spec = default_sensors(NoiseModel.REALISTIC, seed=1)
    run = run_on_virtual_bus(
        sc,
        spec,
        seconds=2.5,
        truth=truth_of("paper", 1000.0),
        overrides=_overrides(spec, PERIOD_MS),
        cycle_s={name: PERIOD_MS * 1e-3 for name in PLANT_MESSAGES},
    )
    # One estimate frame per wake-up of the loop: a loaded machine misses periods (counted
    # as overruns) and never sends a burst for them, so frames and wake-ups match exactly
    # however loaded the machine is; the missed periods do not stop the run. The service
    # runs 2.55 s (1275 periods); a stall at the very end is counted by no later wake-up
    # (a loaded 1 kHz run counted 2492 of 2550), so 0.25 s of it are allowed for.
    loop = run.summary["loop"]
    assert run.estimate_frames == loop["wakeups"] > 0
    assert loop["wakeups"] + loop["overruns"] >= (2.55 - 0.25) / (PERIOD_MS * 1e-3)
    assert run.summary["rx"]["bad_frames"] == 0
    g = run.on_truth_grid()
    assert g["valid"].any() and np.all(np.isfinite(g["xi"][g["valid"]]))
    # What was published as valid is near the truth however many periods were missed:
    # the band is the estimator's own 90% statement; half the valid samples inside it
    # leaves room for the held inputs of missed periods (four runs here: 0.93-1.0).
    xi_true = run.ecu.truth.xi[: len(g["t_s"])]
    inside = (g["xi_lo"] <= xi_true) & (xi_true <= g["xi_hi"])
    assert inside[g["valid"]].mean() > 0.5


def test_the_service_on_frames_released_on_time_matches_the_offline_estimate_on_snow() -> None:
    sc = get_scenario("paper")
    spec = default_sensors(NoiseModel.REALISTIC, seed=1)
    truth = truth_of("paper", 1000.0)
    run = run_on_scheduled_bus(sc, spec, truth=truth, overrides=_overrides(spec, 1.0))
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
