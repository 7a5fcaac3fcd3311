"""The estimator service: a fixed-period loop of source, pipeline and sinks.

One thread does everything, in this order at every deadline:

1. the source: drain the frames the bus has queued (non-blocking, `BusLink`) into the
   `InputParser`, time out stale messages, and read the period's `Inputs`;
2. the pipeline: step the estimator once per elapsed period (`Pipeline.step`);
3. the sinks: the estimate frame (every ``publish_divisor`` periods) and the status frame
   (at its cycle time) on CAN, the estimate and the health on Zenoh, the period's records
   in the MCAP log, and systemd's watchdog and status line.

A single thread keeps the service deterministic and free of lock and GIL hand-offs; a
frame waits at most one period before it is used. The MCAP log and Zenoh run in an
output worker process (or in threads) that the loop hands one write a period.
"""

from __future__ import annotations

import enum
import gc
import json
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any, NamedTuple

import can
import numpy as np

from estimator_svc.adapters import mcap_log as mlog
from estimator_svc.adapters.can.link import BusLink
from estimator_svc.adapters.can.mapping import Mapping, TxMessage, resolve
from estimator_svc.adapters.can.rx import InputParser
from estimator_svc.adapters.can.tx import FrameEncoder
from estimator_svc.adapters.output_worker import OutputWorker, WorkerLog, WorkerZenoh
from estimator_svc.adapters.sdnotify import Notifier, WatchdogPinger, watchdog_period_s
from estimator_svc.adapters.zenoh_out import ZenohOutput, redact_secrets
from estimator_svc.core import _jit
from estimator_svc.core import estimator as est_mod
from estimator_svc.core.design import declared_noise
from estimator_svc.core.ground_speed import GroundSpeed
from estimator_svc.core.model import ModelKind
from estimator_svc.core.recovery import SurfaceClass
from estimator_svc.core.vehicle import CORNERS

from .car_pipeline import CarInputs, CarPipeline
from .config import ServiceConfig
from .inputs import VEHICLE_SPEED, WHEEL_SPEED, CarInputReader, InputReader
from .pipeline import PeriodPipeline, PeriodResult, Pipeline, Published, VehicleEstimate
from .ratekeeper import Ratekeeper, Tick, set_realtime, set_timer_slack_ns

log = logging.getLogger("estimator_svc")

MAX_FRAMES_PER_PERIOD = 2000
"""Frames drained per period at most, so a flood cannot starve the loop."""

LATENCY_WINDOW = 1 << 16
GIL_SWITCH_INTERVAL_S = 1e-4
"""Interpreter switch interval while other threads run beside the loop [s]. Python hands the
interpreter over every 5 ms by default: a thread holding it would keep the loop from waking
for up to that long."""
LOG_INTERVAL_NS = 1_000_000_000
"""State changes are logged at most once a second, as is each kind of warning."""
STATUS_TEXT_NS = 1_000_000_000
"""How often systemd's STATUS= line is refreshed."""


class ServiceState(enum.IntEnum):
    """The service's state as published in the status frame (values are the DBC codes)."""

    STARTING = 0
    RUNNING = 1
    DEGRADED = 2
    INPUTS_INVALID = 3
    STOPPING = 4
    FAULT = 5


class TickRecord(NamedTuple):
    """What one period did, for live views and recorders."""

    t_s: float
    """Time since the loop started [s] (period index times period)."""
    inputs_valid: bool
    v_mps: float
    wr_radps: float
    tb_nm: float
    xi: float
    xi_lo: float
    xi_hi: float
    mu: float
    valid: bool
    observable: bool
    surface: SurfaceClass
    state: ServiceState
    periods: int
    corner: str = "FL"
    v_sigma_mps: float = math.nan
    """Standard deviation of the ground speed v_mps is (NaN: a measured speed)."""

    @classmethod
    def of(cls, t_s: float, periods: int, state: ServiceState, result: PeriodResult) -> TickRecord:
        """The record of the first (or only) corner."""
        return cls.rows(t_s, periods, state, result, ("FL",))[0]

    @classmethod
    def rows(
        cls,
        t_s: float,
        periods: int,
        state: ServiceState,
        result: PeriodResult,
        corners: tuple[str, ...],
    ) -> list[TickRecord]:
        """One record per corner; for a car, the speed is the ground speed it used."""
        inp = result.inputs
        out = []
        for i, (corner, pub) in enumerate(zip(corners, result.estimates, strict=False)):
            if isinstance(inp, CarInputs):
                ref = result.reference
                v = ref.speed_mps if ref is not None else inp.speed_mps
                sigma = ref.sigma_mps if ref is not None else math.nan
                wheel, torque = float(inp.wheel_radps[i]), float(inp.brake_nm[i])
            else:
                v, sigma, wheel, torque = inp.v_mps, math.nan, inp.wheel_radps, inp.brake_nm
            out.append(
                cls(
                    t_s,
                    inp.valid,
                    v,
                    wheel,
                    torque,
                    pub.xi,
                    pub.xi_lo,
                    pub.xi_hi,
                    pub.mu,
                    pub.valid,
                    pub.observable,
                    pub.surface,
                    state,
                    periods,
                    corner,
                    sigma,
                )
            )
        return out


def open_bus(cfg: ServiceConfig, mapping: Mapping) -> can.BusABC:
    """Open the bus with every python-can argument explicit (no can.conf, no CAN_* variables)."""
    kwargs: dict[str, Any] = {
        "interface": cfg.bus.interface,
        "channel": cfg.bus.channel,
        "receive_own_messages": False,
        "fd": cfg.bus.fd,
        # The output IDs too: a frame with one of them comes from another node (our own
        # frames are not looped back), which the link must notice to stop sending it.
        "can_filters": mapping.can_filters(outputs=True) if cfg.bus.kernel_filters else None,
        "ignore_config": True,
    }
    if cfg.bus.bitrate > 0:
        kwargs["bitrate"] = cfg.bus.bitrate
    return can.Bus(**kwargs)


def frame_values(msg: can.Message) -> tuple[Any, ...]:
    """A frame as the MCAP log's CAN channels take it."""
    return (
        int(msg.timestamp * 1e9),
        msg.arbitration_id,
        bool(msg.is_extended_id),
        bool(msg.is_fd),
        bool(msg.is_error_frame),
        bytes(msg.data),
    )


def run_metadata(cfg: ServiceConfig) -> dict[str, dict[str, str]]:
    """MCAP metadata of a run: configuration, DBC hashes, software version."""
    import importlib.metadata
    import platform

    try:
        version = importlib.metadata.version("friction-estimator")
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    return {
        # Passwords and inline keys stay out of the log (it is read by more people than the
        # configuration file).
        "config": {
            "source": cfg.source,
            "toml_tables": json.dumps(redact_secrets(cfg.raw), default=str),
        },
        "dbc": {str(p): mlog.file_sha256(p) for p in cfg.dbc_files},
        "software": {"friction-estimator": version, "python": platform.python_version()},
    }


REFERENCE_JITTER_MPS = 0.005
"""White noise of the ground-speed estimate a car's corners read their slip against [m/s]:
its error is slow (its standard deviation comes with each period), so the corner model
follows it closely."""


def build_estimator(cfg: ServiceConfig) -> est_mod.Estimator:
    """The estimator a configuration asks for, at its loop rate and declared noise: the
    quarter car's for one corner, the corner model's (the speed following the car's
    acceleration) for a car."""
    if not cfg.estimator.corners:
        noise = declared_noise(cfg.estimator.speed_sigma_mps, cfg.estimator.wheel_sigma_radps)
        ecfg = est_mod.default_config(cfg.estimator.kind, 1.0 / cfg.loop.period_s, noise)
    else:
        noise = replace(
            declared_noise(REFERENCE_JITTER_MPS, cfg.estimator.wheel_sigma_radps),
            accel_sigma_mps2=cfg.reference.ground_speed.accel_sigma_mps2,
        )
        ecfg = est_mod.default_config(
            cfg.estimator.kind, 1.0 / cfg.loop.period_s, noise, ModelKind.CORNER
        )
    recovery = replace(
        ecfg.recovery,
        valid_relative_std=cfg.estimator.valid_relative_std,
        stribeck_range_mps=cfg.estimator.stribeck_range_mps,
    )
    ecfg = replace(ecfg, recovery=recovery)
    if cfg.estimator.xi_filter == "joint":
        ecfg = est_mod.with_joint(ecfg)
        if not _jit.COMPILED:
            log.warning(
                "the joint filter runs as plain Python (Numba is missing, or the process may"
                " not run code it compiles): 8 times its compiled cost a period at 1 kHz,"
                " 70 times at 100 Hz"
            )
    return est_mod.build_estimator(ecfg, cfg.vehicle)


def build_pipeline(
    cfg: ServiceConfig, mapping: Mapping, estimator: est_mod.Estimator | None = None
) -> PeriodPipeline:
    """The pipeline of a configuration: one corner's, or a car's."""
    est = estimator if estimator is not None else build_estimator(cfg)
    if not cfg.estimator.corners:
        return Pipeline(est, cfg.loop.max_catch_up)
    speed = mapping.inputs.get(VEHICLE_SPEED)
    return CarPipeline(
        est,
        cfg.car.params,
        cfg.estimator.corners,
        cfg.reference.ground_speed,
        cfg.reference.vehicle_speed == "independent",
        cfg.loop.max_catch_up,
        speed_quantum_mps=abs(speed.signal.scale * speed.factor) if speed is not None else 0.0,
    )


DERIVED_SPEED_NOTICE = (
    "inputs.vehicle_speed is declared independent ([reference] vehicle_speed = "
    '"independent") but follows the wheels the way an ABS reference does: it equals a wheel '
    "or a mean of wheels while every wheel slips. Its slip against the wheels is then zero "
    'by construction; set [reference] vehicle_speed = "wheel-derived" (the service estimates '
    "the ground speed itself) or map a GNSS or optical ground speed."
)


def derived_speed(pipeline: PeriodPipeline) -> bool:
    """Whether the pipeline found its speed declared independent to be wheel-derived."""
    return isinstance(pipeline, CarPipeline) and pipeline.speed_looks_wheel_derived


def build_reader(cfg: ServiceConfig, parser: InputParser) -> InputReader | CarInputReader:
    """What reads a period's inputs for the configuration's pipeline."""
    return CarInputReader(parser, cfg) if cfg.estimator.corners else InputReader(parser)


def service_state(started: bool, inputs_valid: bool, degraded: bool) -> ServiceState:
    """The state a period leaves the service in."""
    if not started:
        return ServiceState.STARTING
    if not inputs_valid:
        return ServiceState.INPUTS_INVALID
    return ServiceState.DEGRADED if degraded else ServiceState.RUNNING


def estimate_fields(pub: Published, corner: int) -> dict[str, float]:
    """The estimate frame's fields (field names of ``outputs.estimate``)."""
    return {
        "xi": pub.xi,
        "mu": pub.mu,
        "confidence": pub.confidence,
        "observable": int(pub.observable),
        "valid": int(pub.valid),
        "surface": int(pub.surface),
        "corner": corner,
        "xi_band": pub.xi_band,
        "xi_lo": pub.xi_lo,
        "xi_hi": pub.xi_hi,
    }


def status_every(cfg: ServiceConfig, mapping: Mapping) -> int:
    """Periods between status frames (0: none): ``loop.status_period_ms``, or the status
    message's DBC cycle time."""
    status_s = cfg.loop.status_period_ms * 1e-3
    if status_s <= 0.0 and mapping.status is not None:
        status_s = mapping.status.cycle_s or 0.1
    return max(1, round(status_s / cfg.loop.period_s)) if status_s > 0 else 0


def _frame_every(cfg: ServiceConfig, tx: TxMessage | None) -> int:
    """Periods between frames of an output sent at its DBC cycle time (0: not sent)."""
    if tx is None:
        return 0
    return max(1, round((tx.cycle_s or cfg.loop.period_s) / cfg.loop.period_s))


def vehicle_fields(v: VehicleEstimate) -> dict[str, float]:
    """The vehicle-level frame's fields: NaN (the signal's invalid value) where no corner of a
    set is valid."""

    def xi(p: Published | None) -> float:
        return p.xi if p is not None else math.nan

    low = v.lowest
    return {
        "xi_front": xi(v.front),
        "xi_rear": xi(v.rear),
        "xi_lowest": xi(low),
        "lowest_corner": CORNERS.index(v.lowest_corner) if v.lowest_corner else 0,
        "valid_front": int(v.front is not None),
        "valid_rear": int(v.rear is not None),
        "valid_lowest": int(low is not None),
        "band_lowest": low.xi_band if low is not None else math.nan,
    }


def ground_speed_fields(g: GroundSpeed) -> dict[str, float]:
    """The ground-speed frame's fields [m/s, m/s^2]."""
    return {
        "speed": g.speed_mps * KMH_PER_MPS,
        "sigma": g.sigma_mps,
        "valid": int(g.sigma_mps < GROUND_SPEED_VALID_SIGMA_MPS),
        "accel_bias": g.bias_mps2,
    }


KMH_PER_MPS = 3.6
GROUND_SPEED_VALID_SIGMA_MPS = 0.5
"""A ground speed more uncertain than this is flagged not valid in its frame [m/s]."""


class HealthWindow:
    """Whether loop overruns or bad frames moved since the window began (the last status
    frame): the service is degraded while they did."""

    def __init__(self) -> None:
        self._mark = (0, 0)

    def degraded(self, overruns: int, bad_frames: int) -> bool:
        return (overruns, bad_frames) != self._mark

    def restart(self, overruns: int, bad_frames: int) -> None:
        self._mark = (overruns, bad_frames)


class Warnings:
    """Log lines of a kind at most once per `LOG_INTERVAL_NS`; the ones held back are
    counted in the next line of that kind."""

    def __init__(self) -> None:
        self._last_ns: dict[str, int] = {}
        self._held: dict[str, int] = {}

    def __call__(self, now_ns: int, kind: str, message: str) -> None:
        last = self._last_ns.get(kind)
        if last is not None and now_ns - last < LOG_INTERVAL_NS:
            self._held[kind] = self._held.get(kind, 0) + 1
            return
        held = self._held.pop(kind, 0)
        more = f" ({held} more since the last line)" if held else ""
        log.warning("%s%s", message, more)
        self._last_ns[kind] = now_ns


class Outputs:
    """The MCAP log and Zenoh, in the output worker process or in threads of the service."""

    def __init__(self, cfg: ServiceConfig, corners: tuple[str, ...]) -> None:
        self.zenoh: ZenohOutput | WorkerZenoh | None = None
        self.mcap: mlog.McapLogger | WorkerLog | None = None
        self.worker: OutputWorker | None = None
        """The output worker process (``loop.output_worker = "process"``)."""
        offset = time.time_ns() - time.monotonic_ns()
        self._radius_m = cfg.vehicle.wheel_radius_m
        """The one estimated corner's rolling radius (the slip in ``/inputs``)."""
        if cfg.loop.output_worker == "process" and (cfg.zenoh.enabled or cfg.log.enabled):
            self.worker = OutputWorker(
                cfg.log if cfg.log.enabled else None,
                run_metadata(cfg) if cfg.log.enabled else {},
                offset,
                cfg.zenoh if cfg.zenoh.enabled else None,
                corners,
                cfg.raw,
                cfg.loop.cpu_affinity,
                poll_s=cfg.loop.period_s,
            )
            self.zenoh = WorkerZenoh(self.worker) if cfg.zenoh.enabled else None
            self.mcap = WorkerLog(self.worker) if cfg.log.enabled else None
        else:
            if cfg.zenoh.enabled:
                self.zenoh = ZenohOutput(cfg.zenoh, corners, cfg.raw)
            if cfg.log.enabled:
                self.mcap = mlog.McapLogger(cfg.log, run_metadata(cfg), offset)
        self._switch_set = False
        self._log_handler: logging.Handler | None = None

    def open(self) -> None:
        if self.worker is not None and "ready" not in self.worker.report:
            self.worker.start()
        if self.zenoh is not None and not self.zenoh.is_open:
            self.zenoh.open()
        if self.worker is None and (self.mcap or self.zenoh) and not self._switch_set:
            # The writer and publisher threads run pure Python: hand the interpreter over
            # often, or the loop's wake-up waits for them.
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
            self._switch_set = True
        if self.mcap is not None and self._log_handler is None:
            self.mcap.start()
            self._log_handler = mlog.McapLogHandler(self.mcap)
            log.addHandler(self._log_handler)

    def record_period(
        self, now_ns: int, result: PeriodResult, state: ServiceState, corners: tuple[str, ...]
    ) -> None:
        """A period's inputs, estimates and observer internals, to the MCAP log."""
        rec = self.mcap.record  # type: ignore[union-attr]
        inp = result.inputs
        if isinstance(inp, CarInputs):
            rec(
                mlog.CAR_INPUTS,
                now_ns,
                (
                    inp.wheel_radps.tolist(),
                    inp.brake_nm.tolist(),
                    inp.drive_nm,
                    inp.accel_mps2,
                    inp.speed_mps,
                    inp.valid,
                ),
            )
        else:
            slip = inp.v_mps - self._radius_m * inp.wheel_radps
            rec(
                mlog.INPUTS,
                now_ns,
                (inp.v_mps, inp.wheel_radps, inp.brake_nm, slip, inp.valid, inp.fresh_wheel),
            )
        name = state.name.lower()
        for corner, pub in zip(corners, result.estimates, strict=True):
            rec(
                mlog.ESTIMATE,
                now_ns,
                (
                    pub.xi,
                    pub.xi_lo,
                    pub.xi_hi,
                    pub.mu,
                    pub.confidence,
                    pub.xi_band,
                    pub.observable,
                    pub.valid,
                    int(pub.surface),
                    name,
                    corner,
                ),
            )
        ob = result.observer
        if ob is not None:
            rec(mlog.OBSERVER, now_ns, (tuple(ob.x.tolist()), ob.e_sliding, ob.nu, ob.f3))
        ref = result.reference
        if ref is not None:
            rec(mlog.REFERENCE, now_ns, tuple(float(v) for v in ref))
        veh = result.vehicle
        if veh is not None:
            f = vehicle_fields(veh)
            rec(
                mlog.VEHICLE,
                now_ns,
                (
                    f["xi_front"],
                    f["xi_rear"],
                    f["xi_lowest"],
                    f["band_lowest"],
                    bool(f["valid_front"]),
                    bool(f["valid_rear"]),
                    bool(f["valid_lowest"]),
                    veh.lowest_corner,
                ),
            )

    def close(self) -> None:
        if self.zenoh is not None:
            self.zenoh.close()
        if self.mcap is not None:
            if self._log_handler is not None:
                log.removeHandler(self._log_handler)
                self._log_handler = None
            self.mcap.finish()
        if self.worker is not None:
            self.worker.close()


class Service:
    """The friction estimator on a CAN bus.

    Parameters
    ----------
    cfg : ServiceConfig
        Validated configuration.
    bus : can.BusABC, optional
        An open bus to use (the caller keeps ownership, also of one assigned to ``bus``
        later); opened from the configuration by `open` or `run` otherwise.
    mapping : Mapping, optional
        Resolved mapping (resolved from the configuration if omitted).
    estimator : Estimator, optional
        Built estimator (built from the configuration if omitted).
    pipeline : Pipeline, optional
        The period's pipeline (built around ``estimator`` if omitted).
    """

    def __init__(
        self,
        cfg: ServiceConfig,
        bus: can.BusABC | None = None,
        mapping: Mapping | None = None,
        estimator: est_mod.Estimator | None = None,
        pipeline: PeriodPipeline | None = None,
    ) -> None:
        self.cfg = cfg
        self.mapping = mapping if mapping is not None else resolve(cfg.can_spec())
        self.pipeline: PeriodPipeline = (
            pipeline if pipeline is not None else build_pipeline(cfg, self.mapping, estimator)
        )
        self.parser = InputParser(self.mapping)
        self.reader = build_reader(cfg, self.parser)
        self.wheel_input = WHEEL_SPEED if not cfg.estimator.corners else self.reader.wheels[0]
        self.warn = Warnings()
        self._told_derived = False
        mapping_ = self.mapping  # not `self`: a cycle would leave the bus to the collector
        self.link = BusLink(
            lambda: open_bus(cfg, mapping_),
            cfg.bus.interface,
            cfg.bus.channel,
            self.mapping.output_ids(),
            cfg.bus.listen_only,
            self.warn,
            bus,
        )
        self.keeper = Ratekeeper(cfg.loop.period_s)
        self.enc_estimate = FrameEncoder(self.mapping.estimate) if self.mapping.estimate else None
        self.enc_status = FrameEncoder(self.mapping.status) if self.mapping.status else None
        self.status_every = status_every(cfg, self.mapping)
        self.corner_codes = [CORNERS.index(c) for c in cfg.corners]
        self.enc_vehicle = FrameEncoder(self.mapping.vehicle) if self.mapping.vehicle else None
        self.enc_ground = (
            FrameEncoder(self.mapping.ground_speed) if self.mapping.ground_speed else None
        )
        self.vehicle_every = _frame_every(cfg, self.mapping.vehicle)
        self.ground_every = _frame_every(cfg, self.mapping.ground_speed)
        self.state = ServiceState.STARTING
        self.outputs = Outputs(cfg, cfg.corners)
        self.on_tick: Callable[[TickRecord], None] | None = None
        self.stop_event = threading.Event()
        self._lag_ns = 0
        """Largest wake-up lateness since the last status frame [ns]."""
        self.window = HealthWindow()
        self._last_log_ns = -LOG_INTERVAL_NS
        self._changes = 0
        """State changes since the last log line."""
        self._latency = np.full(LATENCY_WINDOW, 0.0)  # resident from the start
        self._latency_n = 0
        self._pending_sources: list[float] = []

    # -- parts the tests and apps reach ----------------------------------------------------

    @property
    def bus(self) -> can.BusABC | None:
        return self.link.bus

    @bus.setter
    def bus(self, bus: can.BusABC | None) -> None:
        self.link.bus = bus

    @property
    def mcap(self) -> mlog.McapLogger | WorkerLog | None:
        return self.outputs.mcap

    @property
    def zenoh(self) -> ZenohOutput | WorkerZenoh | None:
        return self.outputs.zenoh

    @property
    def worker(self) -> OutputWorker | None:
        return self.outputs.worker

    @property
    def published(self) -> dict[str, float]:
        """The fields of the estimate frame as last published."""
        return estimate_fields(self.pipeline.published_corners[0], self.corner_codes[0])

    # -- one period -------------------------------------------------------------------------

    def _drain(self, now_ns: int) -> None:
        parser = self.parser
        feed = parser.feed
        mcap = self.mcap
        link = self.link
        bus_off = parser.stats.bus_off
        wheel = self.wheel_input
        wheel_seq = parser.seq(wheel)
        for msg in link.receive(now_ns, MAX_FRAMES_PER_PERIOD):
            if mcap is not None:
                mcap.record(mlog.RX, now_ns, frame_values(msg))
            if link.foreign(msg):
                continue
            feed(msg, now_ns)
            seq = parser.seq(wheel)
            if seq != wheel_seq:
                wheel_seq = seq
                self._pending_sources.append(parser.source_timestamp(wheel))
        if parser.stats.bus_off != bus_off:
            self.warn(now_ns, "bus-off", "bus-off reported: inputs invalid until fresh frames")

    def tick(self, now_ns: int, periods: int, t_s: float) -> TickRecord | None:
        """Run one period: drain, validate, estimate, publish.

        The period's record is built (and returned) only for an ``on_tick`` listener.
        """
        self._drain(now_ns)
        self.parser.update(now_ns)
        result = self.pipeline.step(self.reader.read(), periods)
        if result.diverged is not None:
            self.warn(
                now_ns,
                "observer",
                "observer state not finite or diverging "
                f"(x = {np.array2string(result.diverged, precision=3)}):"
                " re-initialised from the measurements",
            )
        if not self._told_derived and derived_speed(self.pipeline):
            self._told_derived = True
            log.warning("%s", DERIVED_SPEED_NOTICE)
        degraded = self.window.degraded(self.keeper.overruns, self.parser.stats.bad_frames)
        state = service_state(self.pipeline.started, result.inputs.valid, degraded)
        if state is not self.state:
            self._changes += 1
        self.state = state
        if self._changes and now_ns - self._last_log_ns >= LOG_INTERVAL_NS:
            self._log_state(now_ns)
        self._publish(now_ns, result)
        if self.on_tick is None:
            return None
        rec = TickRecord.rows(t_s, periods, self.state, result, self.cfg.corners)[0]
        self.on_tick(rec)
        return rec

    def _publish(self, now_ns: int, result: PeriodResult) -> None:
        """The period's sinks: CAN frames, Zenoh, the MCAP log."""
        k = self.keeper.index
        zenoh, outputs = self.zenoh, self.outputs
        if k % self.cfg.loop.publish_divisor == 0:
            sent = False
            for code, pub in zip(self.corner_codes, result.estimates, strict=True):
                fields = estimate_fields(pub, code)
                if self.enc_estimate is not None and self._send(self.enc_estimate.frame(fields)):
                    sent = True
                if zenoh is not None:
                    zenoh.publish_estimate(now_ns, fields)
            if sent:
                self._record_latency()
            self._pending_sources.clear()
        if result.vehicle is not None and self.vehicle_every and k % self.vehicle_every == 0:
            fields = vehicle_fields(result.vehicle)
            if self.enc_vehicle is not None:
                self._send(self.enc_vehicle.frame(fields))
            if zenoh is not None:
                zenoh.publish_vehicle(now_ns, fields)
        ref = result.reference
        if ref is not None and self.ground_every and k % self.ground_every == 0:
            fields = ground_speed_fields(ref)
            if self.enc_ground is not None:
                self._send(self.enc_ground.frame(fields))
            if zenoh is not None:
                zenoh.publish_reference(now_ns, fields)
        if self.status_every and k % self.status_every == 0:
            status = self.status_fields()
            if self.enc_status is not None:
                self._send(self.enc_status.frame(status))
            if outputs.worker is not None:
                outputs.worker.poll()
            if zenoh is not None:
                zenoh.publish_status(now_ns, self.health(status))
        if outputs.mcap is not None:
            outputs.record_period(now_ns, result, self.state, self.cfg.corners)
        if outputs.worker is not None:
            outputs.worker.flush()

    def _log_state(self, now_ns: int) -> None:
        """Log the state after it changed, at most once a second, so a flapping input cannot
        flood the journal (the changes in between are counted)."""
        state = self.state
        why = ""
        if state is ServiceState.INPUTS_INVALID:
            why = f": {', '.join(self.reader.invalid_names())} not valid"
        more = f" ({self._changes} changes since the last line)" if self._changes > 1 else ""
        level = logging.WARNING if state is ServiceState.INPUTS_INVALID else logging.INFO
        log.log(level, "state %s%s%s", state.name.lower(), why, more)
        self._last_log_ns = now_ns
        self._changes = 0

    def _send(self, msg: can.Message) -> bool:
        now_ns = time.monotonic_ns()
        if not self.link.send(msg, now_ns):
            return False
        if self.mcap is not None:
            msg.timestamp = time.time()
            self.mcap.record(mlog.TX, now_ns, frame_values(msg))
        return True

    def _record_latency(self) -> None:
        if not self._pending_sources:
            return
        now = time.time()
        for ts in self._pending_sources:
            if math.isfinite(ts) and ts > 0.0:
                self._latency[self._latency_n % LATENCY_WINDOW] = now - ts
                self._latency_n += 1
        self._pending_sources.clear()

    def status_fields(self) -> dict[str, float]:
        """The status frame's fields; starts a new lag and degradation window.

        Values beyond a signal's DBC range are clamped by the encoder to that DBC's range.
        """
        rx = self.parser.stats
        lag_ms = self._lag_ns * 1e-6
        self._lag_ns = 0
        self.window.restart(self.keeper.overruns, rx.bad_frames)
        return {
            "state": int(self.state),
            "loop_lag_max": lag_ms,
            "loop_overruns": self.keeper.overruns,
            "input_timeouts": rx.timeouts,
            "bad_frames": rx.bad_frames + rx.error_frames,
        }

    # -- the loop ---------------------------------------------------------------------------

    def open(self) -> None:
        """Open the configured bus (the service then owns it and shuts it down at the end),
        the output worker or threads, and Zenoh if configured."""
        self.link.open()
        self.outputs.open()

    def health(self, status: dict[str, float]) -> dict[str, Any]:
        """The status published over Zenoh: the status frame's fields and the counters."""
        zenoh, mcap = self.zenoh, self.mcap
        return {
            **status,
            "state": ServiceState(int(status["state"])).name.lower(),
            **self._fault_counters(),
            "zenoh_dropped": zenoh.dropped if zenoh is not None else 0,
            "log_dropped": mcap.dropped if mcap is not None else 0,
            "log_write_errors": mcap.write_errors if mcap is not None else 0,
        }

    def _fault_counters(self) -> dict[str, Any]:
        return {
            "rx": self.parser.stats.as_dict(),
            **self.link.counters(),
            "restarts": self.pipeline.restarts,
            "observer_resets": self.pipeline.observer_resets,
        }

    def status_text(self) -> str:
        """One line on the service's health (systemd's STATUS=, `systemctl status`)."""
        pub = self.pipeline.published_corners[0]
        rx = self.parser.stats
        parts = [
            self.state.name.lower(),
            f"xi {pub.xi:.2f} {'valid' if pub.valid else 'not valid'}",
            f"{rx.accepted} frames",
            f"{rx.bad_frames} bad",
            f"{self.keeper.overruns} overruns",
        ]
        if self.bus is None:
            parts.append("bus lost, re-opening")
        if self.link.foreign_ids:
            parts.append("output ID sent by another node")
        if self.mcap is not None:
            parts.append(f"log dropped {self.mcap.dropped}")
        return "; ".join(parts)

    def _healthy_loop(self, tick: Tick) -> bool:
        """Whether the loop may feed systemd's watchdog: it keeps its period (no stall beyond
        what it catches up). The receive path runs in this same loop, so a receive that hangs
        stops the pings; a lost bus does not (it is being re-opened, and a restart would not
        bring the link back sooner)."""
        return tick.periods <= self.cfg.loop.max_catch_up + 1

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Run until `stop` (or SIGTERM/SIGINT when installed) or for ``duration_s``.

        Under systemd (``Type=notify``) READY=1 goes out once the bus, the log and Zenoh are
        open; STATUS= every second; WATCHDOG=1 from the loop while it is healthy; STOPPING=1
        at the end.
        """
        self.open()
        notifier = Notifier.from_environ()
        wd_s = watchdog_period_s()
        pinger = WatchdogPinger(notifier, wd_s) if wd_s is not None else None
        notifier.ready(self.status_text())
        next_status_ns = time.monotonic_ns() + STATUS_TEXT_NS
        set_timer_slack_ns(1)
        # Everything built so far (DBC, design tables, ~50k objects) lives as long as the
        # service: move it out of the cyclic collector's sight, so that a collection scans
        # only what the loop allocates instead of pausing the loop for milliseconds.
        gc.collect()
        gc.freeze()
        keeper = self.keeper
        keeper.start()
        period = self.cfg.loop.period_s
        end_index = None if duration_s is None else int(round(duration_s / period))
        try:
            while not self.stop_event.is_set():
                tick = keeper.wait()
                self._lag_ns = max(self._lag_ns, tick.lateness_ns)
                self.tick(tick.now_ns, tick.periods, tick.index * period)
                if self.mcap is not None:
                    self.mcap.record(
                        mlog.LOOP,
                        tick.now_ns,
                        (tick.index, tick.lateness_ns * 1e-3, tick.periods, keeper.overruns),
                    )
                if pinger is not None and self._healthy_loop(tick):
                    pinger.maybe_ping(tick.now_ns)
                if notifier.enabled and tick.now_ns >= next_status_ns:
                    notifier.status(self.status_text())
                    next_status_ns = tick.now_ns + STATUS_TEXT_NS
                if end_index is not None and tick.index >= end_index:
                    break
        finally:
            notifier.stopping("stopping")
            self.close()
            notifier.close()
        return self.summary()

    def close(self) -> None:
        """Send the last status (state stopping), close the outputs and the owned bus."""
        self.state = ServiceState.STOPPING
        status = self.status_fields()
        if self.enc_status is not None and self.bus is not None:
            self._send(self.enc_status.frame(status))
        if self.zenoh is not None and self.zenoh.is_open:
            self.zenoh.publish_status(time.monotonic_ns(), self.health(status))
        self.link.close()
        self.outputs.close()

    def stop(self) -> None:
        """Ask the loop to stop (thread- and signal-safe)."""
        self.stop_event.set()

    def install_signal_handlers(self) -> None:
        """Stop cleanly on SIGTERM and SIGINT."""
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: self.stop())

    def latency_ms(self) -> np.ndarray:
        """Input frame (wheel speed) to the estimate frame that first used it [ms]."""
        n = min(self._latency_n, LATENCY_WINDOW)
        return self._latency[:n] * 1e3

    def summary(self) -> dict[str, Any]:
        """Counters and timing figures of the run so far."""
        lat = self.latency_ms()
        mcap = self.mcap
        out: dict[str, Any] = {
            "state": self.state.name.lower(),
            "loop": self.keeper.stats(),
            **self._fault_counters(),
            "estimates": self.pipeline.estimates,
            "log": None
            if mcap is None
            else {
                "written": mcap.written,
                "dropped": mcap.dropped,
                "write_errors": mcap.write_errors,
                "files": [str(f) for f in mcap.files],
            },
            "published": {k: float(v) for k, v in self.published.items()},
        }
        if lat.size:
            out["latency_ms"] = {
                "n": int(lat.size),
                "p50": float(np.percentile(lat, 50)),
                "p99": float(np.percentile(lat, 99)),
                "max": float(lat.max()),
            }
        return out


def apply_realtime(priority: int, cpus: tuple[int, ...]) -> None:
    """Ask for SCHED_FIFO and CPU affinity; log (and carry on without) what is refused."""
    for problem in set_realtime(priority, cpus):
        log.warning("%s; running without it", problem)
