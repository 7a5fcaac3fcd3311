"""The service's period, driven by hand: a scripted bus and an explicit clock."""

from __future__ import annotations

import collections
import math

import can
import numpy as np
import pytest

from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import Service, ServiceState
from sim_ecu.ecu import EcuConfig, SimulatedEcu
from sim_ecu.scenarios import default_sensors, get_scenario

from .conftest import truth_of

MS = 1_000_000


class ScriptedBus(can.BusABC):
    """A bus whose received frames are queued by the test and whose sent frames are kept."""

    def __init__(self) -> None:
        self.rx: collections.deque[can.Message] = collections.deque()
        self.sent: list[can.Message] = []
        self.fail_sends = False
        super().__init__(channel="scripted")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.rx.popleft() if self.rx else None), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail_sends:
            raise can.CanOperationError("Transmit buffer full", 105)
        self.sent.append(msg)

    def shutdown(self) -> None:
        super().shutdown()


@pytest.fixture(scope="module")
def ecu() -> SimulatedEcu:
    sc = get_scenario("paper")
    return SimulatedEcu(EcuConfig(sc, default_sensors()), truth_of("paper", 1000.0))


def _service(**loop: object) -> tuple[Service, ScriptedBus]:
    cfg = cfg_mod.load(overrides={"bus": {"interface": "virtual"}, "loop": loop} if loop else {})
    bus = ScriptedBus()
    svc = Service(cfg, bus=bus)
    svc.on_tick = lambda rec: None  # records are built only for a listener
    return svc, bus


def _last_estimate(svc: Service, bus: ScriptedBus) -> dict[str, float]:
    """The decoded fields of the last estimate frame sent."""
    assert svc.mapping.estimate is not None
    est_id = svc.mapping.estimate.frame_id
    msg = next(m for m in reversed(bus.sent) if m.arbitration_id == est_id)
    return {
        k: float(v)
        for k, v in svc.mapping.estimate.db.decode(msg.data, decode_choices=False).items()
    }


def _drive(svc: Service, bus: ScriptedBus, ecu: SimulatedEcu, k0: int, k1: int) -> None:
    """Periods k0..k1-1, with the ECU's three 1 ms frames queued before each."""
    for k in range(k0, k1):
        t = k * 1e-3
        for name in ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront"):
            bus.rx.append(ecu.frame(name, t))
        svc.keeper.index = k
        svc.tick(k * MS, 1, t)


def test_one_estimate_frame_per_period_with_valid_protection(ecu: SimulatedEcu) -> None:
    svc, bus = _service()
    _drive(svc, bus, ecu, 0, 200)
    est_id = svc.mapping.estimate.frame_id  # type: ignore[union-attr]
    frames = [m for m in bus.sent if m.arbitration_id == est_id]
    assert len(frames) == 200
    # Every frame is 8 bytes with the next 4-bit counter and a matching CRC.
    prot = svc.mapping.estimate.protection  # type: ignore[union-attr]
    assert prot.checksum_fn is not None
    for k, msg in enumerate(frames):
        assert msg.dlc == 8 and msg.data[6] & 0x0F == k % 16
        assert msg.data[7] == prot.checksum_fn(msg.data, est_id, 7)
    status = [m for m in bus.sent if m.arbitration_id == svc.mapping.status.frame_id]  # type: ignore[union-attr]
    assert len(status) == 2  # every 100 ms: at periods 0 and 100


def test_validity_follows_the_inputs_and_the_estimate_is_held(ecu: SimulatedEcu) -> None:
    svc, bus = _service()
    _drive(svc, bus, ecu, 0, 1500)
    last = _last_estimate(svc, bus)
    assert last["FrictionValid"] == 1 and abs(last["FrictionXi"] - 4.0) < 0.04
    # The ECU stops at 1.5 s: frames stop, the periods go on.
    timeout_periods = 10
    for k in range(1500, 1540):
        svc.keeper.index = k
        rec = svc.tick(k * MS, 1, k * 1e-3)
        d = _last_estimate(svc, bus)
        age = k - 1499  # periods since the last frame
        if age <= timeout_periods:
            assert d["FrictionValid"] == 1, k
        else:
            # Cleared at the first period past the timeout, and the value is held.
            assert d["FrictionValid"] == 0 and d["FrictionObservable"] == 0, k
            assert (
                d["FrictionXi"] == last["FrictionXi"]
                or abs(d["FrictionXi"] - last["FrictionXi"]) < 0.01
            )
            assert rec.state is ServiceState.INPUTS_INVALID
    held = _last_estimate(svc, bus)["FrictionXi"]
    # Resumed 40 ms later (within max_catch_up): the observer continues and is valid again.
    _drive(svc, bus, ecu, 1540, 1700)
    d = _last_estimate(svc, bus)
    assert d["FrictionValid"] == 1 and abs(d["FrictionXi"] - 4.0) < 0.04
    assert svc.pipeline.restarts == 0 and math.isfinite(held)
    assert svc.parser.stats.timeouts == 3


def test_a_long_outage_restarts_the_observer(ecu: SimulatedEcu) -> None:
    svc, bus = _service()
    _drive(svc, bus, ecu, 0, 600)
    for k in range(600, 700):
        svc.keeper.index = k
        svc.tick(k * MS, 1, k * 1e-3)
    _drive(svc, bus, ecu, 700, 1400)
    assert svc.pipeline.restarts == 1
    d = _last_estimate(svc, bus)
    assert abs(d["FrictionXi"] - 4.0) < 0.04


def test_an_overrun_steps_the_observer_through_every_missed_period(ecu: SimulatedEcu) -> None:
    a, bus_a = _service()
    b, bus_b = _service()
    _drive(a, bus_a, ecu, 0, 400)
    _drive(b, bus_b, ecu, 0, 400)
    # a: 5 periods in one wake-up; b: five separate wake-ups with held inputs.
    a.keeper.index = 404
    a.tick(404 * MS, 5, 0.404)
    for k in range(400, 405):
        b.keeper.index = k
        b.tick(k * MS, 1, k * 1e-3)
    assert a.pipeline.state is not None and b.pipeline.state is not None
    np.testing.assert_allclose(a.pipeline.state.x, b.pipeline.state.x, rtol=1e-12)


def test_listen_only_sends_nothing_and_send_errors_are_counted(ecu: SimulatedEcu) -> None:
    cfg = cfg_mod.load(overrides={"bus": {"listen_only": True}})
    bus = ScriptedBus()
    svc = Service(cfg, bus=bus)
    _drive(svc, bus, ecu, 0, 50)
    assert bus.sent == [] and svc.link.sent == 0
    svc2, bus2 = _service()
    bus2.fail_sends = True
    _drive(svc2, bus2, ecu, 0, 50)
    # 50 estimates + 1 status frame fail to send; the first period only starts the observer.
    assert svc2.link.tx_errors == 51 and svc2.pipeline.estimates == 49


def test_status_reports_degraded_after_a_rejected_frame_and_the_loop_lag(
    ecu: SimulatedEcu,
) -> None:
    svc, bus = _service()
    _drive(svc, bus, ecu, 0, 150)
    assert svc.state is ServiceState.RUNNING
    bad = ecu.frame("WheelSpeedsFront", 0.15)
    bus.rx.append(
        can.Message(arbitration_id=bad.arbitration_id, is_extended_id=False, data=bad.data[:5])
    )
    _drive(svc, bus, ecu, 150, 151)
    assert svc.state is ServiceState.DEGRADED
    svc._lag_ns = 2_300_000  # as the loop records a wake-up 2.3 ms late
    fields = svc.status_fields()
    assert fields["state"] == ServiceState.DEGRADED and fields["loop_lag_max"] == 2.3
    assert fields["bad_frames"] == 1
    _drive(svc, bus, ecu, 151, 152)  # a new status window: healthy again
    assert svc.state is ServiceState.RUNNING and svc.status_fields()["loop_lag_max"] == 0.0


def test_state_changes_are_logged_at_most_once_a_second(
    ecu: SimulatedEcu, caplog: pytest.LogCaptureFixture
) -> None:
    svc, bus = _service()
    with caplog.at_level("INFO", logger="estimator_svc"):
        _drive(svc, bus, ecu, 0, 100)
        for k in range(100, 300):  # inputs stop: invalid after the 10 ms timeout
            svc.keeper.index = k
            svc.tick(k * MS, 1, k * 1e-3)
        _drive(svc, bus, ecu, 300, 2500)
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "state running"
    # The outage begins 0.11 s after the first line: held back until 1 s has passed, by
    # which time the inputs are back, so one line reports the current state and the count.
    assert len(lines) == 2 and lines[1].startswith("state running (")
    assert all(r.levelname in ("INFO", "WARNING") for r in caplog.records)
