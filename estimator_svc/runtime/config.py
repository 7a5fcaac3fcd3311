"""The service's configuration: a TOML file merged over ``default.toml``, validated.

Every key is checked for type and range, unknown keys are refused, and each
error names the key and the reason, so ``estimator-svc check-config`` and
the start-up of the service report the same one-line message. Checks that
need the DBC (message and signal names, units, gains) happen when the mapping
is resolved (`estimator_svc.adapters.can.mapping`); the ``[zenoh]`` settings are handed
to Zenoh's own parser here, whether or not Zenoh is enabled. An empty file (or
one holding only comments) means all defaults.
"""

from __future__ import annotations

import copy
import json
import math
import os
import re
import shutil
import sys
import tomllib
from dataclasses import dataclass, field, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import can.interfaces

from estimator_svc.adapters.can.mapping import MAX_TIMEOUT_S
from estimator_svc.adapters.can.spec import (
    CanSpec,
    E2EConfig,
    E2EOverride,
    InputSource,
    InputSpec,
    Measured,
    OutputMessage,
    PlausibilityConfig,
)
from estimator_svc.adapters.mcap_log import CAN_FORMATS, LogConfig
from estimator_svc.adapters.zenoh_out import ZenohConfig
from estimator_svc.core.estimator import TESTED_RATES_HZ, EstimatorKind
from estimator_svc.core.ground_speed import GroundSpeedConfig, default_ground_speed_config
from estimator_svc.core.params import QuarterVehicleParams, paper_parameters
from estimator_svc.core.recovery.config import Z90
from estimator_svc.core.vehicle import CORNERS, CornerParams, VehicleParams
from estimator_svc.errors import ConfigError

BUILTIN_PREFIX = "builtin:"
ESTIMATE_FIELDS = (
    "xi",
    "mu",
    "confidence",
    "observable",
    "valid",
    "surface",
    "corner",
    "xi_band",
)
STATUS_FIELDS = ("state", "loop_lag_max", "loop_overruns", "input_timeouts", "bad_frames")
VEHICLE_FIELDS = (
    "xi_front",
    "xi_rear",
    "xi_lowest",
    "lowest_corner",
    "valid_front",
    "valid_rear",
    "valid_lowest",
    "band_lowest",
)
GROUND_SPEED_FIELDS = ("speed", "sigma", "valid", "accel_bias")
INPUT_NAMES = ("vehicle_speed", "wheel_speed", "brake")
"""The inputs of a one-corner configuration (``estimator.corners`` empty)."""
CAR_BRAKES = ("brake_front", "brake_rear", "brake_total")
"""Brake inputs that several corners share: an axle's total, the car's total."""
CAR_INPUTS = (
    "vehicle_speed",
    *(f"wheel_speed_{c.lower()}" for c in CORNERS),
    *(f"brake_{c.lower()}" for c in CORNERS),
    *CAR_BRAKES,
    "long_accel",
    "drive_torque",
)
"""The inputs of a configuration that estimates several corners."""
REFERENCES = ("independent", "wheel-derived")
DRIVEN_AXLES = ("front", "rear", "all")

VEHICLE_RANGES: dict[str, tuple[float, float, bool]] = {
    "mass_kg": (0.0, 10_000.0, True),
    "gravity_mps2": (9.7, 9.9, False),
    "torsional_damping_nms_per_rad": (0.0, 1e5, True),
    "torsional_stiffness_nm_per_rad": (0.0, 1e9, True),
    "wheel_radius_m": (0.1, 2.0, False),
    "hub_inertia_kgm2": (0.0, 100.0, True),
    "ring_inertia_kgm2": (0.0, 100.0, True),
    "rolling_resistance_s_per_m": (0.0, 1.0, True),
    "lugre_stiffness_per_m": (0.0, 1e5, True),
    "lugre_damping_s_per_m": (0.0, 100.0, True),
    "lugre_viscous_s_per_m": (0.0, 10.0, True),
    "coulomb_friction": (0.0, 2.0, True),
    "static_friction": (0.0, 2.0, True),
    "load_distribution_per_m": (0.0, 1000.0, True),
    "stribeck_velocity_mps": (0.0, 100.0, True),
    "air_drag_kg_per_m": (0.0, 10.0, False),
}
"""Accepted range of each ``[vehicle]`` key: (lo, hi, lo excluded). Generous physical bounds
(a quarter of a 40 t truck is 10 t; gravity anywhere on Earth is 9.78-9.83 m/s^2; tyre friction
levels above 2 do not occur on roads); they keep a mistyped exponent from reaching the design."""

MAX_SCALE = 1e9
"""Largest ``inputs.*.scale``: beyond any unit conversion (Pa to MPa is 1e6)."""
MAX_TIMEOUT_MS = 1e3 * MAX_TIMEOUT_S
"""Largest ``inputs.*.timeout_ms``: an input older than a minute is no input."""
MAX_GAIN_NM_PER_BAR = 1000.0
"""Largest ``inputs.brake.gain_nm_per_bar``: passenger-car brakes give 10-40 N m/bar."""


STUCK_FRAMES_MIN = 10
"""Smallest ``plausibility.stuck_frames`` other than 0 (off): a shorter run of equal readings
is ordinary quantisation, not a stuck sensor."""


@dataclass(frozen=True)
class BusConfig:
    interface: str
    channel: str
    bitrate: int
    fd: bool
    kernel_filters: bool
    listen_only: bool


@dataclass(frozen=True)
class LoopConfig:
    period_ms: float
    publish_divisor: int
    status_period_ms: float
    max_catch_up: int
    realtime_priority: int
    """SCHED_FIFO priority of the loop; 0 leaves the scheduling policy alone."""
    cpu_affinity: tuple[int, ...]
    output_worker: str = "process"
    """Where the MCAP log and Zenoh run: ``process`` (a worker process, the loop only hands
    over one write a period) or ``thread`` (threads of the service's own process)."""

    @property
    def period_s(self) -> float:
        return self.period_ms * 1e-3


XI_FILTERS = ("auto", "observer", "joint")


@dataclass(frozen=True)
class EstimatorSection:
    kind: EstimatorKind
    corner: str
    """The corner of a one-corner configuration."""
    corners: tuple[str, ...]
    """The corners estimated in one loop (empty: ``corner`` alone, the one-corner model)."""
    speed_sigma_mps: float
    wheel_sigma_radps: float
    valid_half_width: float
    """Widest 90% band, as a fraction of xi_hat either side, of a valid estimate."""
    stribeck_range_mps: tuple[float, float]
    """Where the tyre's Stribeck velocity may lie; the band carries the bias of any value in it."""
    xi_filter: str = "joint"
    """``observer`` (the HOSM observer's recovery) or ``joint`` (the joint extended Kalman
    filter beside it, cross-checked by it; one corner only). The file's ``auto`` resolves
    to ``joint`` for one corner and ``observer`` for several."""

    @property
    def valid_relative_std(self) -> float:
        """The recovery's validity limit on the relative standard deviation of xi."""
        return self.valid_half_width / Z90


@dataclass(frozen=True)
class ReferenceSection:
    """What the vehicle-speed input is (``[reference]``), and the ground-speed filter."""

    vehicle_speed: str
    """``independent`` (a ground speed: GNSS, optical, a test rig) or ``wheel-derived``
    (computed from the wheels, as an ABS's reference is)."""
    ground_speed: GroundSpeedConfig


@dataclass(frozen=True)
class CarSection:
    """The car around the estimated corners (``[car]``)."""

    params: VehicleParams
    brake_front_share: float
    """Share of a total brake torque on the front axle [-]."""
    drive_ratio: float
    """Torque at the driven wheels per unit of the drive-torque input [-]."""


@dataclass(frozen=True)
class ServiceConfig:
    """A validated configuration."""

    bus: BusConfig
    dbc_files: tuple[Path, ...]
    e2e: E2EConfig
    timeout_factor: float
    inputs: dict[str, InputSource]
    estimate: OutputMessage | None
    status: OutputMessage | None
    vehicle_output: OutputMessage | None
    """The car's friction per axle and the lowest (a car only)."""
    ground_speed_output: OutputMessage | None
    """The ground speed the corners use (a car only)."""
    loop: LoopConfig
    estimator: EstimatorSection
    vehicle: QuarterVehicleParams
    zenoh: ZenohConfig
    log: LogConfig
    plausibility: PlausibilityConfig
    reference: ReferenceSection
    car: CarSection
    """The car around the corners (used when ``estimator.corners`` lists several)."""
    source: str = "<defaults>"
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    """The merged TOML tables, for logging the effective configuration."""

    @property
    def corners(self) -> tuple[str, ...]:
        """The estimated corners: several (a car) or ``estimator.corner`` alone."""
        return self.estimator.corners or (self.estimator.corner,)

    def can_spec(self) -> CanSpec:
        """What the CAN mapping is resolved from."""
        inputs = tuple(self._input_spec(name, src) for name, src in self.inputs.items())
        return CanSpec(
            dbc_files=self.dbc_files,
            e2e=self.e2e,
            timeout_factor=self.timeout_factor,
            inputs=inputs,
            estimate=self.estimate,
            status=self.status,
            vehicle=self.vehicle_output if self.estimator.corners else None,
            ground_speed=self.ground_speed_output if self.estimator.corners else None,
            plausibility=self.plausibility,
        )

    def _input_spec(self, name: str, src: InputSource) -> InputSpec:
        """An input's quantity, and for a wheel its radius and noise."""
        if name == "vehicle_speed":
            return InputSpec(name, Measured.SPEED, src, 0.0, self.estimator.speed_sigma_mps)
        if name.startswith("wheel_speed"):
            radius = self.vehicle.wheel_radius_m
            if self.estimator.corners:
                corner = CORNERS.index(name.rsplit("_", 1)[1].upper())
                radius = self.car.params.corners[corner].wheel_radius_m
            return InputSpec(
                name, Measured.WHEEL_SPEED, src, radius, self.estimator.wheel_sigma_radps
            )
        if name == "long_accel":
            return InputSpec(name, Measured.ACCELERATION, src)
        return InputSpec(name, Measured.TORQUE, src, pressure_ok=name.startswith("brake"))


def default_tables() -> dict[str, Any]:
    """The defaults as TOML tables."""
    text = resources.files(__package__).joinpath("default.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def builtin_dbc_dir() -> Path:
    """Where the project's own DBC files are: the source tree, or the installed data files."""
    tree = Path(__file__).resolve().parents[2] / "dbc"
    if tree.is_dir():
        return tree
    return Path(sys.prefix) / "share" / "friction-estimator" / "dbc"


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` merged into a copy of ``base``, tables recursively, other values replaced."""
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


class _Table:
    """Typed access to one TOML table that remembers which keys were read."""

    def __init__(self, data: Any, path: str) -> None:
        if not isinstance(data, dict):
            raise ConfigError(path, f"must be a table, got {type(data).__name__}")
        self.data = data
        self.path = path
        self.seen: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def raw(self, name: str, default: Any = ...) -> Any:
        self.seen.add(name)
        if name not in self.data:
            if default is ...:
                raise ConfigError(self.key(name), "is required")
            return default
        return self.data[name]

    def table(self, name: str) -> _Table:
        return _Table(self.raw(name, {}), self.key(name))

    def string(self, name: str, default: Any = ..., choices: tuple[str, ...] = ()) -> str:
        value = self.raw(name, default)
        if not isinstance(value, str):
            raise ConfigError(self.key(name), f"must be a string, got {value!r}")
        if choices and value not in choices:
            raise ConfigError(self.key(name), f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def boolean(self, name: str, default: Any = ...) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise ConfigError(self.key(name), f"must be true or false, got {value!r}")
        return value

    def integer(self, name: str, default: Any = ..., lo: int = 0, hi: int = 2**31) -> int:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(self.key(name), f"must be an integer, got {value!r}")
        if not lo <= value <= hi:
            raise ConfigError(self.key(name), f"must be in [{lo}, {hi}], got {value}")
        return value

    def number(
        self,
        name: str,
        default: Any = ...,
        lo: float = -math.inf,
        hi: float = math.inf,
        lo_open: bool = False,
    ) -> float:
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(self.key(name), f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(self.key(name), f"must be finite, got {value}")
        if value < lo or (lo_open and value == lo) or value > hi:
            bracket = "(" if lo_open else "["
            raise ConfigError(self.key(name), f"must be in {bracket}{lo:g}, {hi:g}], got {value:g}")
        return value

    def optional_number(
        self, name: str, lo: float = 0.0, hi: float = math.inf, lo_open: bool = True
    ) -> float | None:
        if name not in self.data:
            self.seen.add(name)
            return None
        return self.number(name, lo=lo, hi=hi, lo_open=lo_open)

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.seen)
        if unknown:
            known = ", ".join(sorted(self.seen))
            raise ConfigError(self.key(unknown[0]), f"unknown key (known here: {known})")


def _signal_ref(text: str, key: str) -> tuple[str, str]:
    message, dot, signal = text.partition(".")
    if not dot or not message or not signal or "." in signal:
        raise ConfigError(key, f"must be 'MESSAGE.SIGNAL', got {text!r}")
    return message, signal


def _input(t: _Table) -> InputSource:
    message, signal = _signal_ref(t.string("signal"), t.key("signal"))
    src = InputSource(
        message=message,
        signal=signal,
        scale=t.optional_number("scale", hi=MAX_SCALE),
        timeout_ms=t.optional_number("timeout_ms", hi=MAX_TIMEOUT_MS),
        gain_nm_per_bar=t.optional_number("gain_nm_per_bar", hi=MAX_GAIN_NM_PER_BAR),
    )
    t.done()
    return src


def _output(t: _Table, allowed: tuple[str, ...]) -> OutputMessage | None:
    message = t.string("message")
    sig = t.table("signals")
    signals: dict[str, str] = {}
    for name in allowed:
        value = sig.raw(name, None)
        if value is None or value == "":
            continue
        if not isinstance(value, str):
            raise ConfigError(sig.key(name), f"must be a signal name, got {value!r}")
        twin = next((f for f, s in signals.items() if s == value), None)
        if twin is not None:
            raise ConfigError(sig.key(name), f"signal {value!r} is already the field {twin}")
        signals[name] = value
    sig.done()
    t.done()
    return OutputMessage(message, signals) if message else None


def _dbc_files(t: _Table, base_dir: Path) -> tuple[Path, ...]:
    files = t.raw("files")
    if not isinstance(files, list) or not files or not all(isinstance(f, str) for f in files):
        raise ConfigError(t.key("files"), "must be a non-empty list of paths")
    out = []
    for f in files:
        if f.startswith(BUILTIN_PREFIX):
            path = builtin_dbc_dir() / f[len(BUILTIN_PREFIX) :]
        else:
            path = Path(f).expanduser()
            if not path.is_absolute():
                path = base_dir / path
        if not path.is_file():
            raise ConfigError(t.key("files"), f"DBC file {f!r} not found (looked at {path})")
        out.append(path)
    t.done()
    return tuple(out)


def _cpus(t: _Table) -> tuple[int, ...]:
    cpus = t.raw("cpu_affinity")
    if not isinstance(cpus, list) or not all(
        isinstance(c, int) and not isinstance(c, bool) and 0 <= c < 1024 for c in cpus
    ):
        raise ConfigError(t.key("cpu_affinity"), f"must be a list of CPU numbers, got {cpus!r}")
    if len(set(cpus)) != len(cpus):
        raise ConfigError(t.key("cpu_affinity"), f"lists a CPU twice: {cpus!r}")
    return tuple(cpus)


def _strings(t: _Table, name: str) -> tuple[str, ...]:
    value = t.raw(name)
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise ConfigError(t.key(name), f"must be a list of strings, got {value!r}")
    return tuple(value)


def _zenoh(t: _Table) -> ZenohConfig:
    mode = t.string("mode", choices=("peer", "client", "router"))
    zc = ZenohConfig(
        enabled=t.boolean("enabled"),
        mode=mode,
        listen=_strings(t, "listen"),
        connect=_strings(t, "connect"),
        multicast_scouting=t.boolean("multicast_scouting"),
        prefix=t.string("prefix"),
        vehicle_id=t.string("vehicle_id"),
        extra=dict(t.table("config").data),
        vss=t.boolean("vss"),
        vss_prefix=t.string("vss_prefix"),
        vss_period_s=t.number("vss_period_ms", lo=0.0, hi=60_000.0) * 1e-3,
    )
    t.done()
    if zc.vss_prefix and (
        any(c in zc.vss_prefix for c in "*$?#") or "" in zc.vss_prefix.split("/")
    ):
        raise ConfigError(
            t.key("vss_prefix"),
            f"must be key chunks (no * $ ? #, no empty chunk), got {zc.vss_prefix!r}",
        )
    for name in ("prefix", "vehicle_id"):
        value = getattr(zc, name)
        if not value or any(c in value for c in "/*$?#"):
            raise ConfigError(t.key(name), f"must be one key chunk (no / * $ ? #), got {value!r}")
    _check_zenoh(zc, t)
    return zc


def _zenoh_reason(text: str) -> str:
    """The message of a Zenoh configuration error, without its Rust debug wrapping."""
    for pattern in (r'msg: "((?:[^"\\]|\\.)*)"', r'Str\("((?:[^"\\]|\\.)*)"\)'):
        m = re.search(pattern, text)
        if m:
            text = m.group(1).replace('\\"', '"')
            break
    # Zenoh appends the Rust source location (" at /path/file.rs:LINE.").
    return text.split(" at /")[0]


def _check_zenoh(zc: ZenohConfig, t: _Table) -> None:
    """Let Zenoh parse every setting at start-up, also while ``enabled`` is false, so that a typo
    is refused with its key now rather than when the session opens after the bus. The settings
    are those `zenoh_out.zenoh_config` inserts."""
    import zenoh

    conf = zenoh.Config()
    items: list[tuple[str, str, Any]] = [
        (t.key("mode"), "mode", zc.mode),
        (t.key("listen"), "listen/endpoints", list(zc.listen)),
        (t.key("connect"), "connect/endpoints", list(zc.connect)),
        (t.key("multicast_scouting"), "scouting/multicast/enabled", zc.multicast_scouting),
    ]
    items += [(f"{t.key('config')}.{k}", k, v) for k, v in zc.extra.items()]
    for key, path, value in items:
        try:
            conf.insert_json5(path, json.dumps(value))
        except zenoh.ZError as exc:
            raise ConfigError(key, f"refused by Zenoh: {_zenoh_reason(str(exc))}") from None


def _vehicle(t: _Table) -> QuarterVehicleParams:
    base = paper_parameters()
    changes = {}
    for f in fields(QuarterVehicleParams):
        if f.name in t.data:
            lo, hi, lo_open = VEHICLE_RANGES[f.name]
            changes[f.name] = t.number(f.name, lo=lo, hi=hi, lo_open=lo_open)
    t.done()
    static = changes.get("static_friction", base.static_friction)
    coulomb = changes.get("coulomb_friction", base.coulomb_friction)
    if static < coulomb:
        name = "static_friction" if "static_friction" in changes else "coulomb_friction"
        raise ConfigError(
            t.key(name), f"static_friction ({static:g}) must be >= coulomb_friction ({coulomb:g})"
        )
    try:
        return base.with_changes(**changes)
    except ValueError as exc:  # VEHICLE_RANGES keep every field valid: a safety net
        raise ConfigError(t.path, str(exc)) from None


LOG_PREFIX = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
"""A log file prefix: one plain file-name part (no folder, no wildcard, not hidden)."""


def _check_log(lc: LogConfig) -> None:
    """The ``[log]`` keys that need more than a range: the prefix is a plain name (the service
    writes and deletes only ``directory/PREFIX-<time>-NNN.mcap``), and the free-space floor
    fits in the file system that holds the directory."""
    if not LOG_PREFIX.fullmatch(lc.prefix):
        raise ConfigError(
            "log.prefix",
            f"must be a plain file name part (letters, digits, '.', '_', '-'; no '/' or "
            f"wildcards), got {lc.prefix!r}",
        )
    if not lc.enabled or lc.min_free_mib <= 0:
        return
    where = lc.directory.resolve()
    while not where.exists() and where != where.parent:
        where = where.parent
    try:
        total_mib = shutil.disk_usage(where).total / 2**20
    except OSError:
        return  # an unreadable place: opening the log says why
    if lc.min_free_mib >= total_mib:
        raise ConfigError(
            "log.min_free_mib",
            f"{lc.min_free_mib:g} MiB cannot be kept free on the file system of {where} "
            f"({total_mib:.0f} MiB in all)",
        )


def _plausibility(t: _Table) -> PlausibilityConfig:
    pc = PlausibilityConfig(
        max_wheel_accel_radps2=t.number("max_wheel_accel_radps2", lo=100.0, hi=1e6),
        speed_margin_mps=t.number("speed_margin_mps", lo=0.0, lo_open=True, hi=100.0),
        speed_margin_fraction=t.number("speed_margin_fraction", lo=0.0, hi=10.0),
        stuck_frames=t.integer("stuck_frames", lo=0, hi=1_000_000),
        standstill_mps=t.number("standstill_mps", lo=0.0, hi=10.0),
    )
    t.done()
    if 0 < pc.stuck_frames < STUCK_FRAMES_MIN:
        raise ConfigError(
            t.key("stuck_frames"),
            f"must be 0 (off) or at least {STUCK_FRAMES_MIN}, got {pc.stuck_frames}",
        )
    return pc


def _bus(t: _Table) -> BusConfig:
    bus = BusConfig(
        interface=t.string("interface"),
        channel=t.string("channel"),
        bitrate=t.integer("bitrate", lo=0, hi=8_000_000),
        fd=t.boolean("fd"),
        kernel_filters=t.boolean("kernel_filters"),
        listen_only=t.boolean("listen_only"),
    )
    t.done()
    if bus.interface not in can.interfaces.VALID_INTERFACES:
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        raise ConfigError(
            "bus.interface", f"unknown python-can interface {bus.interface!r} (known: {known})"
        )
    if not bus.channel:
        raise ConfigError("bus.channel", "must not be empty")
    return bus


def _e2e(t: _Table) -> E2EConfig:
    from estimator_svc.adapters.can.e2e import CHECKSUMS

    algos = tuple(CHECKSUMS)
    overrides = {}
    msgs = t.table("messages")
    for name in list(msgs.data):
        o = msgs.table(name)
        overrides[name] = E2EOverride(
            algorithm=o.string("algorithm", None, algos) if "algorithm" in o.data else None,
            counter=o.string("counter") if "counter" in o.data else None,
            checksum=o.string("checksum") if "checksum" in o.data else None,
            protected=_strings(o, "protected") if "protected" in o.data else None,
        )
        o.done()
    msgs.done()
    e2e = E2EConfig(
        algorithm=t.string("algorithm", choices=algos),
        counter_suffix=t.string("counter_suffix"),
        checksum_suffix=t.string("checksum_suffix"),
        messages=overrides,
    )
    t.done()
    return e2e


def _loop(t: _Table) -> LoopConfig:
    loop = LoopConfig(
        period_ms=t.number("period_ms", lo=0.1, hi=100.0),
        publish_divisor=t.integer("publish_divisor", lo=1, hi=10_000),
        status_period_ms=t.number("status_period_ms", lo=0.0, hi=60_000.0),
        max_catch_up=t.integer("max_catch_up", lo=0, hi=10_000),
        realtime_priority=t.integer("realtime_priority", lo=0, hi=99),
        cpu_affinity=_cpus(t),
        output_worker=t.string("output_worker", choices=("process", "thread")),
    )
    t.done()
    slow, fast = TESTED_RATES_HZ
    if not 1e3 / fast <= loop.period_ms <= 1e3 / slow:
        raise ConfigError(
            "loop.period_ms",
            f"must be in [{1e3 / fast:g}, {1e3 / slow:g}] (the band is tested from "
            f"{slow:g} Hz to {fast:g} Hz), got {loop.period_ms:g}",
        )
    if 0.0 < loop.status_period_ms < loop.period_ms:
        raise ConfigError(
            "loop.status_period_ms",
            f"must be 0 (the DBC's cycle time) or at least loop.period_ms ({loop.period_ms:g}), "
            f"got {loop.status_period_ms:g}",
        )
    return loop


def _estimator(t: _Table) -> EstimatorSection:
    corners = t.raw("corners")
    if not isinstance(corners, list) or not all(isinstance(c, str) for c in corners):
        raise ConfigError(t.key("corners"), f"must be a list of corner names, got {corners!r}")
    for c in corners:
        if c not in CORNERS:
            raise ConfigError(t.key("corners"), f"must name corners of {CORNERS}, got {c!r}")
    if len(set(corners)) != len(corners):
        raise ConfigError(t.key("corners"), f"lists a corner twice: {corners!r}")
    es = EstimatorSection(
        kind=EstimatorKind(t.string("kind", choices=tuple(k.value for k in EstimatorKind))),
        corner=t.string("corner", choices=CORNERS),
        corners=tuple(c for c in CORNERS if c in corners),
        speed_sigma_mps=t.number("speed_sigma_mps", lo=0.0, lo_open=True, hi=10.0),
        wheel_sigma_radps=t.number("wheel_sigma_radps", lo=0.0, lo_open=True, hi=10.0),
        valid_half_width=t.number("valid_half_width", lo=0.0, lo_open=True, hi=1.0),
        stribeck_range_mps=_stribeck_range(t),
        xi_filter=t.string("xi_filter", choices=XI_FILTERS),
    )
    if es.xi_filter == "auto":
        es = replace(es, xi_filter="observer" if es.corners else "joint")
    elif es.xi_filter == "joint" and es.corners:
        raise ConfigError(
            t.key("xi_filter"),
            '"joint" models one quarter car: give it with estimator.corner, not estimator.corners',
        )
    t.done()
    return es


def _stribeck_range(t: _Table) -> tuple[float, float]:
    value = t.raw("stribeck_range_mps")
    if not (
        isinstance(value, list)
        and len(value) == 2
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    ):
        raise ConfigError(t.key("stribeck_range_mps"), f"must be [low, high] in m/s, got {value!r}")
    lo, hi = float(value[0]), float(value[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.5 <= lo <= hi <= 100.0):
        raise ConfigError(
            t.key("stribeck_range_mps"),
            f"must be [low, high] with 0.5 <= low <= high <= 100, got {value!r}",
        )
    return lo, hi


def _reference(t: _Table) -> ReferenceSection:
    base = default_ground_speed_config()
    gs = replace(
        base,
        accel_sigma_mps2=t.number("accel_sigma_mps2", lo=0.0, lo_open=True, hi=10.0),
        slip_stiffness=t.number("slip_stiffness", lo=1.0, hi=1000.0),
        independent_sigma_mps=t.number("independent_sigma_mps", lo=0.0, lo_open=True, hi=10.0),
        independent_latency_s=t.number("independent_latency_s", lo=0.0, hi=2.0),
    )
    ref = ReferenceSection(
        vehicle_speed=t.string("vehicle_speed", choices=REFERENCES), ground_speed=gs
    )
    t.done()
    return ref


def _car(t: _Table, model: QuarterVehicleParams) -> CarSection:
    """The ``[car]`` table: the whole car, and each corner where it differs."""
    front = t.number("front_load_share", lo=0.05, hi=0.95)
    driven_axle = t.string("driven_axle", choices=DRIVEN_AXLES)
    ct = t.table("corners")
    corners = []
    for c in CORNERS:
        share = 0.5 * (front if c.startswith("F") else 1.0 - front)
        if c in ct.data:
            k = ct.table(c)
            radius = k.number("wheel_radius_m", model.wheel_radius_m, lo=0.1, hi=2.0)
            share = k.number("load_share", share, lo=0.0, lo_open=True, hi=1.0)
            gain = k.number("brake_gain", 1.0, lo=0.0, lo_open=True, hi=100.0)
            k.done()
        else:
            ct.seen.add(c)
            radius, gain = model.wheel_radius_m, 1.0
        corners.append(CornerParams(wheel_radius_m=radius, load_share=share, brake_gain=gain))
    ct.done()
    total = sum(cp.load_share for cp in corners)
    if not math.isclose(total, 1.0, abs_tol=1e-6):
        raise ConfigError(
            t.key("corners"), f"the corners' load_share must add up to 1, got {total:g}"
        )
    driven = tuple(
        driven_axle == "all" or (c.startswith("F") == (driven_axle == "front")) for c in CORNERS
    )
    params = VehicleParams(
        mass_kg=t.number("mass_kg", lo=100.0, hi=100_000.0),
        wheelbase_m=t.number("wheelbase_m", lo=0.5, hi=20.0),
        cg_height_m=t.number("cg_height_m", lo=0.05, hi=5.0),
        corners=(corners[0], corners[1], corners[2], corners[3]),
        driven=(driven[0], driven[1], driven[2], driven[3]),
        rolling_resistance=t.number("rolling_resistance", lo=0.0, hi=0.2),
        air_drag_kg_per_m=t.number("air_drag_kg_per_m", lo=0.0, hi=20.0),
    )
    car = CarSection(
        params=params,
        brake_front_share=t.number("brake_front_share", lo=0.0, hi=1.0),
        drive_ratio=t.number("drive_ratio", lo=0.0, lo_open=True, hi=1000.0),
    )
    t.done()
    return car


def _inputs(
    t: _Table, estimator: EstimatorSection, reference: ReferenceSection
) -> dict[str, InputSource]:
    """The mapped inputs the configuration's mode uses: one corner's (vehicle speed, wheel
    speed, brake), or a car's (its corners' wheel speeds, one kind of brake input, the
    acceleration, the drive torque and vehicle speed where given)."""
    tables = {name: _input(t.table(name)) for name in list(t.data) if name != "timeout_factor"}
    for name in tables:
        if name not in INPUT_NAMES and name not in CAR_INPUTS:
            known = ", ".join(dict.fromkeys((*INPUT_NAMES, *CAR_INPUTS)))
            raise ConfigError(t.key(name), f"unknown input (known: {known})")
    corners = estimator.corners
    if not corners:
        for name in tables:
            if name not in INPUT_NAMES:
                raise ConfigError(
                    t.key(name), "is a car's input: list the corners in estimator.corners"
                )
        for name in INPUT_NAMES:
            if name not in tables:
                raise ConfigError(t.key(name), "is required")
        return {name: tables[name] for name in INPUT_NAMES}
    needed = [f"wheel_speed_{c.lower()}" for c in corners] + ["long_accel"]
    if reference.vehicle_speed == "independent":
        needed.append("vehicle_speed")
    for name in needed:
        if name not in tables:
            raise ConfigError(t.key(name), f"is required to estimate {', '.join(corners)}")
    per_corner = [f"brake_{c.lower()}" for c in corners]
    axles = [
        a
        for a, side in (("brake_front", "F"), ("brake_rear", "R"))
        if any(c.startswith(side) for c in corners)
    ]
    kinds = {
        "per corner": [n for n in tables if n.startswith("brake_") and n not in CAR_BRAKES],
        "per axle": [n for n in tables if n in ("brake_front", "brake_rear")],
        "total": [n for n in tables if n == "brake_total"],
    }
    given = [k for k, names in kinds.items() if names]
    if len(given) > 1:
        raise ConfigError(
            t.key(kinds[given[1]][0]),
            f"one kind of brake input, not both {given[0]} and {given[1]}",
        )
    brake = {"per corner": per_corner, "per axle": axles, "total": ["brake_total"]}
    wanted = brake[given[0]] if given else per_corner
    for name in wanted:
        if name not in tables:
            raise ConfigError(t.key(name), f"is required to estimate {', '.join(corners)}")
    active = [*needed, *wanted]
    for name in ("vehicle_speed", "drive_torque"):
        if name in tables and name not in active:
            active.append(name)
    return {name: tables[name] for name in active}


def _log(t: _Table) -> LogConfig:
    lc = LogConfig(
        enabled=t.boolean("enabled"),
        directory=Path(t.string("directory")).expanduser(),
        prefix=t.string("prefix"),
        chunk_kib=t.integer("chunk_kib", lo=1, hi=65536),
        flush_s=t.number("flush_s", lo=0.01, hi=3600.0),
        rotate_mib=t.number("rotate_mib", lo=0.01, hi=1e6),
        rotate_s=t.number("rotate_s", lo=1.0, hi=1e7),
        min_free_mib=t.number("min_free_mib", lo=0.0, hi=1e7),
        can_format=t.string("can_format", choices=("none", *CAN_FORMATS)),
    )
    t.done()
    _check_log(lc)
    return lc


def from_tables(tables: dict[str, Any], base_dir: Path, source: str = "<tables>") -> ServiceConfig:
    """Validate merged TOML tables, section by section (the first error found is raised)."""
    top = _Table(tables, "")
    bus = _bus(top.table("bus"))
    dbc_files = _dbc_files(top.table("dbc"), base_dir)
    e2e = _e2e(top.table("e2e"))
    estimator = _estimator(top.table("estimator"))
    reference = _reference(top.table("reference"))
    i = top.table("inputs")
    timeout_factor = i.number("timeout_factor", lo=1.0, hi=1000.0)
    inputs = _inputs(i, estimator, reference)
    i.done()
    o = top.table("outputs")
    estimate = _output(o.table("estimate"), ESTIMATE_FIELDS)
    status = _output(o.table("status"), STATUS_FIELDS)
    vehicle_out = _output(o.table("vehicle"), VEHICLE_FIELDS)
    ground_out = _output(o.table("ground_speed"), GROUND_SPEED_FIELDS)
    o.done()
    loop = _loop(top.table("loop"))
    vehicle = _vehicle(top.table("vehicle"))
    car = _car(top.table("car"), vehicle)
    zenoh = _zenoh(top.table("zenoh"))
    log_cfg = _log(top.table("log"))
    plausibility = _plausibility(top.table("plausibility"))
    top.done()
    return ServiceConfig(
        bus=bus,
        dbc_files=dbc_files,
        e2e=e2e,
        timeout_factor=timeout_factor,
        inputs=inputs,
        estimate=estimate,
        status=status,
        vehicle_output=vehicle_out,
        ground_speed_output=ground_out,
        loop=loop,
        estimator=estimator,
        vehicle=vehicle,
        zenoh=zenoh,
        log=log_cfg,
        plausibility=plausibility,
        reference=reference,
        car=car,
        source=source,
        raw=tables,
    )


CONFIG_ENV = "ESTIMATOR_SVC_CONFIG"
CONFIG_SEARCH = (
    Path("/etc/friction-estimator/estimator.toml"),
    Path("/etc/estimator-svc/estimator.toml"),
)
"""Where a command looks for its configuration when none is given, after ``$ESTIMATOR_SVC_CONFIG``
(the second is where ``deploy/install.sh`` puts it)."""


def find_config(given: Path | None) -> Path:
    """The configuration a command uses: ``given``, else ``$ESTIMATOR_SVC_CONFIG``, else the
    first of `CONFIG_SEARCH` that exists; raises `ConfigError` naming where it looked."""
    if given is not None:
        return given
    named = os.environ.get(CONFIG_ENV)
    if named:
        if not Path(named).is_file():
            raise ConfigError("", f"${CONFIG_ENV} names {named}, which is not a file")
        return Path(named)
    for path in CONFIG_SEARCH:
        if path.is_file():
            return path
    places = ", ".join(str(p) for p in CONFIG_SEARCH)
    raise ConfigError("", f"no --config given, ${CONFIG_ENV} unset, and none at {places}")


def load(path: Path | None = None, overrides: dict[str, Any] | None = None) -> ServiceConfig:
    """Load a configuration file (or only the defaults) and validate it.

    Parameters
    ----------
    path : Path, optional
        TOML file merged over the defaults; relative DBC paths are taken from its folder.
    overrides : dict, optional
        Tables merged over the file (used by ``demo`` and the tests).
    """
    tables = default_tables()
    base_dir = Path.cwd()
    source = "<defaults>"
    if path is not None:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError("", f"cannot read {path}: {exc.strerror or exc}") from None
        except UnicodeDecodeError as exc:
            raise ConfigError("", f"{path} is not UTF-8 text (byte {exc.start})") from None
        try:
            user = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("", f"{path} is not valid TOML: {exc}") from None
        tables = merge(tables, user)
        base_dir = Path(path).resolve().parent
        source = str(path)
    if overrides:
        tables = merge(tables, overrides)
    return from_tables(tables, base_dir, source)
