"""The estimator service: CAN in, observer in a fixed-period loop, estimate frames out.

One thread does everything, in this order at every deadline:

1. drain the frames the bus has queued (non-blocking) into the `InputParser`;
2. time out stale messages and decide whether the inputs are valid;
3. step the estimator once per elapsed period (more than once after an
   overrun, with the held inputs), or hold it while the inputs are invalid;
4. send the estimate frame (every ``publish_divisor`` periods) and the
   status frame (at its cycle time).

A single thread keeps the pipeline deterministic and free of lock and GIL
hand-offs; a frame waits at most one period before it is used. While the
inputs are invalid the last estimate is held and published with its valid
flag cleared; after an invalid stretch longer than ``max_catch_up`` periods
the observer restarts from the measurements.
"""

from __future__ import annotations

import contextlib
import enum
import errno
import gc
import json
import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from estimator_svc.adapters import mcap_log as mlog
from estimator_svc.adapters.can.mapping import Mapping, resolve
from estimator_svc.adapters.can.rx import InputParser
from estimator_svc.adapters.can.tx import FrameEncoder
from estimator_svc.adapters.output_worker import OutputWorker, WorkerLog, WorkerZenoh
from estimator_svc.adapters.sdnotify import Notifier, WatchdogPinger, watchdog_period_s
from estimator_svc.adapters.zenoh_out import ZenohOutput, redact_secrets
from estimator_svc.analysis.offline import estimator_config
from estimator_svc.core import estimator as est_mod
from estimator_svc.core import observer as obs
from estimator_svc.core.design import NoiseSpec, default_noise_spec
from estimator_svc.core.recovery import SurfaceClass, classify_surface

from .config import CORNERS, ServiceConfig
from .ratekeeper import Ratekeeper, Tick, set_realtime, set_timer_slack_ns

log = logging.getLogger("estimator_svc")

MAX_FRAMES_PER_PERIOD = 2000
"""Frames drained per period at most, so a flood cannot starve the loop."""

LATENCY_WINDOW = 1 << 16
GIL_SWITCH_INTERVAL_S = 1e-4
"""Interpreter switch interval while output threads run beside the loop [s]."""
LOG_INTERVAL_NS = 1_000_000_000
"""State changes are logged at most once a second, as is each kind of warning."""
REOPEN_BACKOFF_S = (0.05, 0.1, 0.2, 0.5)
"""Waits between attempts to re-open a lost bus (the last one repeats): the service is back
on the bus within 0.5 s of the link returning (an attempt is one failed system call)."""
IFF_UP = 0x1
STATE_LIMIT = 1e6
"""Observer state components beyond this are divergence (speeds are below 1e2 m/s and
rad/s, the bristle state below 1e-2 m)."""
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


class Published(dict[str, float]):
    """Field values of the last estimate frame (field names of ``outputs.estimate``)."""


@dataclass(frozen=True)
class TickRecord:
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


def open_bus(cfg: ServiceConfig, mapping: Mapping) -> can.BusABC:
    """Open the bus with every python-can argument explicit (no can.conf, no CAN_* variables)."""
    kwargs: dict[str, Any] = {
        "interface": cfg.bus.interface,
        "channel": cfg.bus.channel,
        "receive_own_messages": False,
        "fd": cfg.bus.fd,
        # The output IDs too: a frame with one of them comes from another node (our own
        # frames are not looped back), which `Service` must notice to stop sending it.
        "can_filters": mapping.can_filters(outputs=True) if cfg.bus.kernel_filters else None,
        "ignore_config": True,
    }
    if cfg.bus.bitrate > 0:
        kwargs["bitrate"] = cfg.bus.bitrate
    return can.Bus(**kwargs)


def _link_up(interface: str, channel: str) -> None:
    """Raise OSError(ENETDOWN) if a socketcan link is administratively down: a socket opens on
    a down link, and its first send would fail again."""
    if interface != "socketcan":
        return
    try:
        flags = int(Path(f"/sys/class/net/{channel}/flags").read_text(), 16)
    except (OSError, ValueError):
        return  # gone or unreadable: opening the bus says which
    if not flags & IFF_UP:
        raise OSError(errno.ENETDOWN, f"{channel} is down")


def _healthy(out: est_mod.EstimatorOutput) -> bool:
    """Whether the observer's state and estimate are finite and within physical bounds."""
    e = out.estimate
    # NaN compares false, so one bound catches non-finite values too.
    return bool(
        np.abs(out.x).max() < STATE_LIMIT
        and abs(float(out.nu)) < math.inf
        and (not e.valid or abs(float(e.xi)) < math.inf)
    )


def _frame_values(msg: can.Message) -> tuple[Any, ...]:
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


def declared_noise(cfg: ServiceConfig) -> NoiseSpec:
    """The sensor noise the configuration declares, with the default model uncertainty."""
    base = default_noise_spec()
    return NoiseSpec(
        cfg.estimator.speed_sigma_mps,
        cfg.estimator.wheel_sigma_radps,
        base.torque_sigma_nm,
        base.bristle_sigma_m_per_s,
    )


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
    """

    def __init__(
        self,
        cfg: ServiceConfig,
        bus: can.BusABC | None = None,
        mapping: Mapping | None = None,
        estimator: est_mod.Estimator | None = None,
    ) -> None:
        self.cfg = cfg
        self.mapping = mapping if mapping is not None else resolve(cfg.can_spec())
        self.est = estimator
        if self.est is None:
            ecfg = estimator_config(
                cfg.estimator.kind, 1.0 / cfg.loop.period_s, declared_noise(cfg)
            )
            self.est = est_mod.build_estimator(ecfg, cfg.vehicle)
        self.parser = InputParser(self.mapping)
        self.bus = bus
        self._owns_bus = False
        """True once `open` has opened the bus itself (it is then shut down at the end)."""
        self.keeper = Ratekeeper(cfg.loop.period_s)
        self.enc_estimate = FrameEncoder(self.mapping.estimate) if self.mapping.estimate else None
        self.enc_status = FrameEncoder(self.mapping.status) if self.mapping.status else None
        status_s = cfg.loop.status_period_ms * 1e-3
        if status_s <= 0.0 and self.mapping.status is not None:
            status_s = self.mapping.status.cycle_s or 0.1
        self.status_every = max(1, round(status_s / cfg.loop.period_s)) if status_s > 0 else 0
        self.state = ServiceState.STARTING
        self.est_state: est_mod.EstimatorState | None = None
        self.invalid_periods = 0
        self.restarts = 0
        self.sent = 0
        self.tx_errors = 0
        self.estimates = 0
        self._last_wheel_seq = 0
        self._corner = CORNERS.index(cfg.estimator.corner)
        self.published = Published(
            xi=math.nan,
            mu=math.nan,
            confidence=0.0,
            observable=0,
            valid=0,
            surface=int(SurfaceClass.UNKNOWN),
            corner=self._corner,
            xi_band=math.nan,
        )
        self._band = (math.nan, math.nan)
        self._lag_ns = 0
        """Largest wake-up lateness since the last status frame [ns]."""
        self._status_mark = (0, 0)
        """Overruns and bad frames at the last status frame (degraded if they moved since)."""
        self._last_log_ns = -LOG_INTERVAL_NS
        self._changes = 0
        """State changes since the last log line."""
        self._latency = np.full(LATENCY_WINDOW, 0.0)  # resident from the start
        self._latency_n = 0
        self._pending_sources: list[float] = []
        self.on_tick: Callable[[TickRecord], None] | None = None
        self.stop_event = threading.Event()
        self.transmit = not cfg.bus.listen_only
        """Whether CAN frames are built and sent (off in listen-only mode and in playback, which
        only needs the estimates)."""
        mapping_ = self.mapping  # not `self`: a cycle would leave the bus to the collector
        self.bus_factory: Callable[[], can.BusABC] = lambda: open_bus(cfg, mapping_)
        """How `open` (and a re-open after the link was lost) gets the bus."""
        self.bus_lost = 0
        """Times the bus failed (interface down or deleted, socket error)."""
        self.bus_reopened = 0
        self._reopen_at_ns = 0
        self._reopen_attempt = 0
        self.tx_dropped = 0
        """Frames the kernel refused to queue (ENOBUFS: the transmit queue is full)."""
        self._own_ids = self.mapping.output_ids()
        self.foreign_ids: dict[int, int] = {}
        """Output IDs another node was seen sending, with the count of its frames: we stop
        sending those."""
        self.observer_resets = 0
        """Observer re-initialisations after a non-finite or diverging state."""
        self._warned_ns: dict[str, int] = {}
        self._warn_suppressed: dict[str, int] = {}
        self.zenoh: ZenohOutput | WorkerZenoh | None = None
        self.mcap: mlog.McapLogger | WorkerLog | None = None
        self.worker: OutputWorker | None = None
        """The output worker process (``loop.output_worker = "process"``)."""
        self._switch_set = False
        self._log_handler: logging.Handler | None = None
        offset = time.time_ns() - time.monotonic_ns()
        if cfg.loop.output_worker == "process" and (cfg.zenoh.enabled or cfg.log.enabled):
            self.worker = OutputWorker(
                cfg.log if cfg.log.enabled else None,
                run_metadata(cfg) if cfg.log.enabled else {},
                offset,
                cfg.zenoh if cfg.zenoh.enabled else None,
                cfg.estimator.corner,
                cfg.raw,
                cfg.loop.cpu_affinity,
                poll_s=cfg.loop.period_s,
            )
            self.zenoh = WorkerZenoh(self.worker) if cfg.zenoh.enabled else None
            self.mcap = WorkerLog(self.worker) if cfg.log.enabled else None
        else:
            if cfg.zenoh.enabled:
                self.zenoh = ZenohOutput(cfg.zenoh, cfg.estimator.corner, cfg.raw)
            if cfg.log.enabled:
                self.mcap = mlog.McapLogger(cfg.log, run_metadata(cfg), offset)

    # -- one period -------------------------------------------------------------------------

    def _drain(self, now_ns: int) -> None:
        bus = self.bus
        if bus is None:
            self._maybe_reopen(now_ns)
            return
        parser = self.parser
        feed = parser.feed
        mcap = self.mcap
        own = self._own_ids
        bus_off = parser.stats.bus_off
        wheel_seq = parser.seq("wheel_speed")
        for _ in range(MAX_FRAMES_PER_PERIOD):
            try:
                msg = bus.recv(timeout=0.0)
            except (can.CanError, OSError) as exc:
                self._lose_bus(now_ns, exc)
                break
            if msg is None:
                break
            if mcap is not None:
                mcap.record(mlog.RX, now_ns, _frame_values(msg))
            if (msg.arbitration_id, msg.is_extended_id) in own and not msg.is_error_frame:
                self._foreign_sender(now_ns, msg.arbitration_id)
                continue
            feed(msg, now_ns)
            seq = parser.seq("wheel_speed")
            if seq != wheel_seq:
                wheel_seq = seq
                self._pending_sources.append(parser.source_timestamp("wheel_speed"))
        if parser.stats.bus_off != bus_off:
            self._warn(now_ns, "bus-off", "bus-off reported: inputs invalid until fresh frames")

    def _warn(self, now_ns: int, key: str, message: str) -> None:
        """Log a warning of kind ``key`` at most once per `LOG_INTERVAL_NS` (the ones
        held back are counted in the next line)."""
        last = self._warned_ns.get(key)
        if last is not None and now_ns - last < LOG_INTERVAL_NS:
            self._warn_suppressed[key] = self._warn_suppressed.get(key, 0) + 1
            return
        held = self._warn_suppressed.pop(key, 0)
        more = f" ({held} more since the last line)" if held else ""
        log.warning("%s%s", message, more)
        self._warned_ns[key] = now_ns

    def _lose_bus(self, now_ns: int, exc: Exception) -> None:
        """The bus failed: close it and re-open it with backoff (a bus we were given, we
        keep and retry)."""
        self.bus_lost += 1
        self._warn(now_ns, "bus", f"bus {self.cfg.bus.channel} failed: {exc}; re-opening")
        if not self._owns_bus or self.bus is None:
            return
        with contextlib.suppress(Exception):
            self.bus.shutdown()
        self.bus = None
        self._reopen_attempt = 0
        self._reopen_at_ns = now_ns + int(REOPEN_BACKOFF_S[0] * 1e9)

    def _maybe_reopen(self, now_ns: int) -> None:
        if not self._owns_bus or now_ns < self._reopen_at_ns:
            return
        try:
            _link_up(self.cfg.bus.interface, self.cfg.bus.channel)
            self.bus = self.bus_factory()
        except (can.CanError, OSError, ValueError) as exc:
            self._reopen_attempt += 1
            wait = REOPEN_BACKOFF_S[min(self._reopen_attempt, len(REOPEN_BACKOFF_S) - 1)]
            self._reopen_at_ns = now_ns + int(wait * 1e9)
            self._warn(now_ns, "reopen", f"bus {self.cfg.bus.channel} not back yet: {exc}")
            return
        self.bus_reopened += 1
        log.info("bus %s re-opened", self.cfg.bus.channel)

    def _foreign_sender(self, now_ns: int, frame_id: int) -> None:
        n = self.foreign_ids.get(frame_id, 0)
        self.foreign_ids[frame_id] = n + 1
        if n == 0:
            log.error(
                "another node sends 0x%X, one of our output IDs: we stop sending it", frame_id
            )

    def _measurement(self, fresh: bool) -> obs.Measurement:
        p = self.parser
        return obs.Measurement(
            p.value("vehicle_speed"), p.value("wheel_speed"), p.value("brake"), fresh
        )

    def tick(self, now_ns: int, periods: int, t_s: float) -> TickRecord | None:
        """Run one period: drain, validate, estimate, publish.

        The period's record is built (and returned) only for an ``on_tick`` listener.
        """
        self._drain(now_ns)
        p = self.parser
        p.update(now_ns)
        inputs_valid = p.valid("vehicle_speed") and p.valid("wheel_speed") and p.valid("brake")
        assert self.est is not None
        est = self.est
        out = None
        if inputs_valid:
            seq = p.seq("wheel_speed")
            fresh = seq != self._last_wheel_seq
            self._last_wheel_seq = seq
            # Periods since the observer last stepped: 1, more after an overrun or an outage.
            gap = periods + self.invalid_periods
            if self.est_state is None or gap > self.cfg.loop.max_catch_up + 1:
                if self.est_state is not None:
                    self.restarts += 1
                self.est_state = est_mod.initial_state(est, self._measurement(True))
            else:
                stale = self._measurement(False)
                for _ in range(gap - 1):
                    self.est_state, out = est_mod.step(self.est_state, stale, est)
                self.est_state, out = est_mod.step(self.est_state, self._measurement(fresh), est)
                if not _healthy(out):
                    self._reset_observer(now_ns, out)
                    out = None
            self.invalid_periods = 0
        elif self.est_state is not None:
            self.invalid_periods += periods
        pub = self.published
        if out is not None:
            e = out.estimate
            valid = bool(e.valid)
            pub["xi"] = float(e.xi)
            pub["mu"] = float(e.mu)
            pub["confidence"] = max(0.0, min(100.0, 100.0 * (1.0 - float(e.rel_std))))
            pub["observable"] = int(bool(e.observable))
            pub["valid"] = int(valid)
            pub["surface"] = int(classify_surface(float(e.xi), valid))
            pub["xi_band"] = 0.5 * (float(e.xi_hi) - float(e.xi_lo))
            self._band = (float(e.xi_lo), float(e.xi_hi))
            self.estimates += 1
        else:
            # Held: the last values with the flags cleared, never a new guess.
            pub["valid"] = 0
            pub["observable"] = 0
            pub["surface"] = int(SurfaceClass.UNKNOWN)
        state = self._state(inputs_valid)
        if state is not self.state:
            self._changes += 1
        self.state = state
        if self._changes and now_ns - self._last_log_ns >= LOG_INTERVAL_NS:
            self._log_state(now_ns)
        k = self.keeper.index
        if k % self.cfg.loop.publish_divisor == 0:
            enc = self.enc_estimate if self.transmit else None
            if enc is not None and self._send(enc.frame(pub)):
                self._record_latency()
            self._pending_sources.clear()
            if self.zenoh is not None:
                self.zenoh.publish_estimate(now_ns, pub)
        if self.status_every and k % self.status_every == 0:
            status = self.status_fields()
            if self.transmit and self.enc_status is not None:
                self._send(self.enc_status.frame(status))
            if self.worker is not None:
                self.worker.poll()
            if self.zenoh is not None:
                self.zenoh.publish_status(now_ns, self.health(status))
        if self.mcap is not None:
            self._log_period(now_ns, inputs_valid, out)
        if self.worker is not None:
            self.worker.flush()
        if self.on_tick is None:
            return None
        rec = TickRecord(
            t_s,
            inputs_valid,
            p.value("vehicle_speed"),
            p.value("wheel_speed"),
            p.value("brake"),
            pub["xi"],
            self._band[0],
            self._band[1],
            pub["mu"],
            bool(pub["valid"]),
            bool(pub["observable"]),
            SurfaceClass(int(pub["surface"])),
            self.state,
            periods,
        )
        self.on_tick(rec)
        return rec

    def _log_period(
        self, now_ns: int, inputs_valid: bool, out: est_mod.EstimatorOutput | None
    ) -> None:
        """This period's inputs, estimate and observer internals, to the MCAP log."""
        assert self.mcap is not None
        p, pub = self.parser, self.published
        rec = self.mcap.record
        rec(
            mlog.INPUTS,
            now_ns,
            (
                p.value("vehicle_speed"),
                p.value("wheel_speed"),
                p.value("brake"),
                inputs_valid,
                p.seq("wheel_speed") == self._last_wheel_seq,
            ),
        )
        rec(
            mlog.ESTIMATE,
            now_ns,
            (
                pub["xi"],
                pub["mu"],
                pub["confidence"],
                pub["xi_band"],
                bool(pub["observable"]),
                bool(pub["valid"]),
                int(pub["surface"]),
                self.state.name.lower(),
            ),
        )
        if out is not None:
            rec(
                mlog.OBSERVER,
                now_ns,
                (
                    tuple(out.x.tolist()),
                    float(out.e_sliding),
                    float(out.nu),
                    float(out.estimate.f3),
                ),
            )

    def _reset_observer(self, now_ns: int, out: est_mod.EstimatorOutput) -> None:
        """Start the observer again from the measurements; the period publishes nothing new."""
        self.observer_resets += 1
        self._warn(
            now_ns,
            "observer",
            f"observer state not finite or diverging (x = {np.array2string(out.x, precision=3)}):"
            " re-initialised from the measurements",
        )
        self.est_state = est_mod.initial_state(self.est, self._measurement(True))  # type: ignore[arg-type]

    def _log_state(self, now_ns: int) -> None:
        """Log the state after it changed, at most once a second, so a flapping input cannot
        flood the journal (the changes in between are counted)."""
        state = self.state
        why = ""
        if state is ServiceState.INPUTS_INVALID:
            bad = [n for n in ("vehicle_speed", "wheel_speed", "brake") if not self.parser.valid(n)]
            why = f": {', '.join(bad)} not valid"
        more = f" ({self._changes} changes since the last line)" if self._changes > 1 else ""
        level = logging.WARNING if state is ServiceState.INPUTS_INVALID else logging.INFO
        log.log(level, "state %s%s%s", state.name.lower(), why, more)
        self._last_log_ns = now_ns
        self._changes = 0

    def _state(self, inputs_valid: bool) -> ServiceState:
        if self.est_state is None:
            return ServiceState.STARTING
        if not inputs_valid:
            return ServiceState.INPUTS_INVALID
        rx = self.parser.stats
        if self.keeper.overruns != self._status_mark[0] or rx.bad_frames != self._status_mark[1]:
            return ServiceState.DEGRADED
        return ServiceState.RUNNING

    def _send(self, msg: can.Message) -> bool:
        if self.cfg.bus.listen_only or self.bus is None:
            return False
        if msg.arbitration_id in self.foreign_ids:
            return False
        try:
            self.bus.send(msg, timeout=0.0)
        except (can.CanError, OSError) as exc:
            self.tx_errors += 1
            code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
            now_ns = time.monotonic_ns()
            if code == errno.ENOBUFS:
                self.tx_dropped += 1
                self._warn(now_ns, "tx", "transmit queue full (ENOBUFS): frame dropped")
            elif code in (errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF):
                self._lose_bus(now_ns, exc)
            else:
                self._warn(now_ns, "tx", f"send failed: {exc}")
            return False
        self.sent += 1
        if self.mcap is not None:
            msg.timestamp = time.time()
            self.mcap.record(mlog.TX, time.monotonic_ns(), _frame_values(msg))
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
        """The status frame's fields; starts a new lag and degradation window."""
        rx = self.parser.stats
        lag_ms = self._lag_ns * 1e-6
        self._lag_ns = 0
        self._status_mark = (self.keeper.overruns, rx.bad_frames)
        return {
            "state": int(self.state),
            "loop_lag_max": min(lag_ms, 15.5),
            "loop_overruns": min(self.keeper.overruns, 65535),
            "input_timeouts": min(rx.timeouts, 255),
            "bad_frames": min(rx.bad_frames + rx.error_frames, 65535),
        }

    # -- the loop ---------------------------------------------------------------------------

    def open(self) -> None:
        """Open the configured bus (the service then owns it and shuts it down at the end)
        and the Zenoh session if configured."""
        if self.bus is None:
            self.bus = self.bus_factory()
            self._owns_bus = True
        if self.worker is not None and "ready" not in self.worker.report:
            self.worker.start()
        if self.zenoh is not None and not self.zenoh.is_open:
            self.zenoh.open()
        if self.worker is None and (self.mcap or self.zenoh) and not self._switch_set:
            # The writer and publisher threads run pure Python: with the default 5 ms switch
            # interval, a thread holding the interpreter would keep the loop from waking for
            # up to 5 ms. Hand the interpreter over every 0.1 ms instead.
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
            self._switch_set = True
        if self.mcap is not None and self._log_handler is None:
            self.mcap.start()
            self._log_handler = mlog.McapLogHandler(self.mcap)
            log.addHandler(self._log_handler)

    def health(self, status: dict[str, float]) -> dict[str, Any]:
        """The status published over Zenoh: the status frame's fields and the counters."""
        return {
            **status,
            "state": ServiceState(int(status["state"])).name.lower(),
            **self._fault_counters(),
            "zenoh_dropped": self.zenoh.dropped if self.zenoh is not None else 0,
            "log_dropped": self.mcap.dropped if self.mcap is not None else 0,
            "log_write_errors": self.mcap.write_errors if self.mcap is not None else 0,
        }

    def _fault_counters(self) -> dict[str, Any]:
        return {
            "rx": self.parser.stats.as_dict(),
            "tx": {
                "sent": self.sent,
                "errors": self.tx_errors,
                "dropped_enobufs": self.tx_dropped,
                "foreign_ids": {f"0x{k:X}": n for k, n in self.foreign_ids.items()},
            },
            "bus": {"lost": self.bus_lost, "reopened": self.bus_reopened},
            "restarts": self.restarts,
            "observer_resets": self.observer_resets,
        }

    def status_text(self) -> str:
        """One line on the service's health (systemd's STATUS=, `systemctl status`)."""
        pub = self.published
        rx = self.parser.stats
        parts = [
            self.state.name.lower(),
            f"xi {pub['xi']:.2f} {'valid' if pub['valid'] else 'not valid'}",
            f"{rx.accepted} frames",
            f"{rx.bad_frames} bad",
            f"{self.keeper.overruns} overruns",
        ]
        if self.bus is None:
            parts.append("bus lost, re-opening")
        if self.foreign_ids:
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
        if self._owns_bus and self.bus is not None:
            self.bus.shutdown()
            self.bus = None
        if self.zenoh is not None:
            self.zenoh.close()
        if self.mcap is not None:
            if self._log_handler is not None:
                log.removeHandler(self._log_handler)
                self._log_handler = None
            self.mcap.finish()
        if self.worker is not None:
            self.worker.close()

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
        out: dict[str, Any] = {
            "state": self.state.name.lower(),
            "loop": self.keeper.stats(),
            **self._fault_counters(),
            "estimates": self.estimates,
            "log": None
            if self.mcap is None
            else {
                "written": self.mcap.written,
                "dropped": self.mcap.dropped,
                "write_errors": self.mcap.write_errors,
                "files": [str(f) for f in self.mcap.files],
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
