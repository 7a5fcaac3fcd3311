"""Estimates over Zenoh, received by a separate subscriber process on loopback."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from estimator_svc.adapters.zenoh_out import (
    ESTIMATE_SCHEMA,
    SCHEMA_VERSION,
    STATUS_SCHEMA,
    ZenohOutput,
)
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import Service
from sim_ecu.ecu import EcuConfig, SimulatedEcu
from sim_ecu.scenarios import default_sensors, get_scenario

from .conftest import truth_of
from .test_service import MS, ScriptedBus

SUBSCRIBER = Path(__file__).with_name("zenoh_subscriber.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _matching(svc: Service) -> bool:
    """Whether the estimate publisher sees the subscriber, wherever the session runs."""
    if svc.worker is not None:
        svc.worker.poll()
        return bool(svc.worker.report.get("zenoh", {}).get("matching"))
    assert isinstance(svc.zenoh, ZenohOutput)
    return svc.zenoh.matching


def drive_paper(
    svc: Service, bus: ScriptedBus, n: int, matched: Callable[[], bool] | None = None
) -> None:
    """Once a subscriber matches (``matched``; by default the estimate's key), feed the
    service ``n`` periods of the paper drive's frames, a tick each, at about a loop's pace."""
    ready = matched if matched is not None else (lambda: _matching(svc))
    t_end = time.monotonic() + 10
    while not ready() and time.monotonic() < t_end:
        time.sleep(0.05)  # declarations reach the peer asynchronously
    assert ready()
    ecu = SimulatedEcu(EcuConfig(get_scenario("paper"), default_sensors()), truth_of("paper", 1e3))
    for k in range(n):
        for name in ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront"):
            bus.rx.append(ecu.frame(name, k * 1e-3))
        svc.keeper.index = k
        svc.tick(k * MS, 1, k * 1e-3)
        if k % 50 == 0:
            time.sleep(0.005)  # a loop's pace, roughly: the session thread sends


@pytest.mark.parametrize("where", ["process", "thread"])
def test_a_subscriber_process_gets_every_estimate_status_config_and_liveliness(
    where: str,
) -> None:
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    cfg = cfg_mod.load(
        overrides={
            "zenoh": {"enabled": True, "listen": [endpoint], "vehicle_id": "test-car"},
            "loop": {"output_worker": where},
        }
    )
    bus = ScriptedBus()
    svc = Service(cfg, bus=bus)
    svc.open()
    assert svc.zenoh is not None
    n = 1000
    # The subscriber listens until every estimate and status has come (60 s: only the bound
    # of a failing test), then asks the queryables.
    sub = subprocess.Popen(
        [
            sys.executable,
            str(SUBSCRIBER),
            endpoint,
            "vehicle/test-car",
            "60",
            f"friction/FL={n}",
            f"status={n // 100}",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert sub.stdout is not None and sub.stdout.readline().strip() == "ready"
        drive_paper(svc, bus, n)
        out, _ = sub.communicate(timeout=120)
    finally:
        if sub.poll() is None:
            sub.kill()
        svc.close()
    res = json.loads(out.strip().splitlines()[-1])
    est_key = "vehicle/test-car/friction/FL"
    # Every estimate reaches the subscriber in order: loopback, one publisher, no congestion.
    assert res["counts"][est_key] == n
    assert res["t_mono"][est_key] == sorted(res["t_mono"][est_key])
    first = res["first"][est_key]
    assert first["schema"] == ESTIMATE_SCHEMA and first["version"] == SCHEMA_VERSION
    assert first["t_wall_ns"] > 1.6e18 and "xi" in first and "valid" in first
    assert res["counts"]["vehicle/test-car/status"] == n // 100
    assert res["first"]["vehicle/test-car/status"]["schema"] == STATUS_SCHEMA
    assert res["answers"]["config"]["zenoh"]["vehicle_id"] == "test-car"
    assert abs(res["answers"]["friction/FL"]["xi"] - 4.0) < 0.05  # the latest: snow, converged
    assert res["answers"]["status"]["state"] in ("running", "degraded")
    assert res["alive"] == ["vehicle/test-car/alive"]
