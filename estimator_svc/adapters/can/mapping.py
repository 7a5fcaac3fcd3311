"""Resolve the configuration against the DBC: which frames carry which inputs, and how.

Nothing here knows the project's own message names: every name comes from
the configuration and is looked up in the loaded databases, and every
mismatch (a missing message or signal, an unknown unit, a checksum that is
not a whole byte) is a `ConfigError` that names the configuration key.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage
from cantools.database.can import Signal as DbcSignal

from estimator_svc.errors import ConfigError

from . import e2e, units
from .spec import CanSpec, E2EConfig, InputSource, InputSpec, Measured, PlausibilityConfig

CYCLE_TIME_ATTRIBUTE = "GenMsgCycleTime"
MAX_TIMEOUT_S = 60.0
"""Longest input timeout: an input older than a minute is no input (``inputs.*.timeout_ms``
has the same limit)."""
INVALID_VALUE_ATTRIBUTE = "GenSigInvalidValue"
UNAVAILABLE = re.compile(
    r"fault|faulty|invalid|unknown|no.?data|not.?avail|signal.?not|\bsna\b|error|initiali[sz]",
    re.IGNORECASE,
)
"""Names a DBC's value table gives the raw codes that carry no value (Ford's ``Fault``,
``Unknown``, ``NoDataExists``; ``SNA``, ``Invalid``, ``Init`` elsewhere)."""
FALLBACK_CYCLE_S = 0.01
"""Cycle time assumed for a message whose DBC gives none [s]."""


@dataclass(frozen=True)
class Protection:
    """Where a message's counter and checksum are and how the checksum is computed."""

    counter: str | None
    counter_bits: int
    checksum: str | None
    checksum_byte: int
    checksum_fn: e2e.ChecksumFn | None
    algorithm: str
    protected: tuple[str, ...] = ()
    """The signals a signal-sum checksum covers (empty for the byte algorithms)."""


@dataclass(frozen=True)
class SignalCheck:
    """A mapped signal's raw invalid value and physical range, from the DBC."""

    name: str
    scale: float
    offset: float
    invalid_raw: int | None
    """The DBC's ``GenSigInvalidValue`` (None: none given)."""
    minimum: float | None
    maximum: float | None
    unavailable_raw: frozenset[int] = frozenset()
    """Raw codes the signal's value table names as no value (a fault, no data, unknown)."""

    def physical(self, raw: float) -> float:
        return raw * self.scale + self.offset

    def in_range(self, value: float) -> bool:
        # Half a resolution step of tolerance: the range is given in physical units
        # and the largest raw value may round just past it.
        tol = 0.5 * abs(self.scale)
        if self.minimum is not None and value < self.minimum - tol:
            return False
        return not (self.maximum is not None and value > self.maximum + tol)


@dataclass(frozen=True)
class Binding:
    """One observer input: the signal carrying it and the factor to the observer's unit."""

    name: str
    message: str
    signal: SignalCheck
    factor: float
    unit: str
    """The DBC's unit string (for messages)."""
    measured: Measured
    radius_m: float = 0.0
    """Surface speed per unit of the value [m] (1 for a vehicle speed, the rolling radius for
    a wheel speed, 0 for anything else: no stuck or mismatch check)."""
    step_tolerance: float = 0.0
    """Allowed on top of the gradient bound per sample, for a wheel speed: noise and
    quantisation [rad/s]."""


@dataclass(frozen=True)
class RxMessage:
    """A received message with its checks."""

    db: DbcMessage
    frame_id: int
    is_extended: bool
    length: int
    cycle_s: float
    timeout_s: float
    protection: Protection
    bindings: tuple[Binding, ...]


@dataclass(frozen=True)
class TxMessage:
    """A transmitted message: output field -> signal, with its protection and cycle time."""

    db: DbcMessage
    frame_id: int
    is_extended: bool
    length: int
    cycle_s: float | None
    protection: Protection
    fields: dict[str, str]
    signals: dict[str, DbcSignal]


GRADIENT_NOISE_SIGMAS = 6.0
"""Standard deviations of the difference of two noisy wheel samples allowed beyond the
acceleration bound (a false rejection about once in 5e8 samples of Gaussian noise)."""
GRADIENT_QUANT_STEPS = 2.0
"""Quantisation steps of the wheel speed signal allowed beyond the acceleration bound (each of
the two samples may be rounded by up to one step)."""


@dataclass(frozen=True)
class Mapping:
    """Everything the receive and transmit paths need from the DBC."""

    db: Database
    rx: dict[tuple[int, bool], RxMessage]
    inputs: dict[str, Binding]
    input_message: dict[str, RxMessage]
    estimate: TxMessage | None
    status: TxMessage | None
    plausibility: PlausibilityConfig
    vehicle_speed: str | None
    """The input the wheel speeds are compared with (None: no wheel-against-vehicle check)."""
    vehicle: TxMessage | None = None
    """The car's friction per axle and the lowest."""
    ground_speed: TxMessage | None = None

    def output_ids(self) -> frozenset[tuple[int, bool]]:
        """(frame ID, extended) of the frames the service sends."""
        outputs = (self.estimate, self.status, self.vehicle, self.ground_speed)
        return frozenset((m.frame_id, m.is_extended) for m in outputs if m is not None)

    def can_filters(self, outputs: bool = False) -> list[dict[str, int | bool]]:
        """Kernel filters that pass exactly the mapped input frames, and with ``outputs`` the
        service's own output IDs too (sent by anyone else, the service must see them)."""
        ids = set(self.rx) | (self.output_ids() if outputs else set())
        return [
            {
                "can_id": fid,
                "can_mask": 0x1FFFFFFF if ext else 0x7FF,
                "extended": ext,
            }
            for (fid, ext) in sorted(ids)
        ]


class _Collect(logging.Handler):
    """Keeps the messages of the records it is handed."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


@contextlib.contextmanager
def _cantools_warnings() -> Iterator[list[str]]:
    """Collect cantools' warnings instead of letting them reach stderr or the log."""
    logger = logging.getLogger("cantools")
    handler = _Collect()
    propagate, level = logger.propagate, logger.level
    logger.addHandler(handler)
    logger.propagate = False
    # Whatever the process logs at (-q, --log-level error): the warnings are the check.
    logger.setLevel(logging.WARNING)
    try:
        yield handler.messages
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate
        logger.setLevel(level)


def load_databases(paths: tuple[Path, ...]) -> Database:
    """Load DBC files strictly and merge them into one database.

    A warning of cantools while loading (such as two messages with one frame ID, which it
    resolves by dropping one) refuses the file, like its errors.
    """
    db = Database(strict=True)
    for path in paths:
        with _cantools_warnings() as warned:
            try:
                part = cantools.database.load_file(str(path), strict=True)
            except Exception as exc:  # cantools raises several types for a bad file
                raise ConfigError("dbc.files", f"cannot load {path}: {exc}") from None
        if warned:
            raise ConfigError("dbc.files", f"cannot load {path}: {warned[0]}")
        if not isinstance(part, Database):
            raise ConfigError("dbc.files", f"{path} is not a CAN database")
        for msg in part.messages:
            for other in db.messages:
                if (
                    other.frame_id == msg.frame_id
                    and other.is_extended_frame == msg.is_extended_frame
                ):
                    raise ConfigError(
                        "dbc.files",
                        f"frame 0x{msg.frame_id:X} is defined twice ({other.name}, {msg.name})",
                    )
        db.messages.extend(part.messages)
    db.refresh()
    return db


def attribute(obj: DbcMessage | DbcSignal, name: str) -> float | None:
    data = getattr(obj, "dbc", None)
    if data is None or name not in data.attributes:
        return None
    return float(data.attributes[name].value)


def cycle_time_s(msg: DbcMessage) -> float | None:
    """The message's GenMsgCycleTime [s], None if absent or zero."""
    ms = msg.cycle_time if msg.cycle_time else attribute(msg, CYCLE_TIME_ATTRIBUTE)
    return float(ms) * 1e-3 if ms else None


def _message(db: Database, name: str, key: str) -> DbcMessage:
    try:
        return db.get_message_by_name(name)
    except KeyError:
        close = [m.name for m in db.messages if m.name.lower() == name.lower()]
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise ConfigError(key, f"message {name!r} is not in the DBC{hint}") from None


def _signal(msg: DbcMessage, name: str, key: str) -> DbcSignal:
    for sig in msg.signals:
        if sig.name == name:
            return sig
    known = ", ".join(s.name for s in msg.signals)
    raise ConfigError(key, f"signal {name!r} is not in message {msg.name} (it has: {known})")


def _check_of(sig: DbcSignal) -> SignalCheck:
    invalid = attribute(sig, INVALID_VALUE_ATTRIBUTE)
    # A DBC range of [0|0] means "no range given".
    lo, hi = sig.minimum, sig.maximum
    if lo is not None and hi is not None and lo == hi == 0:
        lo = hi = None
    return SignalCheck(
        name=sig.name,
        scale=float(sig.scale),
        offset=float(sig.offset),
        invalid_raw=None if invalid is None else int(invalid),
        unavailable_raw=frozenset(
            int(raw) for raw, label in (sig.choices or {}).items() if UNAVAILABLE.search(str(label))
        ),
        minimum=None if lo is None else float(lo),
        maximum=None if hi is None else float(hi),
    )


def _byte_of(sig: DbcSignal, key: str) -> int:
    aligned = sig.start % 8 == (0 if sig.byte_order == "little_endian" else 7)
    if sig.length != 8 or not aligned:
        raise ConfigError(key, f"checksum signal {sig.name} must be 8 bits on a byte boundary")
    return sig.start // 8


def _find_suffix(msg: DbcMessage, suffix: str) -> str | None:
    found = [s.name for s in msg.signals if suffix and s.name.endswith(suffix)]
    if len(found) > 1:
        raise ConfigError(
            f"e2e.messages.{msg.name}",
            f"several signals end with {suffix!r} ({', '.join(found)}); name one",
        )
    return found[0] if found else None


def protection_of(msg: DbcMessage, cfg: E2EConfig) -> Protection:
    """The counter and checksum of a message, by configured name or by suffix."""
    override = cfg.messages.get(msg.name)
    key = f"e2e.messages.{msg.name}"
    algorithm = override.algorithm if override and override.algorithm else cfg.algorithm
    counter = override.counter if override and override.counter else None
    checksum = override.checksum if override and override.checksum else None
    if counter is None:
        counter = _find_suffix(msg, cfg.counter_suffix)
    if checksum is None and algorithm != "none":
        checksum = _find_suffix(msg, cfg.checksum_suffix)
    counter_bits = _signal(msg, counter, f"{key}.counter").length if counter else 0
    fn = e2e.CHECKSUMS[algorithm]
    byte = -1
    if algorithm == e2e.SIGNAL_SUM:
        protected = override.protected if override and override.protected else ()
        if checksum is None or not protected:
            raise ConfigError(
                f"{key}.protected",
                "a signal-sum checksum needs its checksum signal and the protected signals",
            )
        for name in protected:
            _signal(msg, name, f"{key}.protected")
        _signal(msg, checksum, f"{key}.checksum")
        return Protection(counter, counter_bits, checksum, byte, None, algorithm, protected)
    if checksum is not None and fn is not None:
        byte = _byte_of(_signal(msg, checksum, f"{key}.checksum"), f"{key}.checksum")
    else:
        checksum, fn = None, None
    return Protection(counter, counter_bits, checksum, byte, fn, algorithm)


def _binding(inp: InputSpec, msg: DbcMessage) -> Binding:
    name, src = inp.name, inp.source
    key = f"inputs.{name}"
    sig = _signal(msg, src.signal, f"{key}.signal")
    unit = sig.unit or ""
    if src.gain_nm_per_bar is not None and not inp.pressure_ok:
        raise ConfigError(f"{key}.gain_nm_per_bar", "only applies to a brake input")
    if src.scale is not None:
        # A factor given by hand replaces the unit lookup (DBCs often leave units empty).
        factor = src.scale * (src.gain_nm_per_bar or 1.0)
    else:
        factor = _unit_factor(inp, unit, msg, sig, key)
    if not (math.isfinite(factor) and factor != 0.0) or float(sig.scale) == 0.0:
        raise ConfigError(
            f"{key}.scale" if src.scale is not None else f"{key}.signal",
            f"{msg.name}.{sig.name} reads as 0 whatever it carries (signal factor "
            f"{float(sig.scale):g}, factor to the observer's unit {factor:g})",
        )
    check = _check_of(sig)
    radius = {Measured.SPEED: 1.0, Measured.WHEEL_SPEED: inp.radius_m}.get(inp.measured, 0.0)
    tolerance = 0.0
    if inp.measured is Measured.WHEEL_SPEED:
        quantum = abs(check.scale * factor)
        noise = GRADIENT_NOISE_SIGMAS * math.sqrt(2.0) * inp.sigma
        tolerance = noise + GRADIENT_QUANT_STEPS * quantum
    return Binding(name, msg.name, check, factor, unit, inp.measured, radius, tolerance)


def _unit_factor(inp: InputSpec, unit: str, msg: DbcMessage, sig: DbcSignal, key: str) -> float:
    """The factor from the DBC unit to the observer's unit of the input's quantity."""
    try:
        if inp.measured is Measured.SPEED:
            return units.factor(unit, units.Quantity.LINEAR_SPEED)
        if inp.measured is Measured.WHEEL_SPEED:
            quantity = units.classify_speed(unit)
            if quantity is units.Quantity.ANGULAR_SPEED:
                return units.factor(unit, quantity)
            if quantity is units.Quantity.LINEAR_SPEED:
                # A wheel's circumferential speed: divide by the rolling radius.
                return units.factor(unit, quantity) / inp.radius_m
            raise units.UnitError(
                f"unit {unit!r} is neither an angular speed "
                f"({', '.join(units.known_units(units.Quantity.ANGULAR_SPEED))}) "
                f"nor a linear speed "
                f"({', '.join(units.known_units(units.Quantity.LINEAR_SPEED))})"
            )
        if inp.measured is Measured.ACCELERATION:
            return units.factor(unit, units.Quantity.ACCELERATION)
        if not inp.pressure_ok:
            return units.factor(unit, units.Quantity.TORQUE)
        return _brake_factor(unit, inp.source, key)
    except units.UnitError as exc:
        raise ConfigError(
            f"{key}.signal", f"{msg.name}.{sig.name}: {exc}; set {key}.scale to convert by hand"
        ) from None


def _brake_factor(unit: str, src: InputSource, key: str) -> float:
    key_unit = units.normalise(unit)
    if key_unit in units.known_units(units.Quantity.PRESSURE):
        if src.gain_nm_per_bar is None:
            raise ConfigError(
                f"{key}.gain_nm_per_bar",
                f"the brake signal is a pressure ({unit}); give the torque per bar",
            )
        return units.factor(unit, units.Quantity.PRESSURE) * src.gain_nm_per_bar
    if src.gain_nm_per_bar is not None:
        raise ConfigError(
            f"{key}.gain_nm_per_bar", f"the brake signal is not a pressure (unit {unit!r})"
        )
    return units.factor(unit, units.Quantity.TORQUE)


def tx_message(
    db: Database, name: str, cfg: E2EConfig, fields: dict[str, str] | None = None, key: str = ""
) -> TxMessage:
    """A message to transmit; ``fields`` maps field names to signals (default: every signal by
    its own name)."""
    msg = _message(db, name, f"{key}.message" if key else "message")
    protection = protection_of(msg, cfg)
    if fields is None:
        fields = {s.name: s.name for s in msg.signals}
    else:
        for field, sig in fields.items():
            if sig in (protection.counter, protection.checksum):
                # The encoder writes these itself: a field there would be overwritten.
                raise ConfigError(
                    f"{key}.signals.{field}", f"{sig} is the message's counter or checksum"
                )
    sigs = {field: _signal(msg, sig, f"{key}.signals.{field}") for field, sig in fields.items()}
    return TxMessage(
        db=msg,
        frame_id=msg.frame_id,
        is_extended=msg.is_extended_frame,
        length=msg.length,
        cycle_s=cycle_time_s(msg),
        protection=protection,
        fields=dict(fields),
        signals=sigs,
    )


def resolve(spec: CanSpec, db: Database | None = None) -> Mapping:
    """Build the mapping of a configuration (loading its DBC files unless ``db`` is given)."""
    if db is None:
        db = load_databases(spec.dbc_files)
    for name in spec.e2e.messages:
        _message(db, name, f"e2e.messages.{name}")
    by_message: dict[str, list[Binding]] = {}
    timeouts: dict[str, float] = {}
    inputs: dict[str, Binding] = {}
    for inp in spec.inputs:
        src = inp.source
        key = f"inputs.{inp.name}"
        msg = _message(db, src.message, f"{key}.signal")
        b = _binding(inp, msg)
        same = (b.message, b.signal.name)
        twin = next((o for o in inputs.values() if (o.message, o.signal.name) == same), None)
        if twin is not None:
            raise ConfigError(
                f"{key}.signal", f"{b.message}.{b.signal.name} is already inputs.{twin.name}"
            )
        inputs[inp.name] = b
        by_message.setdefault(msg.name, []).append(b)
        dbc_cycle = cycle_time_s(msg)
        if src.timeout_ms is not None and dbc_cycle and src.timeout_ms * 1e-3 < dbc_cycle:
            # Such an input would time out between two frames sent on time.
            raise ConfigError(
                f"{key}.timeout_ms",
                f"must be at least the cycle time of {msg.name} ({dbc_cycle * 1e3:g} ms), "
                f"got {src.timeout_ms:g}",
            )
        cycle = dbc_cycle or FALLBACK_CYCLE_S
        timeout = src.timeout_ms * 1e-3 if src.timeout_ms else spec.timeout_factor * cycle
        if timeout > MAX_TIMEOUT_S:
            raise ConfigError(
                f"{key}.timeout_ms",
                f"{msg.name}'s {CYCLE_TIME_ATTRIBUTE} of {cycle * 1e3:g} ms gives a timeout of "
                f"{timeout:g} s, beyond {MAX_TIMEOUT_S:g} s: set {key}.timeout_ms",
            )
        timeouts[msg.name] = min(timeouts.get(msg.name, math.inf), timeout)
    rx: dict[tuple[int, bool], RxMessage] = {}
    input_message = {}
    for name, bindings in by_message.items():
        msg = db.get_message_by_name(name)
        cycle = cycle_time_s(msg) or FALLBACK_CYCLE_S
        r = RxMessage(
            db=msg,
            frame_id=msg.frame_id,
            is_extended=msg.is_extended_frame,
            length=msg.length,
            cycle_s=cycle,
            timeout_s=timeouts[name],
            protection=protection_of(msg, spec.e2e),
            bindings=tuple(bindings),
        )
        rx[(msg.frame_id, msg.is_extended_frame)] = r
        for b in bindings:
            input_message[b.name] = r
    estimate = status = None
    if spec.estimate is not None:
        estimate = tx_message(
            db, spec.estimate.message, spec.e2e, spec.estimate.signals, "outputs.estimate"
        )
    if spec.status is not None:
        status = tx_message(
            db, spec.status.message, spec.e2e, spec.status.signals, "outputs.status"
        )
    vehicle = ground = None
    if spec.vehicle is not None:
        vehicle = tx_message(
            db, spec.vehicle.message, spec.e2e, spec.vehicle.signals, "outputs.vehicle"
        )
    if spec.ground_speed is not None:
        ground = tx_message(
            db,
            spec.ground_speed.message,
            spec.e2e,
            spec.ground_speed.signals,
            "outputs.ground_speed",
        )
    outs = (("estimate", estimate), ("status", status), ("vehicle", vehicle))
    for which, tx in (*outs, ("ground_speed", ground)):
        if tx is not None and (tx.frame_id, tx.is_extended) in rx:
            raise ConfigError(
                f"outputs.{which}.message", f"{tx.db.name} is also mapped as an input"
            )
    speed = spec.vehicle_speed if spec.vehicle_speed in inputs else None
    return Mapping(
        db, rx, inputs, input_message, estimate, status, spec.plausibility, speed, vehicle, ground
    )
