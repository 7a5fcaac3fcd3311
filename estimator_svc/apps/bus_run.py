"""The simulated ECU and the service together on python-can's in-process virtual bus.

Used by ``estimator-svc demo`` and the benchmarks: no kernel CAN, no root.
The ECU sends from a thread, the service runs its loop in another, and a
listener on the same bus can see every frame. A listener decodes the estimate
frames as any other node would; they are put on the truth's time grid (the
ECU's wall-clock start ties the frames' timestamps to scenario time) and
scored with the same metrics as ``simulate``.
"""

from __future__ import annotations

import itertools
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from estimator_svc.analysis import metrics as met
from estimator_svc.analysis.truth import latest_at, plateaus
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import GIL_SWITCH_INTERVAL_S, Service, TickRecord
from sim_ecu.ecu import EcuConfig, SimulatedEcu, cached_truth
from sim_ecu.scenarios import Scenario, SensorSpec, Truth

_channels = itertools.count()

SERVICE_LEAD_S = 0.05
"""The service starts this long before the ECU, so the first frames find it running [s]."""


@dataclass
class BusRun:
    """Records of one run on the virtual bus."""

    records: list[TickRecord]
    frames: list[tuple[float, dict[str, float]]]
    """Estimate frames seen by the listener: (timestamp [s, wall clock], decoded fields)."""
    fields: dict[str, str]
    """Output field -> signal name of the estimate message."""
    ecu: SimulatedEcu
    summary: dict[str, Any]
    estimate_frames: int
    duration_s: float

    def on_truth_grid(self) -> dict[str, np.ndarray]:
        """The decoded estimate frames at the truth's sample times (the last frame at or before
        each)."""
        truth = self.ecu.truth
        n = int(round(self.duration_s * 1000.0)) + 1
        t = truth.t_s[:n]
        out: dict[str, np.ndarray] = {"t_s": t}
        if not self.frames:
            for name in ("xi", "xi_lo", "xi_hi", "mu"):
                out[name] = np.full(n, np.nan)
            for name in ("valid", "observable"):
                out[name] = np.zeros(n, dtype=bool)
            return out
        t_f = np.array([ts for ts, _ in self.frames]) - self.ecu.t0_wall_ns * 1e-9
        k, before = latest_at(t_f, t)

        def column(field: str, default: float = np.nan) -> np.ndarray:
            sig = self.fields.get(field)
            vals = np.array([d.get(sig, default) if sig else default for _, d in self.frames])
            return vals.astype(float)[k]

        xi = column("xi")
        band = column("xi_band", 0.0)
        cols = {"xi": xi, "xi_lo": xi - band, "xi_hi": xi + band, "mu": column("mu")}
        for name, col in cols.items():
            col[before] = np.nan
            out[name] = col
        for name in ("valid", "observable"):
            col = column(name, 0.0) > 0.5
            col[before] = False
            out[name] = col
        return out

    def segments(self) -> list[tuple[float, float, str]]:
        """The scenario's road segments within the run (a repeated scenario counts once)."""
        end = min(self.duration_s, self.ecu.cfg.scenario.duration_s)
        return plateaus(self.ecu.cfg.scenario, end)

    def metrics(self) -> met.RunMetrics:
        """Accuracy against the ECU's truth, as ``simulate`` scores it."""
        g = self.on_truth_grid()
        truth = self.ecu.truth
        n = g["t_s"].shape[0]
        xi_hat = np.where(np.isfinite(g["xi"]), g["xi"], 0.0)
        return met.run_metrics(
            g["t_s"],
            truth.xi[:n],
            xi_hat,
            g["xi_lo"],
            g["xi_hi"],
            g["observable"],
            g["valid"],
            self.segments(),
            0,
        )


def run_on_virtual_bus(
    scenario: Scenario,
    sensors: SensorSpec,
    seconds: float | None = None,
    overrides: dict[str, Any] | None = None,
    truth: Truth | None = None,
    on_tick: Callable[[TickRecord], None] | None = None,
    service_ready: Callable[[Service], None] | None = None,
    stop: threading.Event | None = None,
    cycle_s: dict[str, float] | None = None,
) -> BusRun:
    """Run the ECU and the service on a private virtual channel.

    Parameters
    ----------
    scenario, sensors : the ECU's scenario and sensor noise.
    seconds : run length [s] (the scenario's by default).
    overrides : configuration tables merged over the defaults (the bus is set here).
    on_tick : called by the service every period (from its thread).
    service_ready : called with the service before its loop starts.
    stop : set to end the run early.
    cycle_s : the ECU's cycle-time overrides by message name [s].
    """
    channel = f"friction-demo-{next(_channels)}"
    tables = cfg_mod.merge(overrides or {}, {"bus": {"interface": "virtual", "channel": channel}})
    cfg = cfg_mod.load(overrides=tables)
    truth = truth if truth is not None else cached_truth(scenario)
    ecu = SimulatedEcu(
        EcuConfig(scenario, sensors, duration_s=seconds, cycle_s=dict(cycle_s or {})), truth
    )
    duration = ecu.duration_s
    mk = {"interface": "virtual", "channel": channel, "ignore_config": True}
    svc_bus = can.Bus(receive_own_messages=False, **mk)
    ecu_bus = can.Bus(receive_own_messages=False, **mk)
    svc = Service(cfg, bus=svc_bus)
    est_id = svc.mapping.estimate.frame_id if svc.mapping.estimate else -1
    records: list[TickRecord] = []

    def record(rec: TickRecord) -> None:
        records.append(rec)
        if on_tick is not None:
            on_tick(rec)

    svc.on_tick = record
    if service_ready is not None:
        service_ready(svc)
    stop = stop or threading.Event()
    # The estimate frames as the service sends them, decoded after the run: a listening bus
    # would cost a copy of every ECU frame (python-can's virtual bus copies each message
    # for each receiver), and its thread the interpreter's time.
    sent: list[tuple[float, bytes]] = []
    send = svc_bus.send

    def send_and_keep(msg: can.Message, timeout: float | None = None) -> None:
        send(msg, timeout)
        if msg.arbitration_id == est_id:
            sent.append((time.time(), bytes(msg.data)))

    svc_bus.send = send_and_keep  # type: ignore[method-assign]

    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    svc_thread = threading.Thread(target=svc.run, name="service", daemon=True)
    try:
        svc_thread.start()
        time.sleep(SERVICE_LEAD_S)
        ecu.run(ecu_bus, stop)
        if stop.is_set():  # ended early: the run is as long as the ECU sent
            duration = min(duration, (time.monotonic_ns() - ecu.t0_mono_ns) * 1e-9)
        time.sleep(2 * cfg.loop.period_s)
    finally:
        svc.stop()
        svc_thread.join(timeout=5.0)
        stop.set()
        for b in (svc_bus, ecu_bus):
            b.shutdown()
        sys.setswitchinterval(old_switch)
    est_db = svc.mapping.estimate.db if svc.mapping.estimate else None
    frames: list[tuple[float, dict[str, float]]] = []
    for stamp, data in sent if est_db is not None else ():
        decoded = est_db.decode(data, decode_choices=False)
        frames.append((stamp, {k: float(v) for k, v in decoded.items()}))
    fields = dict(svc.mapping.estimate.fields) if svc.mapping.estimate else {}
    return BusRun(records, frames, fields, ecu, svc.summary(), len(frames), duration)


def run_on_scheduled_bus(
    scenario: Scenario,
    sensors: SensorSpec,
    overrides: dict[str, Any] | None = None,
    truth: Truth | None = None,
) -> BusRun:
    """The service alone on the ECU's frames released on time (`ScheduledBus`, no threads).

    The same frames as `run_on_virtual_bus`, without the interpreter shared with an ECU
    thread: what the service computes when every frame arrives in its period.
    """
    from sim_ecu.scheduled_bus import ScheduledBus, frame_table

    cfg = cfg_mod.load(overrides=overrides or {})
    truth = truth if truth is not None else cached_truth(scenario)
    svc = Service(cfg)
    ecu = SimulatedEcu(EcuConfig(scenario, sensors), truth)
    bus = ScheduledBus(frame_table(ecu, svc.mapping.can_filters()), keep_sent=True)
    svc.bus = bus
    bus.start()
    ecu.t0_wall_ns = int(round(bus.t0_wall * 1e9))
    summary = svc.run(ecu.duration_s)
    est = svc.mapping.estimate
    frames = []
    if est is not None:
        for msg in bus.sent_frames:
            if msg.arbitration_id == est.frame_id:
                decoded = est.db.decode(msg.data, decode_choices=False)
                frames.append((msg.timestamp, {k: float(v) for k, v in decoded.items()}))
    fields = dict(est.fields) if est else {}
    bus.shutdown()
    return BusRun([], frames, fields, ecu, summary, len(frames), ecu.duration_s)
