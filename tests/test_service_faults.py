"""Faults the service must survive: a lost bus, a foreign sender of our IDs, bus-off, a full
transmit queue, a diverging observer, a wall-clock jump; and systemd's notify protocol."""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import socket
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from estimator_svc.adapters.can.link import REOPEN_BACKOFF_S
from estimator_svc.adapters.can.rx import CAN_ERR_BUSOFF
from estimator_svc.core import _observer_kernel as est_kernel
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import Service
from sim_ecu.ecu import EcuConfig, SimulatedEcu
from sim_ecu.scenarios import default_sensors, get_scenario

from .conftest import truth_of
from .test_service import MS, ScriptedBus

INPUTS = ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront")


@pytest.fixture(scope="module")
def ecu() -> SimulatedEcu:
    sc = get_scenario("paper")
    return SimulatedEcu(EcuConfig(sc, default_sensors()), truth_of("paper", 1000.0))


class FlakyBus(ScriptedBus):
    """A scripted bus whose link can fail: receiving then raises like a downed interface."""

    def __init__(self) -> None:
        super().__init__()
        self.down = False

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.down:
            raise can.CanOperationError("Network is down", errno.ENETDOWN)
        return super()._recv_internal(timeout)


def _tick(svc: Service, bus: ScriptedBus, ecu: SimulatedEcu, k: int, frames: bool = True) -> None:
    if frames:
        for name in INPUTS:
            bus.rx.append(ecu.frame(name, k * 1e-3))
    svc.keeper.index = k
    svc.tick(k * MS, 1, k * 1e-3)


def test_a_lost_bus_is_reopened_with_backoff_and_the_loop_goes_on(
    ecu: SimulatedEcu, caplog: pytest.LogCaptureFixture
) -> None:
    buses: list[FlakyBus] = []
    link_up = [True]

    def factory() -> can.BusABC:
        if not link_up[0]:
            raise OSError(errno.ENODEV, "No such device")
        buses.append(FlakyBus())
        return buses[-1]

    svc = Service(cfg_mod.load())
    svc.link.factory = factory
    svc.open()
    valid = []
    for k in range(1000):  # the paper scenario's estimate is valid from about 0.5 s
        _tick(svc, buses[-1], ecu, k)
        valid.append(svc.published["valid"])
    assert valid[-1] == 1
    # The link goes down (receiving fails) and the interface is deleted for 3 s.
    buses[-1].down = True
    link_up[0] = False
    k_down = 1000
    for k in range(k_down, k_down + 3000):
        svc.keeper.index = k
        svc.tick(k * MS, 1, k * 1e-3)  # no bus, no frames: the loop still runs every period
        valid.append(svc.published["valid"])
    assert svc.bus is None and svc.link.lost == 1 and len(buses) == 1
    # Inputs time out at 10x their cycle time (10 ms for 1 ms frames): invalid soon after.
    assert not any(valid[k_down + 20 : k_down + 3000])
    link_up[0] = True
    k_up = k_down + 3000
    back = None
    for k in range(k_up, k_up + 2000):
        bus = buses[-1] if svc.bus is not None else None
        if bus is not None and back is None:
            back = k
        if bus is not None:
            _tick(svc, bus, ecu, k)
        else:
            svc.keeper.index = k
            svc.tick(k * MS, 1, k * 1e-3)
        valid.append(svc.published["valid"])
    assert back is not None and svc.link.reopened == 1
    # Re-opened within the longest backoff (0.5 s = 500 periods) of the link returning.
    assert back - k_up <= REOPEN_BACKOFF_S[-1] * 1000 + 1
    assert valid[-1] == 1
    # Rate-limited: one warning a second at most (3 s down, a retry every 0.5 s: 3 or 4
    # lines instead of 9).
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert 1 <= len([r for r in warnings if "not back yet" in r.getMessage()]) <= 4
    svc.close()


def test_another_sender_of_our_estimate_id_stops_us_sending_it(ecu: SimulatedEcu) -> None:
    bus = ScriptedBus()
    svc = Service(cfg_mod.load(), bus=bus)
    assert svc.mapping.estimate is not None and svc.mapping.status is not None
    est_id, status_id = svc.mapping.estimate.frame_id, svc.mapping.status.frame_id
    for k in range(100):
        _tick(svc, bus, ecu, k)
    assert sum(m.arbitration_id == est_id for m in bus.sent) == 100
    bus.rx.append(can.Message(arbitration_id=est_id, is_extended_id=False, data=bytes(8)))
    bus.sent.clear()
    for k in range(100, 400):
        _tick(svc, bus, ecu, k)
    assert svc.link.foreign_ids == {est_id: 1}
    assert not any(m.arbitration_id == est_id for m in bus.sent)
    assert any(m.arbitration_id == status_id for m in bus.sent)  # the status still goes out
    assert "another node" in svc.status_text()
    bus.shutdown()


def test_listen_only_sends_nothing_at_all(ecu: SimulatedEcu) -> None:
    bus = ScriptedBus()
    svc = Service(cfg_mod.load(overrides={"bus": {"listen_only": True}}), bus=bus)
    for k in range(1000):
        _tick(svc, bus, ecu, k)
    svc.close()
    bus.shutdown()
    assert bus.sent == [] and svc.published["valid"] == 1


def test_a_full_transmit_queue_is_counted_not_fatal(ecu: SimulatedEcu) -> None:
    bus = ScriptedBus()
    svc = Service(cfg_mod.load(), bus=bus)
    for k in range(50):
        _tick(svc, bus, ecu, k)
    bus.fail_sends = True  # ENOBUFS, as a full socketcan queue answers
    for k in range(50, 150):
        _tick(svc, bus, ecu, k)
    bus.fail_sends = False
    for k in range(150, 200):
        _tick(svc, bus, ecu, k)
    assert svc.link.tx_dropped >= 100 and svc.link.lost == 0 and svc.bus is bus
    assert bus.sent[-1].arbitration_id in (svc.mapping.estimate.frame_id,)  # type: ignore[union-attr]
    bus.shutdown()


def test_bus_off_invalidates_the_inputs_until_fresh_frames(ecu: SimulatedEcu) -> None:
    bus = ScriptedBus()
    svc = Service(cfg_mod.load(), bus=bus)
    for k in range(1000):
        _tick(svc, bus, ecu, k)
    assert svc.published["valid"] == 1
    bus.rx.append(
        can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8), dlc=8)
    )
    _tick(svc, bus, ecu, 1000, frames=False)
    assert svc.published["valid"] == 0 and svc.parser.stats.bus_off == 1
    # Fresh frames of every input arrive at the next period; the observer was not reset.
    _tick(svc, bus, ecu, 1001)
    assert svc.published["valid"] == 1 and svc.pipeline.restarts == 0
    bus.shutdown()


def test_a_diverging_observer_is_reinitialised_and_that_period_is_not_valid(
    ecu: SimulatedEcu,
) -> None:
    bus = ScriptedBus()
    svc = Service(cfg_mod.load(), bus=bus)
    for k in range(1000):
        _tick(svc, bus, ecu, k)
    assert svc.published["valid"] == 1 and svc.pipeline.state is not None
    for bad in (np.nan, np.inf, 1e12):
        flat = svc.pipeline.state.flat.copy()
        flat[est_kernel.S_X] = bad  # the observer's speed
        svc.pipeline.state = svc.pipeline.state._replace(flat=flat)
        _tick(svc, bus, ecu, k := k + 1)
        assert svc.published["valid"] == 0
        for _ in range(500):  # and it converges again from the measurements
            _tick(svc, bus, ecu, k := k + 1)
            if svc.published["valid"]:
                break
        assert svc.published["valid"] == 1 and np.isfinite(svc.published["xi"])
    assert svc.pipeline.observer_resets == 3
    bus.shutdown()


def test_a_wall_clock_jump_changes_no_flag(
    ecu: SimulatedEcu, monkeypatch: pytest.MonkeyPatch
) -> None:
    def run(jump_s: float) -> list[tuple[float, float]]:
        bus = ScriptedBus()
        svc = Service(cfg_mod.load(), bus=bus)
        flags = []
        real = time.time
        for k in range(1500):
            if k == 700:  # the wall clock steps mid-run; the monotonic clock does not
                monkeypatch.setattr(time, "time", lambda: real() + jump_s)
            _tick(svc, bus, ecu, k)
            flags.append((svc.published["valid"], svc.published["observable"]))
        monkeypatch.setattr(time, "time", real)
        bus.shutdown()
        return flags

    reference = run(0.0)
    assert run(3600.0) == reference
    assert run(-3600.0) == reference


def test_run_speaks_systemds_notify_protocol(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "notify"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(1.0)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", "400000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    svc = Service(cfg_mod.load(overrides={"bus": {"interface": "virtual", "channel": "sd"}}))
    got: list[str] = []

    def listen() -> None:  # as systemd does: a datagram queue holds only a few
        with contextlib.suppress(TimeoutError):
            while True:
                got.append(sock.recv(4096).decode())

    reader = threading.Thread(target=listen)
    reader.start()
    svc.run(1.5)
    reader.join()
    sock.close()
    assert got[0].startswith("READY=1") and "STATUS=starting" in got[0]
    pings = [m for m in got if m == "WATCHDOG=1"]
    # A ping every quarter of the 0.4 s watchdog over 1.5 s: about 15 (scheduling slack).
    assert 10 <= len(pings) <= 17, len(pings)
    assert any(m.startswith("STATUS=starting") for m in got[1:-1])  # no ECU on this bus
    assert got[-1].startswith("STOPPING=1")


def test_catching_up_after_a_stall_sends_no_burst(ecu: SimulatedEcu) -> None:
    bus = ScriptedBus()
    svc = Service(cfg_mod.load(), bus=bus)
    for k in range(100):
        _tick(svc, bus, ecu, k)
    bus.sent.clear()
    # A 20-period stall: the observer steps through every missed period, but only this
    # wake-up's frames go out (never faster than the configured cycle).
    for k in range(100, 120):
        for name in INPUTS:
            bus.rx.append(ecu.frame(name, k * 1e-3))
    svc.keeper.index = 120
    svc.tick(120 * MS, 20, 0.12)
    assert [m.arbitration_id for m in bus.sent] == [svc.mapping.estimate.frame_id]  # type: ignore[union-attr]
    assert all(m.dlc == svc.mapping.estimate.length for m in bus.sent)  # type: ignore[union-attr]
    bus.shutdown()


def test_kernel_filters_pass_our_output_ids_so_a_foreign_sender_is_seen() -> None:
    mapping = Service(cfg_mod.load(), bus=(bus := ScriptedBus())).mapping
    bus.shutdown()
    assert mapping.estimate is not None and mapping.status is not None
    inputs = {(f["can_id"], f["extended"]) for f in mapping.can_filters()}
    both = {(f["can_id"], f["extended"]) for f in mapping.can_filters(outputs=True)}
    outputs = {(mapping.estimate.frame_id, False), (mapping.status.frame_id, False)}
    assert inputs == set(mapping.rx) and both == inputs | outputs
