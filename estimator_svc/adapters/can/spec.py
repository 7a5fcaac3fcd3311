"""What the CAN adapter needs to know from the configuration, as plain values.

The runtime's configuration builds a `CanSpec` from its tables; the mapping
(`mapping.resolve`) checks it against the DBC. Nothing here reads a file or a
table: keys in error messages are the configuration keys the values came from.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path


class Measured(enum.Enum):
    """The physical quantity an input carries, in the observer's unit."""

    SPEED = "speed"
    """A linear speed [m/s] (the vehicle speed)."""
    WHEEL_SPEED = "wheel speed"
    """A wheel's angular speed [rad/s]; a circumferential speed is divided by the radius."""
    TORQUE = "torque"
    """A torque [N m]; for a brake, a pressure times its configured gain."""
    ACCELERATION = "acceleration"
    """A linear acceleration [m/s^2]."""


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
class InputSpec:
    """An input the service needs: its configuration key, quantity and signal."""

    name: str
    """The input's name, its table under ``[inputs]``."""
    measured: Measured
    source: InputSource
    radius_m: float = 0.0
    """Rolling radius of a wheel-speed input [m] (surface speed = radius x angular speed)."""
    sigma: float = 0.0
    """Declared noise of the input in its unit (the gradient check's allowance)."""
    pressure_ok: bool = False
    """Whether the signal may be a pressure (a brake), converted with ``gain_nm_per_bar``."""


@dataclass(frozen=True)
class E2EOverride:
    """Counter, checksum or algorithm of one message, where the suffixes do not find them."""

    algorithm: str | None
    counter: str | None
    checksum: str | None
    protected: tuple[str, ...] | None = None
    """The signals a signal-sum checksum covers."""


@dataclass(frozen=True)
class E2EConfig:
    """How counters and checksums are found and computed (``[e2e]``)."""

    algorithm: str
    counter_suffix: str
    checksum_suffix: str
    messages: dict[str, E2EOverride]


@dataclass(frozen=True)
class OutputMessage:
    """An output message and the signals of its mapped fields."""

    message: str
    signals: dict[str, str]
    """Output field -> signal name in the message (only the mapped fields)."""


@dataclass(frozen=True)
class PlausibilityConfig:
    """Limits of the receive path's plausibility checks (``[plausibility]``)."""

    max_wheel_accel_radps2: float
    """Largest wheel angular acceleration a new sample may imply [rad/s^2]."""
    speed_margin_mps: float
    speed_margin_fraction: float
    """A wheel's surface speed r |w| may exceed the vehicle speed |v| by
    max(``speed_margin_mps``, ``speed_margin_fraction`` |v|) [m/s, -]."""
    stuck_frames: int
    """Equal raw speed readings in a row that make a moving signal stuck; 0: off."""
    standstill_mps: float
    """Surface speed below which a constant reading is standstill, not stuck [m/s]."""


@dataclass(frozen=True)
class CanSpec:
    """Everything the CAN mapping is resolved from."""

    dbc_files: tuple[Path, ...]
    e2e: E2EConfig
    timeout_factor: float
    """A message times out after this many cycle times, unless its input sets timeout_ms."""
    inputs: tuple[InputSpec, ...]
    estimate: OutputMessage | None
    status: OutputMessage | None
    plausibility: PlausibilityConfig
    vehicle: OutputMessage | None = None
    ground_speed: OutputMessage | None = None
    vehicle_speed: str = "vehicle_speed"
    """The input the wheel speeds' surface speeds are compared with (mismatch check)."""
