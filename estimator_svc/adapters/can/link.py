"""The service's link to the CAN bus: receive, send, and survive the bus going away.

`BusLink` owns the bus it opened (or borrows one it was handed) and keeps the counters
of the link: the bus lost and re-opened, frames sent, refused (ENOBUFS) and failed, and
frames of our own output IDs sent by another node (we then stop sending that ID). A
failed receive or a send that finds the link down closes an owned bus, which is opened
again with backoff; a borrowed bus is kept and retried. Nothing here blocks: receives
and sends use a zero timeout.
"""

from __future__ import annotations

import contextlib
import errno
import logging
from collections.abc import Callable, Iterator
from pathlib import Path

import can

log = logging.getLogger("estimator_svc")

REOPEN_BACKOFF_S = (0.05, 0.1, 0.2, 0.5)
"""Waits between attempts to re-open a lost bus (the last one repeats): the service is back
on the bus within 0.5 s of the link returning (an attempt is one failed system call)."""
IFF_UP = 0x1
LINK_ERRNOS = (errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF)
"""Send errors that mean the link itself is gone or down."""

Warn = Callable[[int, str, str], None]
"""How the link reports a problem: (monotonic time [ns], kind, message), rate-limited by kind
by the caller."""


def link_up(interface: str, channel: str) -> None:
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


class BusLink:
    """Receive and send on a bus that may fail and come back.

    Parameters
    ----------
    factory : callable
        Opens the bus (with every python-can argument explicit).
    interface, channel : str
        What the factory opens (for messages and the link-up check).
    own_ids : frozenset of (int, bool)
        (frame ID, extended) of the frames we send.
    listen_only : bool
        Send nothing.
    warn : callable
        Rate-limited warning sink, see `Warn`.
    bus : can.BusABC, optional
        A bus to borrow (the caller keeps ownership); opened by `open` otherwise.
    """

    def __init__(
        self,
        factory: Callable[[], can.BusABC],
        interface: str,
        channel: str,
        own_ids: frozenset[tuple[int, bool]],
        listen_only: bool,
        warn: Warn,
        bus: can.BusABC | None = None,
    ) -> None:
        self.factory = factory
        self.interface = interface
        self.channel = channel
        self.own_ids = own_ids
        self.listen_only = listen_only
        self.warn = warn
        self.bus = bus
        self.owns_bus = False
        """True once `open` has opened the bus itself (it is then shut down by `close`)."""
        self.lost = 0
        """Times the bus failed (interface down or deleted, socket error)."""
        self.reopened = 0
        self.sent = 0
        self.tx_errors = 0
        self.tx_dropped = 0
        """Frames the kernel refused to queue (ENOBUFS: the transmit queue is full)."""
        self.foreign_ids: dict[int, int] = {}
        """Output IDs another node was seen sending, with the count of its frames."""
        self._reopen_at_ns = 0
        self._reopen_attempt = 0

    def open(self) -> None:
        """Open the bus unless one was handed in."""
        if self.bus is None:
            self.bus = self.factory()
            self.owns_bus = True

    def close(self) -> None:
        """Shut down an owned bus."""
        if self.owns_bus and self.bus is not None:
            self.bus.shutdown()
            self.bus = None

    def receive(self, now_ns: int, max_frames: int) -> Iterator[can.Message]:
        """The frames the bus holds now, at most ``max_frames``; with no bus, try to re-open."""
        bus = self.bus
        if bus is None:
            self._maybe_reopen(now_ns)
            return
        for _ in range(max_frames):
            try:
                msg = bus.recv(timeout=0.0)
            except (can.CanError, OSError) as exc:
                self.lose(now_ns, exc)
                return
            if msg is None:
                return
            yield msg

    def foreign(self, msg: can.Message) -> bool:
        """Whether a received frame carries one of our output IDs (another node sends it:
        counted, and we stop sending that ID)."""
        if msg.is_error_frame or (msg.arbitration_id, msg.is_extended_id) not in self.own_ids:
            return False
        n = self.foreign_ids.get(msg.arbitration_id, 0)
        self.foreign_ids[msg.arbitration_id] = n + 1
        if n == 0:
            log.error(
                "another node sends 0x%X, one of our output IDs: we stop sending it",
                msg.arbitration_id,
            )
        return True

    def send(self, msg: can.Message, now_ns: int) -> bool:
        """Send without waiting; False (counted) if not sent."""
        if self.listen_only or self.bus is None or msg.arbitration_id in self.foreign_ids:
            return False
        try:
            self.bus.send(msg, timeout=0.0)
        except (can.CanError, OSError) as exc:
            self.tx_errors += 1
            code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
            if code == errno.ENOBUFS:
                self.tx_dropped += 1
                self.warn(now_ns, "tx", "transmit queue full (ENOBUFS): frame dropped")
            elif code in LINK_ERRNOS:
                self.lose(now_ns, exc)
            else:
                self.warn(now_ns, "tx", f"send failed: {exc}")
            return False
        self.sent += 1
        return True

    def lose(self, now_ns: int, exc: Exception) -> None:
        """The bus failed: close it and re-open it with backoff (a borrowed bus is kept and
        retried)."""
        self.lost += 1
        self.warn(now_ns, "bus", f"bus {self.channel} failed: {exc}; re-opening")
        if not self.owns_bus or self.bus is None:
            return
        with contextlib.suppress(Exception):
            self.bus.shutdown()
        self.bus = None
        self._reopen_attempt = 0
        self._reopen_at_ns = now_ns + int(REOPEN_BACKOFF_S[0] * 1e9)

    def _maybe_reopen(self, now_ns: int) -> None:
        if not self.owns_bus or now_ns < self._reopen_at_ns:
            return
        try:
            link_up(self.interface, self.channel)
            self.bus = self.factory()
        except (can.CanError, OSError, ValueError) as exc:
            self._reopen_attempt += 1
            wait = REOPEN_BACKOFF_S[min(self._reopen_attempt, len(REOPEN_BACKOFF_S) - 1)]
            self._reopen_at_ns = now_ns + int(wait * 1e9)
            self.warn(now_ns, "reopen", f"bus {self.channel} not back yet: {exc}")
            return
        self.reopened += 1
        log.info("bus %s re-opened", self.channel)

    def counters(self) -> dict[str, object]:
        """The link's counters, as the status and the summary report them."""
        return {
            "tx": {
                "sent": self.sent,
                "errors": self.tx_errors,
                "dropped_enobufs": self.tx_dropped,
                "foreign_ids": {f"0x{k:X}": n for k, n in self.foreign_ids.items()},
            },
            "bus": {"lost": self.lost, "reopened": self.reopened},
        }
