"""The service's configuration: a TOML file merged over ``default.toml``, validated.

Every key is checked for type and range, unknown keys are refused, and each
error names the key and the reason, so ``estimator-svc check-config`` and
the start-up of the service report the same one-line message. Checks that
need the DBC (message and signal names, units) happen when the mapping is
resolved (`estimator_svc.can.mapping`).
"""

from __future__ import annotations

import copy
import math
import sys
import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

from .core.estimator import EstimatorKind
from .core.params import QuarterVehicleParams, paper_parameters
from .mcap_log import LogConfig
from .zenoh_out import ZenohConfig

BUILTIN_PREFIX = "builtin:"
CORNERS = ("FL", "FR", "RL", "RR")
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
INPUT_NAMES = ("vehicle_speed", "wheel_speed", "brake")


class ConfigError(ValueError):
    """A configuration that the service refuses; the message names the key."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}" if key else reason)
        self.key = key
        self.reason = reason


@dataclass(frozen=True)
class BusConfig:
    interface: str
    channel: str
    bitrate: int
    fd: bool
    kernel_filters: bool
    listen_only: bool


@dataclass(frozen=True)
class InputSource:
    """One observer input: a DBC signal and how to convert it."""

    message: str
    signal: str
    scale: float | None
    """Factor from the signal's value to the observer's unit; None: from the DBC unit."""
    timeout_ms: float | None
    """None: ``timeout_factor`` times the message's cycle time."""
    gain_nm_per_bar: float | None
    """Brake torque per bar of brake pressure; only for a pressure signal."""


@dataclass(frozen=True)
class E2EOverride:
    algorithm: str | None
    counter: str | None
    checksum: str | None


@dataclass(frozen=True)
class E2EConfig:
    algorithm: str
    counter_suffix: str
    checksum_suffix: str
    messages: dict[str, E2EOverride]


@dataclass(frozen=True)
class OutputMessage:
    message: str
    signals: dict[str, str]
    """Output field -> signal name in the message (only the mapped fields)."""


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


@dataclass(frozen=True)
class EstimatorSection:
    kind: EstimatorKind
    corner: str
    speed_sigma_mps: float
    wheel_sigma_radps: float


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
    loop: LoopConfig
    estimator: EstimatorSection
    vehicle: QuarterVehicleParams
    zenoh: ZenohConfig
    log: LogConfig
    source: str = "<defaults>"
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)
    """The merged TOML tables, for logging the effective configuration."""


def default_tables() -> dict[str, Any]:
    """The defaults as TOML tables."""
    text = resources.files(__package__).joinpath("default.toml").read_text(encoding="utf-8")
    return tomllib.loads(text)


def builtin_dbc_dir() -> Path:
    """Where the project's own DBC files are: the source tree, or the installed data files."""
    tree = Path(__file__).resolve().parents[1] / "dbc"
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

    def optional_number(self, name: str, lo: float = 0.0, lo_open: bool = True) -> float | None:
        if name not in self.data:
            self.seen.add(name)
            return None
        return self.number(name, lo=lo, lo_open=lo_open)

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
        scale=t.optional_number("scale"),
        timeout_ms=t.optional_number("timeout_ms"),
        gain_nm_per_bar=t.optional_number("gain_nm_per_bar"),
    )
    t.done()
    return src


def _output(t: _Table, allowed: tuple[str, ...]) -> OutputMessage | None:
    message = t.string("message")
    sig = t.table("signals")
    signals = {}
    for name in allowed:
        value = sig.raw(name, None)
        if value is None or value == "":
            continue
        if not isinstance(value, str):
            raise ConfigError(sig.key(name), f"must be a signal name, got {value!r}")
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
    )
    t.done()
    for name in ("prefix", "vehicle_id"):
        value = getattr(zc, name)
        if not value or any(c in value for c in "/*$?#"):
            raise ConfigError(t.key(name), f"must be one key chunk (no / * $ ? #), got {value!r}")
    return zc


def _vehicle(t: _Table) -> QuarterVehicleParams:
    base = paper_parameters()
    changes = {}
    for f in fields(QuarterVehicleParams):
        if f.name in t.data:
            changes[f.name] = t.number(f.name, lo=0.0)
    t.done()
    try:
        return base.with_changes(**changes)
    except ValueError as exc:
        raise ConfigError(t.path, str(exc)) from None


def from_tables(tables: dict[str, Any], base_dir: Path, source: str = "<tables>") -> ServiceConfig:
    """Validate merged TOML tables."""
    top = _Table(tables, "")
    b = top.table("bus")
    bus = BusConfig(
        interface=b.string("interface"),
        channel=b.string("channel"),
        bitrate=b.integer("bitrate", lo=0, hi=8_000_000),
        fd=b.boolean("fd"),
        kernel_filters=b.boolean("kernel_filters"),
        listen_only=b.boolean("listen_only"),
    )
    b.done()
    if not bus.interface:
        raise ConfigError("bus.interface", "must not be empty")
    dbc_files = _dbc_files(top.table("dbc"), base_dir)
    e = top.table("e2e")
    from .can.e2e import CHECKSUMS

    algos = tuple(CHECKSUMS)
    overrides = {}
    msgs = e.table("messages")
    for name in list(msgs.data):
        o = msgs.table(name)
        overrides[name] = E2EOverride(
            algorithm=o.string("algorithm", None, algos) if "algorithm" in o.data else None,
            counter=o.string("counter") if "counter" in o.data else None,
            checksum=o.string("checksum") if "checksum" in o.data else None,
        )
        o.done()
    msgs.done()
    e2e = E2EConfig(
        algorithm=e.string("algorithm", choices=algos),
        counter_suffix=e.string("counter_suffix"),
        checksum_suffix=e.string("checksum_suffix"),
        messages=overrides,
    )
    e.done()
    i = top.table("inputs")
    timeout_factor = i.number("timeout_factor", lo=1.0, hi=1000.0)
    inputs = {name: _input(i.table(name)) for name in INPUT_NAMES}
    i.done()
    o = top.table("outputs")
    estimate = _output(o.table("estimate"), ESTIMATE_FIELDS)
    status = _output(o.table("status"), STATUS_FIELDS)
    o.done()
    lp = top.table("loop")
    loop = LoopConfig(
        period_ms=lp.number("period_ms", lo=0.1, hi=100.0),
        publish_divisor=lp.integer("publish_divisor", lo=1, hi=10_000),
        status_period_ms=lp.number("status_period_ms", lo=0.0, hi=60_000.0),
        max_catch_up=lp.integer("max_catch_up", lo=0, hi=10_000),
        realtime_priority=lp.integer("realtime_priority", lo=0, hi=99),
        cpu_affinity=_cpus(lp),
        output_worker=lp.string("output_worker", choices=("process", "thread")),
    )
    lp.done()
    es = top.table("estimator")
    estimator = EstimatorSection(
        kind=EstimatorKind(es.string("kind", choices=tuple(k.value for k in EstimatorKind))),
        corner=es.string("corner", choices=CORNERS),
        speed_sigma_mps=es.number("speed_sigma_mps", lo=0.0, lo_open=True, hi=10.0),
        wheel_sigma_radps=es.number("wheel_sigma_radps", lo=0.0, lo_open=True, hi=10.0),
    )
    es.done()
    vehicle = _vehicle(top.table("vehicle"))
    zenoh = _zenoh(top.table("zenoh"))
    lg = top.table("log")
    log_cfg = LogConfig(
        enabled=lg.boolean("enabled"),
        directory=Path(lg.string("directory")).expanduser(),
        prefix=lg.string("prefix"),
        chunk_kib=lg.integer("chunk_kib", lo=1, hi=65536),
        flush_s=lg.number("flush_s", lo=0.01, hi=3600.0),
        rotate_mib=lg.number("rotate_mib", lo=0.01, hi=1e6),
        rotate_s=lg.number("rotate_s", lo=1.0, hi=1e7),
    )
    lg.done()
    top.done()
    return ServiceConfig(
        bus=bus,
        dbc_files=dbc_files,
        e2e=e2e,
        timeout_factor=timeout_factor,
        inputs=inputs,
        estimate=estimate,
        status=status,
        loop=loop,
        estimator=estimator,
        vehicle=vehicle,
        zenoh=zenoh,
        log=log_cfg,
        source=source,
        raw=tables,
    )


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
