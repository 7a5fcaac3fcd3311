"""The simulated ECU: the plant's sensor frames on a CAN bus, in real time, with faults.

The plant is open loop (the brake command is scripted, nothing the
estimator sends changes it), so its trajectory is integrated before the
frames start, at the same 0.1 ms step as offline, and cached on disk; the
frames then leave at the DBC cycle times on absolute monotonic deadlines,
each carrying the sensor sample of its send time. Counters and checksums
are computed per frame, so ``send_periodic`` (which cannot update them) is
not used.

The simulated corner (FL by default) carries the plant's wheel speed and
brake torque; the other wheels roll freely at v / r without brake torque;
brake pressure is the torque divided by a gain.

Faults for hardware-in-the-loop tests: frame jitter (each frame delayed by
U(0, J)), dropped frames (counters still advance), a stuck sensor (its
value frozen for a while), a corrupt sensor (its DBC invalid value, or a
value past its DBC range, in well-formed frames) and bus pauses (nothing
sent, counters advance).
"""

from __future__ import annotations

import hashlib
import heapq
import inspect
import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import can
import numpy as np

from estimator_svc.adapters.can.mapping import (
    INVALID_VALUE_ATTRIBUTE,
    TxMessage,
    attribute,
    cycle_time_s,
    load_databases,
    tx_message,
)
from estimator_svc.adapters.can.spec import E2EConfig
from estimator_svc.adapters.can.tx import FrameEncoder
from estimator_svc.core.vehicle import CORNERS
from estimator_svc.runtime.config import builtin_dbc_dir
from estimator_svc.runtime.ratekeeper import set_timer_slack_ns

from . import plant as plant_mod
from . import scenarios as sc_mod
from .scenarios import TRUTH_COLUMNS, Scenario, SensorSpec, Truth, run_plant
from .sensors import Measurements, measure
from .truth_log import TRUTH_SCHEMA, TRUTH_TOPIC

SAMPLE_RATE_HZ = 1000.0
"""Rate of the precomputed trajectory and sensor samples [Hz]."""

DEFAULT_BRAKE_GAIN_NM_PER_BAR = 25.0
SENSORS = ("vehicle-speed", "wheel-speed", "brake-torque")
"""The sensors of a one-corner ECU; a fault on one names it."""
CAR_ONLY_SENSORS = ("long-accel", "drive-torque", "gnss-speed")
"""Sensors only the whole car sends (`sim_ecu.car_ecu`)."""
CORRUPTIONS = ("invalid", "out-of-range")
"""A corrupt sensor sends its signal's GenSigInvalidValue, or a value past its DBC range."""

# Which signals of the project's DBC carry each sensor of the simulated corner ("{c}").
_SENSOR_SIGNAL: dict[str, tuple[tuple[str, str], ...]] = {
    "vehicle-speed": (("VehicleSpeed", "VehicleSpeed"),),
    "wheel-speed": (("WheelSpeedsFront", "WheelSpeed_{c}"),),
    "brake-torque": (("BrakeTorqueFront", "BrakeTorque_{c}"),),
}
DEFAULT_DBC = "friction_estimator.dbc"
ECU_E2E = E2EConfig("crc8-j1850-id", "_Counter", "_Checksum", {})

# Signals of the project's DBC that the ECU fills, per message; "{c}" is a corner.
PLANT_MESSAGES = (
    "VehicleSpeed",
    "WheelSpeedsFront",
    "WheelSpeedsRear",
    "BrakeTorqueFront",
    "BrakeTorqueRear",
    "BrakePressure",
)


@dataclass(frozen=True)
class Window:
    """A time window [start, start + duration) of the scenario [s]."""

    start_s: float
    duration_s: float

    def contains(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + self.duration_s


@dataclass(frozen=True)
class Faults:
    """Faults the ECU injects."""

    jitter_s: float = 0.0
    drop_probability: float = 0.0
    stuck: tuple[tuple[str, Window], ...] = ()
    """(sensor, window): the sensor's value is frozen at its value at the window's start."""
    pauses: tuple[Window, ...] = ()
    corrupt: tuple[tuple[str, str, Window], ...] = ()
    """(sensor, kind, window): the sensor's signal is sent invalid or out of range."""
    seed: int = 7

    def __post_init__(self) -> None:
        if not (0.0 <= self.jitter_s < 1.0):
            raise ValueError(f"jitter must be in [0, 1) s, got {self.jitter_s}")
        if not (0.0 <= self.drop_probability <= 1.0):
            raise ValueError(f"drop probability must be in [0, 1], got {self.drop_probability}")
        known = SENSORS + CAR_ONLY_SENSORS
        for sensor in self.sensors():
            if sensor not in known:
                raise ValueError(f"unknown sensor {sensor!r}; known: {', '.join(known)}")
        for _, kind, _ in self.corrupt:
            if kind not in CORRUPTIONS:
                raise ValueError(f"unknown corruption {kind!r}; known: {', '.join(CORRUPTIONS)}")

    def sensors(self) -> list[str]:
        """Every sensor a stuck or corrupt fault names."""
        return [s for s, _ in self.stuck] + [s for s, _, _ in self.corrupt]


@dataclass(frozen=True)
class EcuConfig:
    """What the simulated ECU sends."""

    scenario: Scenario
    sensors: SensorSpec
    corner: str = "FL"
    duration_s: float | None = None
    """Run length [s]; the scenario's own by default. Longer runs repeat the scenario."""
    cycle_s: dict[str, float] = field(default_factory=dict)
    """Cycle-time overrides by message name [s]."""
    brake_gain_nm_per_bar: float = DEFAULT_BRAKE_GAIN_NM_PER_BAR
    faults: Faults = Faults()
    dbc: Path | None = None

    def __post_init__(self) -> None:
        if self.corner not in CORNERS:
            raise ValueError(f"corner must be one of {', '.join(CORNERS)}, got {self.corner!r}")
        for name, cyc in self.cycle_s.items():
            if not cyc > 0.0:
                raise ValueError(f"cycle time of {name} must be > 0, got {cyc}")


def _code_hash() -> str:
    h = hashlib.sha256()
    for mod in (plant_mod, sc_mod):
        h.update(inspect.getsource(mod).encode())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """Where precomputed trajectories are kept ($FRICTION_CACHE_DIR, else the XDG cache)."""
    env = os.environ.get("FRICTION_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "friction-estimator"


def cached_truth(scenario: Scenario, progress: Callable[[float], None] | None = None) -> Truth:
    """The scenario's trajectory at 1 kHz, from the cache or integrated (and cached)."""
    key = hashlib.sha256(
        (repr(asdict(scenario)) + _code_hash() + repr(SAMPLE_RATE_HZ)).encode()
    ).hexdigest()[:20]
    path = cache_dir() / "truth" / f"{scenario.name}-{key}.npz"
    if path.is_file():
        try:
            with np.load(path) as z:
                return Truth(
                    z["t_s"], z["x"], z["cmd"], z["xi"], z["f3"], z["mu"], z["fx"], scenario
                )
        except (OSError, KeyError, ValueError):
            pass
    truth = run_plant(scenario, SAMPLE_RATE_HZ, progress=progress)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(
            tmp,
            t_s=truth.t_s,
            x=truth.x,
            cmd=truth.brake_cmd_nm,
            xi=truth.xi,
            f3=truth.f3,
            mu=truth.mu,
            fx=truth.friction_force_n,
        )
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only cache only costs the integration next time
    return truth


@dataclass
class EcuStats:
    """What the ECU did."""

    sent: dict[str, int] = field(default_factory=dict)
    dropped: int = 0
    paused: int = 0
    send_errors: int = 0
    lateness_max_us: float = 0.0


class FrameSender:
    """Sends a set of the project's DBC messages in real time, with counters, checksums and
    faults; a subclass says what each message carries (`values`).

    Parameters
    ----------
    message_names : sequence of str
        The messages sent, in the order that breaks ties in the schedule.
    cycle_s : dict of str to float
        Cycle-time overrides by message name [s]; the others take the DBC's.
    faults : Faults
        Faults to inject.
    corner : str
        The corner whose signals a stuck or corrupt wheel-speed or brake-torque fault hits.
    duration_s : float
        Run length [s].
    dbc : Path, optional
        The DBC (the project's by default).
    sensor_signals : dict
        For each sensor, the (message, signal) pairs that carry it, "{c}" for the corner.
    """

    def __init__(
        self,
        message_names: tuple[str, ...],
        cycle_s: dict[str, float],
        faults: Faults,
        corner: str,
        duration_s: float,
        dbc: Path | None,
        sensor_signals: dict[str, tuple[tuple[str, str], ...]],
    ) -> None:
        db = load_databases((dbc or builtin_dbc_dir() / DEFAULT_DBC,))
        self.messages: dict[str, TxMessage] = {
            name: tx_message(db, name, ECU_E2E) for name in message_names
        }
        self.encoders = {name: FrameEncoder(spec) for name, spec in self.messages.items()}
        self.cycle_s = {
            name: cycle_s.get(name, cycle_time_s(spec.db) or 0.01)
            for name, spec in self.messages.items()
        }
        unknown = set(cycle_s) - set(self.messages)
        if unknown:
            raise ValueError(f"no such plant message: {', '.join(sorted(unknown))}")
        unsent = set(faults.sensors()) - set(sensor_signals)
        if unsent:
            raise ValueError(f"this ECU sends no {', '.join(sorted(unsent))} sensor")
        self.faults = faults
        self.corner = corner
        self.sensor_signals = sensor_signals
        self.duration_s = duration_s
        self.stats = EcuStats(sent={name: 0 for name in self.messages})
        self._rng = np.random.default_rng(faults.seed)
        self.t0_wall_ns = 0
        self.t0_mono_ns = 0

    def values(self, message: str, t_s: float) -> dict[str, float]:
        """Signal values of a message at time t (signal names of the project's DBC)."""
        raise NotImplementedError

    def frame(self, message: str, t_s: float) -> can.Message:
        """The protected frame of a message at time t (advances its counter)."""
        values = self.values(message, t_s)
        unclamped: set[str] = set()
        for sensor, kind, win in self.faults.corrupt:
            for msg_name, sig_pattern in self.sensor_signals[sensor]:
                sig_name = sig_pattern.format(c=self.corner)
                if msg_name != message or sig_name not in values or not win.contains(t_s):
                    continue
                sig = self.messages[message].db.get_signal_by_name(sig_name)
                if kind == "invalid":
                    raw = attribute(sig, INVALID_VALUE_ATTRIBUTE)
                    if raw is None:
                        continue
                    values[sig_name] = raw * sig.scale + sig.offset
                elif sig.maximum is not None:
                    values[sig_name] = float(sig.maximum) + 10.0 * sig.scale
                else:
                    continue  # no range, nothing to exceed
                unclamped.add(sig_name)
        return self.encoders[message].frame(values, frozenset(unclamped))

    def stuck_time(self, sensor: str, t_s: float) -> float:
        """The time whose value a sensor shows at time t: a stuck sensor's window start."""
        for name, win in self.faults.stuck:
            if name == sensor and win.contains(t_s):
                t_s = win.start_s
        return t_s

    # -- real time ------------------------------------------------------------------------

    def schedule(self) -> Iterator[tuple[float, int, str]]:
        """Nominal send times of every frame over the run, (t, order, message), in time order.

        Generated as they are consumed: a run of any length holds one pending time per
        message, never the whole schedule."""

        def times(order: int, name: str, cyc: float) -> Iterator[tuple[float, int, str]]:
            n = int(math.floor(self.duration_s / cyc + 1e-9)) + 1
            return ((i * cyc, order, name) for i in range(n))

        return heapq.merge(
            *(times(order, name, cyc) for order, (name, cyc) in enumerate(self.cycle_s.items()))
        )

    def run(
        self,
        bus: can.BusABC,
        stop: threading.Event | None = None,
    ) -> EcuStats:
        """Send the frames in real time until the run ends or ``stop`` is set."""
        set_timer_slack_ns(1)
        faults = self.faults
        stop = stop or threading.Event()
        nominal = self.schedule()
        upcoming = next(nominal, None)
        queue: list[tuple[float, int, can.Message, str]] = []
        seq = 0
        self.t0_wall_ns = time.time_ns()
        self.t0_mono_ns = t0 = time.monotonic_ns()
        while (upcoming is not None or queue) and not stop.is_set():
            t_next = upcoming[0] if upcoming is not None else math.inf
            if queue and queue[0][0] < t_next:
                t_next = queue[0][0]
            now = (time.monotonic_ns() - t0) * 1e-9
            if t_next > now:
                time.sleep(min(t_next - now, 0.05))
                continue
            self.stats.lateness_max_us = max(self.stats.lateness_max_us, (now - t_next) * 1e6)
            while upcoming is not None and upcoming[0] <= now:
                t_s, _, name = upcoming
                upcoming = next(nominal, None)
                msg = self.frame(name, t_s)
                if any(w.contains(t_s) for w in faults.pauses):
                    self.stats.paused += 1
                    continue
                if faults.drop_probability and self._rng.random() < faults.drop_probability:
                    self.stats.dropped += 1
                    continue
                delay = self._rng.uniform(0.0, faults.jitter_s) if faults.jitter_s else 0.0
                # Its nominal time, until the bus stamps it (python-can's virtual bus does;
                # SocketCAN ignores it on send): what a capture checks the schedule against.
                msg.timestamp = self.t0_wall_ns * 1e-9 + t_s
                heapq.heappush(queue, (t_s + delay, seq, msg, name))
                seq += 1
            while queue and queue[0][0] <= now:
                _, _, msg, name = heapq.heappop(queue)
                try:
                    bus.send(msg, timeout=0.0)
                    self.stats.sent[name] += 1
                except can.CanError:
                    self.stats.send_errors += 1
        return self.stats


class SimulatedEcu(FrameSender):
    """Sends the plant's frames for one scenario.

    Parameters
    ----------
    cfg : EcuConfig
        Scenario, sensors, faults.
    truth : Truth, optional
        Precomputed trajectory at 1 kHz (`cached_truth` if omitted).
    """

    truth_topic = TRUTH_TOPIC
    truth_schema = TRUTH_SCHEMA

    def __init__(self, cfg: EcuConfig, truth: Truth | None = None) -> None:
        self.cfg = cfg
        self.truth = truth if truth is not None else cached_truth(cfg.scenario)
        self.meas: Measurements = measure(self.truth, cfg.sensors, SAMPLE_RATE_HZ)
        super().__init__(
            PLANT_MESSAGES,
            cfg.cycle_s,
            cfg.faults,
            cfg.corner,
            cfg.duration_s if cfg.duration_s is not None else cfg.scenario.duration_s,
            cfg.dbc,
            _SENSOR_SIGNAL,
        )
        self.radius_m = cfg.scenario.plant_params().radius_m
        self._n = self.truth.t_s.shape[0]

    # -- values ---------------------------------------------------------------------------

    def _index(self, t_s: float) -> int:
        """Sample index at scenario time t (the latest sample at or before it)."""
        k = int(math.floor(t_s * SAMPLE_RATE_HZ + 1e-9))
        period = self._n - 1
        return k % period if k >= period else k

    def sensor(self, name: str, t_s: float) -> float:
        """A sensor's reading at time t, with a stuck fault applied."""
        k = self._index(self.stuck_time(name, t_s))
        if name == "vehicle-speed":
            return float(self.meas.v_mps[k])
        if name == "wheel-speed":
            return float(self.meas.wr_radps[k])
        return float(self.meas.tb_nm[k])

    def values(self, message: str, t_s: float) -> dict[str, float]:
        """Signal values of a plant message at time t (signal names of the project's DBC)."""
        v = self.sensor("vehicle-speed", t_s)
        corner = self.cfg.corner
        free = v / self.radius_m
        wheel = {c: free for c in CORNERS}
        wheel[corner] = self.sensor("wheel-speed", t_s)
        torque = {c: 0.0 for c in CORNERS}
        torque[corner] = self.sensor("brake-torque", t_s)
        if message == "VehicleSpeed":
            return {"VehicleSpeed": v * 3.6}
        if message == "WheelSpeedsFront":
            return {"WheelSpeed_FL": wheel["FL"], "WheelSpeed_FR": wheel["FR"]}
        if message == "WheelSpeedsRear":
            return {"WheelSpeed_RL": wheel["RL"], "WheelSpeed_RR": wheel["RR"]}
        if message == "BrakeTorqueFront":
            return {"BrakeTorque_FL": torque["FL"], "BrakeTorque_FR": torque["FR"]}
        if message == "BrakeTorqueRear":
            return {"BrakeTorque_RL": torque["RL"], "BrakeTorque_RR": torque["RR"]}
        gain = self.cfg.brake_gain_nm_per_bar
        return {f"BrakePressure_{c}": torque[c] / gain for c in CORNERS}

    # -- truth ----------------------------------------------------------------------------

    def truth_rows(self) -> np.ndarray:
        """The ground truth over the run as rows of `truth_fields`."""
        n = int(math.floor(self.duration_s * SAMPLE_RATE_HZ + 1e-9)) + 1
        t = np.arange(n) / SAMPLE_RATE_HZ
        k = np.array([self._index(x) for x in t])
        tr = self.truth
        return np.column_stack(
            [
                t,
                self.t0_wall_ns * 1e-9 + t,
                tr.x[k],
                tr.brake_cmd_nm[k],
                tr.xi[k],
                tr.f3[k],
                tr.mu[k],
                tr.friction_force_n[k],
            ]
        )

    @property
    def truth_fields(self) -> tuple[str, ...]:
        """Columns of `truth_rows`."""
        return TRUTH_FIELDS

    def truth_metadata(self) -> dict[str, str]:
        """What a truth log records about the run."""
        return {
            "scenario": self.cfg.scenario.name,
            "corner": self.cfg.corner,
            "noise": self.cfg.sensors.model.value,
            "seed": str(self.cfg.sensors.seed),
            "t0_wall_ns": str(self.t0_wall_ns),
            "t0_monotonic_ns": str(self.t0_mono_ns),
        }


TRUTH_FIELDS = ("t_s", "t_wall_s", *TRUTH_COLUMNS[1:])
"""Columns of the truth of a real-time run: ``sim-ecu record``'s with the wall-clock time."""
