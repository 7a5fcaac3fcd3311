"""A python-can bus that delivers a simulated ECU's frames at their send times, with no thread.

For measuring the service alone: the frames are encoded before the run (as
the ECU would send them) into a compact table, the receiver's kernel filters
are applied up front (as the kernel would), and `recv` hands out each frame
once its send time has passed, stamped with that time on the wall clock (as
SocketCAN stamps frames on arrival). Nothing else runs in the process, so the
figures are the service's own: no sender thread competes for the interpreter.

The ECU's clock may run ``skew`` fast against the receiver's (as two ECUs'
clocks do): the frames' arrival then sweeps through every phase of the
receiver's period instead of sitting at one. The table of one run of the ECU
is repeated for longer runs; each message's counter then jumps once per
repetition.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from .ecu import SimulatedEcu

UNRELATED_ID = 0x7F0
"""ID of the unrelated traffic a table may carry (not in the project's DBC)."""


def _matches(can_id: int, filters: list[dict[str, Any]] | None) -> bool:
    if not filters:
        return True
    return any((can_id & f["can_mask"]) == (f["can_id"] & f["can_mask"]) for f in filters)


@dataclass(frozen=True)
class FrameTable:
    """Frames of one ECU run: send time [s], ID, 8 data bytes each."""

    t_s: np.ndarray
    ids: np.ndarray
    data: np.ndarray
    span_s: float
    """Length of the run; the table repeats with this period."""
    offered_per_s: float
    """Frames per second the ECU sends before any filter."""

    def save(self, path: Path) -> None:
        np.savez(
            path,
            t_s=self.t_s,
            ids=self.ids,
            data=self.data,
            meta=np.array([self.span_s, self.offered_per_s]),
        )

    @classmethod
    def load(cls, path: Path) -> FrameTable:
        with np.load(path) as z:
            meta = z["meta"]
            return cls(z["t_s"], z["ids"], z["data"], float(meta[0]), float(meta[1]))


def frame_table(
    ecu: SimulatedEcu,
    can_filters: list[dict[str, Any]] | None = None,
    extra_frames_per_s: float = 0.0,
) -> FrameTable:
    """Encode every frame of an ECU run (counters advance), keeping those the filters pass.

    ``extra_frames_per_s`` adds unrelated traffic on `UNRELATED_ID`.
    """
    rows: list[tuple[float, int, bytes]] = []
    for t_s, _, name in ecu.schedule():
        msg = ecu.frame(name, t_s)
        rows.append((t_s, msg.arbitration_id, bytes(msg.data)))
    if extra_frames_per_s > 0:
        n = int(ecu.duration_s * extra_frames_per_s)
        rows += [(i / extra_frames_per_s, UNRELATED_ID, bytes(8)) for i in range(n)]
    rows.sort(key=lambda r: r[0])
    offered = len(rows) / ecu.duration_s
    kept = [r for r in rows if _matches(r[1], can_filters)]
    data = np.frombuffer(b"".join(r[2].ljust(8, b"\0") for r in kept), dtype=np.uint8)
    return FrameTable(
        np.array([r[0] for r in kept]),
        np.array([r[1] for r in kept], dtype=np.int64),
        data.reshape(-1, 8).copy(),
        float(ecu.duration_s) + 1e-3,
        offered,
    )


class ScheduledBus(can.BusABC):
    """A frame table released on the monotonic clock.

    Parameters
    ----------
    table : FrameTable
        The frames (already filtered for the receiver).
    skew : float
        How much faster the ECU's clock runs than the receiver's [-].
    """

    def __init__(
        self, table: FrameTable, skew: float = 0.0, keep_sent: bool = False, **kwargs: Any
    ) -> None:
        self.table = table
        self._t = (table.t_s * (1.0 - skew)).tolist()
        self._ids = table.ids.tolist()
        self._data = [bytes(row) for row in table.data]
        self._span = table.span_s * (1.0 - skew)
        self._i = 0
        self._rep = 0
        self._t0_ns = 0
        self._t0_wall = 0.0
        self.sent = 0
        self.keep_sent = keep_sent
        self.sent_frames: list[can.Message] = []
        """What the receiver sent, stamped on the wall clock (with ``keep_sent``)."""
        self.channel_info = "scheduled ECU frames"
        super().__init__(channel="scheduled", **kwargs)
        self.start()

    def start(self) -> None:
        """Restart the schedule now."""
        self._t0_ns = time.monotonic_ns()
        self._t0_wall = time.time()
        self._i = 0
        self._rep = 0

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._ids:
            return None, True
        now = (time.monotonic_ns() - self._t0_ns) * 1e-9
        t_due = self._t[self._i] + self._rep * self._span
        if t_due > now:
            if timeout:
                time.sleep(min(timeout, t_due - now))
            return None, True
        msg = can.Message(
            timestamp=self._t0_wall + t_due,
            arbitration_id=self._ids[self._i],
            is_extended_id=False,
            data=self._data[self._i],
        )
        self._i += 1
        if self._i == len(self._ids):
            self._i = 0
            self._rep += 1
        return msg, True

    @property
    def t0_wall(self) -> float:
        """Wall-clock time of the schedule's start [s]."""
        return self._t0_wall

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent += 1
        if self.keep_sent:
            msg.timestamp = time.time()
            self.sent_frames.append(msg)
