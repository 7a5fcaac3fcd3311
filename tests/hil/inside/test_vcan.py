"""Hardware-in-the-loop on a real SocketCAN link: sim-ecu and estimator-svc as processes,
candump as the independent listener.

Timing inside user-mode-linux is not real time (1 kHz wake-ups are late by
~1.4 ms at p99), so these tests check behaviour; their timing tolerances
are in the comments.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import can
import numpy as np

from estimator_svc.adapters.can.e2e import crc8_j1850
from estimator_svc.apps.playback import compare_with_log, periods_of, replay
from estimator_svc.runtime import config as cfg_mod

from .conftest import (
    CHANNEL,
    CYCLE_MS,
    PERIOD_MS,
    TIMEOUT_MS,
    Dump,
    Processes,
    read_dump,
    service_config,
    wait_for,
)

PERIOD_S = PERIOD_MS * 1e-3
TIMEOUT_S = TIMEOUT_MS * 1e-3
RATE_HZ = 1.0 / PERIOD_S
CYCLE_S = CYCLE_MS * 1e-3
SLACK_S = 2 * PERIOD_S + 5e-3
"""Wake-ups inside UML are late by up to ~1.6 ms at p99 (measured), more under load:
two periods plus 5 ms."""


def _start_service(procs: Processes, workdir: Path, **cfg: object):  # type: ignore[no-untyped-def]
    svc = procs.service(service_config(workdir, **cfg))
    wait_for(lambda: "running on" in svc.text() or svc.popen.poll() is not None, 60, "service")
    assert svc.popen.poll() is None, svc.text()
    return svc


def _finish(procs: Processes, svc, dump, ecu) -> tuple[Dump, dict, float]:  # type: ignore[no-untyped-def]
    ecu.popen.wait(120)
    assert ecu.popen.returncode == 0, ecu.text()
    time.sleep(0.2)
    stop_s = procs.stop(svc)
    assert svc.popen.returncode == 0, svc.text()
    time.sleep(0.1)
    procs.stop(dump)
    stats = json.loads((procs.workdir / "service-stats.json").read_text())
    return read_dump(dump.log), stats, stop_s


def _checksum_ok(m: can.Message) -> bool:
    return m.data[7] == crc8_j1850(bytes(m.data[:7]) + bytes((m.arbitration_id & 0xFF,)))


def test_estimates_at_rate_protected_converging_and_clean_shutdown(
    procs: Processes, workdir: Path
) -> None:
    dump = procs.candump()
    svc = _start_service(procs, workdir)
    ecu = procs.ecu(
        "--scenario", "paper", "--duration", "3.0", "--truth", str(workdir / "truth.mcap")
    )
    d, stats, stop_s = _finish(procs, svc, dump, ecu)
    # SIGTERM to exit, through interpreter shutdown, inside UML.
    assert stop_s < 1.0
    est = d.of("FrictionEstimate")
    wheel = d.of("WheelSpeedsFront")
    assert len(wheel) > 0.95 * 3.0 / CYCLE_S
    t_w0, t_w1 = wheel[0][0].timestamp, wheel[-1][0].timestamp
    in_run = [(m, v) for m, v in est if t_w0 <= m.timestamp <= t_w1]
    rate = len(in_run) / (t_w1 - t_w0)
    # One frame per wake-up (candump listens from before the start to after the stop; the
    # status frames have their own ID), and every period of the service's run either a wake-up
    # or a counted overrun. How many the guest misses follows the host's load: up to 25% of
    # the 10 ms periods on a loaded 2-core host (the rate here 56-100 Hz). The rate must
    # stay above a third of the configured one (a loop that runs at all in real time) and never
    # above it.
    loop = stats["loop"]
    assert abs(len(est) - loop["wakeups"]) <= 2, (len(est), loop)
    run_s = est[-1][0].timestamp - est[0][0].timestamp
    periods = loop["wakeups"] + loop["overruns"]
    assert (
        run_s / PERIOD_S - 2
        <= periods
        <= run_s / PERIOD_S + loop["lateness_max_us"] * 1e-6 / PERIOD_S + 2
    )
    assert RATE_HZ / 3 < rate < RATE_HZ * 1.05, rate
    assert stats["tx"]["sent"] >= len(est) - 1 and stats["tx"]["errors"] == 0
    counters = np.array([int(v["FrictionEstimate_Counter"]) for _, v in est])
    assert np.all(np.diff(counters) % 16 == 1)  # every frame, in order, none lost on vcan
    assert all(_checksum_ok(m) for m, _ in est)
    # Snow (xi = 4) after the observer settled: within 3% (offline the median is ~0.2%).
    snow = [
        v["FrictionXi"]
        for m, v in in_run
        if v["FrictionValid"] == 1 and 1.5 <= m.timestamp - t_w0 <= 2.9
    ]
    assert len(snow) > 0.5 * 1.4 * RATE_HZ
    assert abs(np.median(snow) - 4.0) / 4.0 < 0.03
    status = d.of("FrictionEstimatorStatus")
    assert len(status) >= 25 and all(_checksum_ok(m) for m, _ in status)
    assert status[-1][1]["EstimatorState"] == 4  # "stopping", sent on the way out
    # Deterministic replay: the run's own MCAP, played back, gives the same estimates bit for
    # bit (the same frames in the same periods through the same code).
    (log,) = list((workdir / "mcap").glob("*.mcap"))
    cfg = cfg_mod.load(workdir / "service.toml")
    records = replay(cfg, periods_of(log, cfg.loop.period_s))
    assert len(records) == stats["loop"]["wakeups"]
    assert compare_with_log(log, records) == 0
    # The log holds every frame the service received.
    assert sum(len(p.frames) for p in periods_of(log, cfg.loop.period_s)) == stats["rx"]["frames"]


def test_validity_clears_after_the_ecu_stops_and_returns_when_it_resumes(
    procs: Processes, workdir: Path
) -> None:
    dump = procs.candump()
    svc = _start_service(procs, workdir)
    # Two seconds after the pause for validity to return: with one second, a guest starved by
    # a second guest on the host's two cores once ended before it did.
    ecu = procs.ecu("--scenario", "paper", "--duration", "4.5", "--pause", "1.5:1.0")
    d, stats, _ = _finish(procs, svc, dump, ecu)
    wheel = np.array([m.timestamp for m, _ in d.of("WheelSpeedsFront")])
    gaps = np.diff(wheel)
    k = int(np.argmax(gaps))
    assert gaps[k] > 0.9
    t_last, t_resume = wheel[k], wheel[k + 1]
    est = d.of("FrictionEstimate")
    cleared = next(m.timestamp for m, v in est if m.timestamp > t_last and v["FrictionValid"] == 0)
    delay = cleared - t_last
    # Specified: within one period + the timeout, plus the wake-up slack.
    assert delay <= PERIOD_S + TIMEOUT_S + SLACK_S, delay
    held = [v for m, v in est if t_last + TIMEOUT_S + SLACK_S < m.timestamp < t_resume]
    assert held and all(v["FrictionValid"] == 0 for v in held)
    assert len({v["FrictionXi"] for v in held}) == 1  # held, not extrapolated
    back = next(m.timestamp for m, v in est if m.timestamp > t_resume and v["FrictionValid"] == 1)
    # The observer restarts after the long gap and re-converges: ~0.3 s on snow offline, and
    # within the 2 s left of the drive in a guest (UML time is not real time: a starved guest
    # steps fewer periods a wall-clock second).
    assert back - t_resume < 1.8, back - t_resume
    assert stats["rx"]["timeouts"] >= 3 and stats["restarts"] == 1


def test_bad_frames_are_counted_and_ignored(procs: Processes, workdir: Path) -> None:
    dump = procs.candump()
    # Without kernel filters, unknown IDs reach the service and are counted there.
    svc = _start_service(procs, workdir, kernel_filters=False)
    ecu = procs.ecu(
        "--scenario",
        "paper",
        "--duration",
        "3.0",
        "--corrupt",
        f"vehicle-speed:invalid:1.2:{5 * CYCLE_S}",
        "--corrupt",
        f"wheel-speed:out-of-range:1.3:{5 * CYCLE_S}",
    )
    bus = can.Bus(
        interface="socketcan", channel=CHANNEL, receive_own_messages=False, ignore_config=True
    )
    try:
        wait_for(lambda: bus.recv(0.1) is not None, 30, "ECU frames")
        time.sleep(0.8)
        sample = None
        while sample is None:
            m = bus.recv(1.0)
            if m is not None and m.arbitration_id == 0x101:
                sample = m
        bus.send(sample)  # the same counter again, at once
        for _ in range(5):
            bus.send(can.Message(arbitration_id=0x101, is_extended_id=False, data=sample.data[:7]))
            bad = bytearray(sample.data)
            bad[7] ^= 0xFF
            bus.send(can.Message(arbitration_id=0x101, is_extended_id=False, data=bad))
            bus.send(can.Message(arbitration_id=0x555, is_extended_id=False, data=bytes(8)))
            bus.send(can.Message(arbitration_id=0x2, is_error_frame=True, data=bytes(8)))
            time.sleep(0.01)
    finally:
        bus.shutdown()
    d, stats, _ = _finish(procs, svc, dump, ecu)
    rx = stats["rx"]
    assert rx["bad_length"] >= 5 and rx["bad_checksum"] >= 5
    assert rx["repeated_counter"] + rx["stale_counter"] >= 1
    assert rx["unknown_ids"] >= 5
    assert rx["invalid_values"] >= 3 and rx["out_of_range"] >= 3
    assert rx["error_frames"] >= 5
    est = d.of("FrictionEstimate")
    # The last half second of the ECU's frames, ending a little before its last one (the
    # inputs time out after it): still estimating, and valid. A window this wide rides out a
    # stall of the guest on a loaded host. Offline (`estimator-svc simulate --rate-hz 100`),
    # 77% of the snow plateau is valid, the rest mostly while it settles. In UML, with the
    # inputs every 20 ms and some periods caught up, most of this window must be: a guest
    # sharing the host's two cores with another guest gave 76% (alone, 80% and more), so the
    # bound is 60%, which a service that stopped estimating (0%) or flickered would miss.
    t_ecu = d.of("WheelSpeedsFront")[-1][0].timestamp
    late = [v["FrictionValid"] for m, v in est if t_ecu - 0.6 < m.timestamp < t_ecu - 0.1]
    assert late and np.mean(late) >= 0.6, late
    status = d.of("FrictionEstimatorStatus")
    assert status[-1][1]["BadFrames"] >= 20
