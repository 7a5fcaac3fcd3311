"""Counters of the receive path."""

from __future__ import annotations

from dataclasses import dataclass, fields


@dataclass
class RxStats:
    """Counters of the receive path (monotonically increasing)."""

    frames: int = 0
    accepted: int = 0
    bad_length: int = 0
    bad_checksum: int = 0
    repeated_counter: int = 0
    stale_counter: int = 0
    """Frames whose counter went backwards (a replayed or reordered frame)."""
    lost_frames: int = 0
    """Frames missing according to counter gaps."""
    decode_errors: int = 0
    invalid_values: int = 0
    out_of_range: int = 0
    remote_frames: int = 0
    unknown_ids: int = 0
    error_frames: int = 0
    bus_off: int = 0
    timeouts: int = 0
    """Transitions of a message from received to timed out."""
    non_finite: int = 0
    implausible_gradient: int = 0
    """Wheel speed samples dropped for implying an impossible angular acceleration."""
    speed_mismatch: int = 0
    """Episodes of a wheel's surface speed exceeding the vehicle speed beyond the margin."""
    stuck: int = 0
    """Episodes of a moving speed signal repeating one raw value ``stuck_frames`` times."""

    @property
    def bad_frames(self) -> int:
        """Frames of mapped messages that were dropped or carried an unusable value."""
        return (
            self.bad_length
            + self.bad_checksum
            + self.repeated_counter
            + self.stale_counter
            + self.decode_errors
            + self.invalid_values
            + self.out_of_range
            + self.remote_frames
            + self.non_finite
            + self.implausible_gradient
        )

    def as_dict(self) -> dict[str, int]:
        out = {f.name: int(getattr(self, f.name)) for f in fields(self)}
        out["bad_frames"] = self.bad_frames
        return out
