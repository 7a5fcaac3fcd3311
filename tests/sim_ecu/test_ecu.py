"""The simulated ECU: frame schedule, values, faults and the recorded truth."""

from __future__ import annotations

import json
import time
from pathlib import Path

import can
import numpy as np
import pytest
from mcap.reader import make_reader

from sim_ecu.ecu import EcuConfig, Faults, SimulatedEcu, Window
from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario
from sim_ecu.truth_log import TRUTH_TOPIC, write_truth

from ..conftest import truth_of


class CaptureBus(can.BusABC):
    def __init__(self) -> None:
        self.sent: list[tuple[float, can.Message]] = []
        super().__init__(channel="capture")

    def _recv_internal(self, timeout: float | None) -> tuple[None, bool]:
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((time.monotonic(), msg))


def _ecu(**kw: object) -> SimulatedEcu:
    sc = get_scenario("paper")
    cfg = EcuConfig(sc, kw.pop("sensors", default_sensors()), **kw)  # type: ignore[arg-type]
    return SimulatedEcu(cfg, truth_of("paper", 1000.0))


def test_schedule_follows_the_dbc_cycle_times_and_overrides() -> None:
    ecu = _ecu(duration_s=1.0, cycle_s={"BrakePressure": 0.02})
    counts: dict[str, int] = {}
    for _, _, name in ecu.schedule():
        counts[name] = counts.get(name, 0) + 1
    assert counts["VehicleSpeed"] == 1001 and counts["WheelSpeedsFront"] == 1001
    assert counts["WheelSpeedsRear"] == 101 and counts["BrakePressure"] == 51


def test_frames_carry_the_sensor_samples_at_the_dbc_resolution() -> None:
    ecu = _ecu(sensors=default_sensors(NoiseModel.REALISTIC, seed=3))
    db = ecu.messages["WheelSpeedsFront"].db
    for t in (0.0, 1.234, 5.0):
        k = int(round(t * 1000))
        d = db.decode(ecu.frame("WheelSpeedsFront", t).data)
        assert d["WheelSpeed_FL"] == pytest.approx(ecu.meas.wr_radps[k], abs=0.0025 + 1e-9)
        v = ecu.meas.v_mps[k]
        assert d["WheelSpeed_FR"] == pytest.approx(v / ecu.radius_m, abs=0.0025 + 1e-9)
    p = ecu.messages["BrakePressure"].db.decode(ecu.frame("BrakePressure", 2.0).data)
    assert p["BrakePressure_FL"] == pytest.approx(ecu.meas.tb_nm[2000] / 25.0, abs=0.025 + 1e-9)
    assert p["BrakePressure_RR"] == 0.0


def test_stuck_sensor_holds_its_value() -> None:
    ecu = _ecu(faults=Faults(stuck=(("wheel-speed", Window(0.5, 0.2)),)))
    held = ecu.sensor("wheel-speed", 0.5)
    assert ecu.sensor("wheel-speed", 0.6) == held and ecu.sensor("wheel-speed", 0.69) == held
    assert ecu.sensor("wheel-speed", 0.71) != held
    assert ecu.sensor("vehicle-speed", 0.6) != ecu.sensor("vehicle-speed", 0.5)


def test_pause_and_drops_in_real_time() -> None:
    ecu = _ecu(
        duration_s=0.4,
        faults=Faults(pauses=(Window(0.1, 0.1),), drop_probability=0.25, seed=11),
    )
    bus = CaptureBus()
    stats = ecu.run(bus)
    t0 = ecu.t0_mono_ns * 1e-9
    times = np.array([t - t0 for t, _ in bus.sent])
    due = np.array([m.timestamp - ecu.t0_wall_ns * 1e-9 for _, m in bus.sent])
    # Frames due in the pause are skipped, not delayed: none is sent, however late the ECU
    # runs (a slow host sends the frames due before the pause inside it, late).
    assert not np.any((due >= 0.1) & (due < 0.2))
    assert np.all(times >= due - 1e-6)  # never early
    total = sum(1 for _ in ecu.schedule())
    assert stats.paused > 0 and sum(stats.sent.values()) + stats.dropped + stats.paused == total
    # Drops are Bernoulli(0.25) over the frames outside the pause: within 5 sigma.
    n = total - stats.paused
    assert abs(stats.dropped - 0.25 * n) < 5 * np.sqrt(n * 0.25 * 0.75)
    # Counters advance over dropped frames: the receiver sees the gaps.
    wheel = [m for _, m in bus.sent if m.arbitration_id == 0x101]
    counters = np.array([m.data[6] & 0x0F for m in wheel])
    assert np.any(np.diff(counters) % 16 > 1)


def test_truth_is_written_as_csv_and_mcap(tmp_path: Path) -> None:
    ecu = _ecu(duration_s=0.5)
    ecu.t0_wall_ns = 1_700_000_000_000_000_000
    write_truth(tmp_path / "t.csv", ecu)
    rows = np.loadtxt(tmp_path / "t.csv", delimiter=",", skiprows=1)
    assert rows.shape == (501, 13)
    np.testing.assert_allclose(rows[:, 9], 4.0)  # xi on snow
    write_truth(tmp_path / "t.mcap", ecu)
    with (tmp_path / "t.mcap").open("rb") as f:
        reader = make_reader(f)
        msgs = list(reader.iter_messages(topics=[TRUTH_TOPIC]))
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert len(msgs) == 501 and meta["sim_ecu"]["scenario"] == "paper"
    first = json.loads(msgs[0][2].data)
    assert first["xi"] == 4.0 and msgs[0][2].log_time == ecu.t0_wall_ns


def test_corrupt_sensors_send_invalid_or_out_of_range_values() -> None:
    from estimator_svc.adapters.can.mapping import resolve
    from estimator_svc.adapters.can.rx import InputParser
    from estimator_svc.runtime import config as cfg_mod

    ecu = _ecu(
        faults=Faults(
            corrupt=(
                ("vehicle-speed", "invalid", Window(1.0, 0.01)),
                ("wheel-speed", "out-of-range", Window(1.0, 0.01)),
            )
        )
    )
    p = InputParser(resolve(cfg_mod.load().can_spec()))
    for k, t in enumerate((0.999, 1.0, 1.005, 1.011)):
        for name in ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront"):
            assert p.feed(ecu.frame(name, t), k)  # well-formed frames: counters, checksums
        p.update(k)
        corrupt = 1.0 <= t < 1.01
        assert p.valid("vehicle_speed") is not corrupt and p.valid("wheel_speed") is not corrupt
        assert p.valid("brake")
    assert p.stats.invalid_values == 2 and p.stats.out_of_range == 2
