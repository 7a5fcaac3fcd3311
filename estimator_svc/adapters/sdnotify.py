"""The client half of systemd's notification protocol (``sd_notify``), in the standard library.

A unit with ``Type=notify`` starts its process with ``$NOTIFY_SOCKET`` naming a datagram
socket. Each message is one datagram of newline-separated ``KEY=value`` assignments:

* ``READY=1``: start-up is done (systemd then starts the units ordered after this one);
* ``STATUS=text``: one line that ``systemctl status`` shows;
* ``STOPPING=1``: the process has begun to shut down;
* ``WATCHDOG=1``: the process is alive; with ``WatchdogSec=`` set, systemd kills and
  (with ``Restart=on-failure``) restarts it when no ping comes within that time.

The address is an absolute path, or an abstract-namespace name written with a leading ``@``
(the kernel's leading NUL byte). systemd learns the sender from the kernel's
``SCM_CREDENTIALS``, so ``NotifyAccess=main`` accepts datagrams from any thread of the main
process.

Without ``$NOTIFY_SOCKET`` (a run from a shell, a test, a bench) every call does nothing.
Sending never blocks and never raises: the socket is non-blocking, and a failed send (systemd
gone, its queue full) is counted in `Notifier.errors` and dropped, so the control loop can
call `Notifier.watchdog` without guarding it.

`watchdog_period_s` reads ``$WATCHDOG_USEC`` and ``$WATCHDOG_PID`` the way libsystemd's
``sd_watchdog_enabled`` does; `WatchdogPinger` turns that period into pings from a loop that
runs much faster than the watchdog.
"""

from __future__ import annotations

import os
import re
import socket
from collections.abc import Mapping

NOTIFY_SOCKET_ENV = "NOTIFY_SOCKET"
WATCHDOG_USEC_ENV = "WATCHDOG_USEC"
WATCHDOG_PID_ENV = "WATCHDOG_PID"
US_PER_S = 1_000_000
NS_PER_S = 1_000_000_000
PING_FRACTION = 0.25
"""Pings per watchdog period: every quarter, so that one late ping is not yet a timeout."""

_KEY = re.compile(r"[A-Z][A-Z0-9_]*")
_WATCHDOG = b"WATCHDOG=1"


def socket_address(value: str | None) -> str | None:
    """The `socket.socket.sendto` address for a ``$NOTIFY_SOCKET`` value.

    Parameters
    ----------
    value : str or None
        An absolute path, or ``@name`` for an abstract-namespace socket.

    Returns
    -------
    str or None
        The path, or ``"\\0name"`` for an abstract name; None when the value is unset,
        empty or of a kind this client does not speak (a relative path, ``vsock:``).
    """
    if not value:
        return None
    if value.startswith("@"):
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    return None


def _line_value(value: object) -> str:
    # A newline inside a value would start a new assignment of the sender's choosing.
    return str(value).replace("\r", " ").replace("\n", " ")


def format_message(fields: Mapping[str, object]) -> bytes:
    """One notification datagram: ``KEY=value`` lines in the order given.

    Raises
    ------
    ValueError
        For a key that is not upper-case letters, digits and ``_`` (a programming error,
        unlike a failed send).
    """
    lines = []
    for key, value in fields.items():
        if not _KEY.fullmatch(key):
            raise ValueError(f"not a notification key: {key!r}")
        lines.append(f"{key}={_line_value(value)}")
    return "\n".join(lines).encode("utf-8")


class Notifier:
    """Sends state changes and watchdog pings to systemd; a no-op outside a notify unit.

    Parameters
    ----------
    address : str or None
        ``$NOTIFY_SOCKET``'s value (path or ``@abstract``); None or an unusable value turns
        every call into a no-op. `Notifier.from_environ` reads it from the environment.

    Attributes
    ----------
    sent : int
        Datagrams handed to the kernel.
    errors : int
        Sends (or the socket's creation) that failed; each failure is dropped.
    last_error : str or None
        The most recent failure, for a status line or a log.
    """

    def __init__(self, address: str | None) -> None:
        self.sent = 0
        self.errors = 0
        self.last_error: str | None = None
        self._address = socket_address(address)
        self._sock: socket.socket | None = None
        if address and self._address is None:
            self.last_error = f"unsupported {NOTIFY_SOCKET_ENV}={address!r}"
        if self._address is None:
            return
        try:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        except OSError as exc:
            self._fail(exc)
            self._address = None
            return
        sock.setblocking(False)
        self._sock = sock

    @classmethod
    def from_environ(cls, environ: Mapping[str, str] | None = None) -> Notifier:
        """A notifier for ``$NOTIFY_SOCKET`` in ``environ`` (default: `os.environ`)."""
        env = os.environ if environ is None else environ
        return cls(env.get(NOTIFY_SOCKET_ENV))

    @property
    def enabled(self) -> bool:
        """True when there is a socket to send to."""
        return self._sock is not None

    def send(self, datagram: bytes) -> bool:
        """Send one raw datagram; True if the kernel took it (False when disabled or failed)."""
        sock, address = self._sock, self._address
        if sock is None or address is None:
            return False
        try:
            sock.sendto(datagram, address)
        except OSError as exc:
            self._fail(exc)
            return False
        self.sent += 1
        return True

    def notify(self, message: str | None = None, /, **fields: object) -> bool:
        """Send ``message`` as given and/or ``KEY=value`` fields, as one datagram.

        ``notify(READY=1, STATUS="running")`` sends ``READY=1\\nSTATUS=running``;
        ``notify("READY=1")`` sends that text unchanged.
        """
        parts = [] if message is None else [message.encode("utf-8")]
        if fields:
            parts.append(format_message(fields))  # checked even when disabled: a bad key is a bug
        if not parts:
            return False
        return self.send(b"\n".join(parts))

    def ready(self, status: str | None = None) -> bool:
        """Start-up is complete (``READY=1``), with an optional status line."""
        if status is None:
            return self.notify(READY=1)
        return self.notify(READY=1, STATUS=status)

    def status(self, text: str) -> bool:
        """Set the line ``systemctl status`` shows (``STATUS=``)."""
        return self.notify(STATUS=text)

    def stopping(self, status: str | None = None) -> bool:
        """Shut-down has begun (``STOPPING=1``), with an optional status line."""
        if status is None:
            return self.notify(STOPPING=1)
        return self.notify(STOPPING=1, STATUS=status)

    def watchdog(self) -> bool:
        """Ping the watchdog (``WATCHDOG=1``); a single prepared ``sendto``."""
        return self.send(_WATCHDOG)

    def close(self) -> None:
        """Close the socket; later calls are no-ops."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _fail(self, exc: OSError) -> None:
        self.errors += 1
        self.last_error = f"{type(exc).__name__}: {exc.strerror or exc}"


def watchdog_period_s(
    environ: Mapping[str, str] | None = None, pid: int | None = None
) -> float | None:
    """The watchdog timeout systemd asks this process to honour, or None.

    Parameters
    ----------
    environ : Mapping, optional
        Environment to read (default: `os.environ`).
    pid : int, optional
        This process's id (default: `os.getpid`); ``$WATCHDOG_PID``, when set, must equal it,
        so that a child which inherited the variables does not take the watchdog as its own.

    Returns
    -------
    float or None
        ``$WATCHDOG_USEC`` in [s]; None when unset, not a positive integer, or meant for
        another process.
    """
    env = os.environ if environ is None else environ
    usec_text = env.get(WATCHDOG_USEC_ENV)
    if not usec_text:
        return None
    try:
        usec = int(usec_text)
    except ValueError:
        return None
    if usec <= 0:
        return None
    pid_text = env.get(WATCHDOG_PID_ENV)
    if pid_text:
        try:
            owner = int(pid_text)
        except ValueError:
            return None
        if owner != (os.getpid() if pid is None else pid):
            return None
    return usec / US_PER_S


class WatchdogPinger:
    """Pings from a fast loop, at a fraction of the watchdog timeout.

    Call `WatchdogPinger.maybe_ping` every period of the loop (only while the loop is
    healthy); it sends when the next ping is due and costs a comparison otherwise.

    Parameters
    ----------
    notifier : Notifier
        Where the pings go.
    period_s : float
        The watchdog timeout [s] (`watchdog_period_s`).
    fraction : float
        Ping interval as a fraction of ``period_s``, in (0, 1).
    """

    def __init__(
        self, notifier: Notifier, period_s: float, fraction: float = PING_FRACTION
    ) -> None:
        if not period_s > 0.0:
            raise ValueError(f"watchdog period must be > 0 s, got {period_s}")
        if not 0.0 < fraction < 1.0:
            raise ValueError(f"ping fraction must be in (0, 1), got {fraction}")
        self.notifier = notifier
        self.interval_ns = max(1, round(period_s * fraction * NS_PER_S))
        self._next_ns: int | None = None

    def maybe_ping(self, now_ns: int) -> bool:
        """Ping if due at ``now_ns`` (a monotonic clock [ns]); True when a ping was sent."""
        if self._next_ns is not None and now_ns < self._next_ns:
            return False
        # From now, not from the missed due time: after a stall, one ping, not a burst.
        self._next_ns = now_ns + self.interval_ns
        return self.notifier.watchdog()
