"""sd_notify client: exact datagrams on a real AF_UNIX socket, no-op mode, watchdog variables."""

from __future__ import annotations

import os
import socket
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from estimator_svc.adapters.sdnotify import (
    NOTIFY_SOCKET_ENV,
    Notifier,
    WatchdogPinger,
    socket_address,
    watchdog_period_s,
)

from .conftest import returns

RECV_TIMEOUT_S = 2.0
"""Only bounds a failing test: a datagram to a local socket is queued before sendto returns."""
UCRED = struct.Struct("3i")  # struct ucred: pid, uid, gid


def _receiver(address: str) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(RECV_TIMEOUT_S)
    return sock


@pytest.fixture
def listener(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    """A datagram socket bound at a path in tmp_path, as systemd's notify socket is."""
    path = str(tmp_path / "notify")
    sock = _receiver(path)
    yield sock, path
    sock.close()


def _pending(sock: socket.socket) -> list[bytes]:
    out = []
    sock.setblocking(False)
    try:
        while True:
            out.append(sock.recv(4096))
    except BlockingIOError:
        return out


def test_addresses() -> None:
    assert socket_address("/run/systemd/notify") == "/run/systemd/notify"
    assert socket_address("@estimator/notify") == "\0estimator/notify"
    assert socket_address(None) is None
    assert socket_address("") is None
    assert socket_address("run/notify") is None  # relative: not meaningful to systemd
    assert socket_address("vsock:2:1234") is None  # a newer systemd's VM transport


def test_exact_datagrams(listener: tuple[socket.socket, str]) -> None:
    sock, path = listener
    with Notifier.from_environ({NOTIFY_SOCKET_ENV: path}) as n:
        assert n.enabled
        assert n.ready()
        assert n.ready("bus can0 up")
        assert n.status("running: xi 0.80")
        assert n.watchdog()
        assert n.stopping()
        assert n.stopping("SIGTERM")
        assert n.notify(READY=1, STATUS="s", MAINPID=42)
        assert n.notify("EXTEND_TIMEOUT_USEC=5000000")
        assert n.notify("RELOADING=1", STATUS="reloading")
        got = [sock.recv(4096) for _ in range(9)]
        assert n.sent == 9 and n.errors == 0
    assert got == [
        b"READY=1",
        b"READY=1\nSTATUS=bus can0 up",
        b"STATUS=running: xi 0.80",
        b"WATCHDOG=1",
        b"STOPPING=1",
        b"STOPPING=1\nSTATUS=SIGTERM",
        b"READY=1\nSTATUS=s\nMAINPID=42",
        b"EXTEND_TIMEOUT_USEC=5000000",
        b"RELOADING=1\nSTATUS=reloading",
    ]
    assert _pending(sock) == []


def test_abstract_namespace() -> None:
    name = f"estimator-svc-test-{os.getpid()}-{time.monotonic_ns()}"
    sock = _receiver("\0" + name)
    try:
        n = Notifier(f"@{name}")
        assert n.ready("abstract")
        assert sock.recv(4096) == b"READY=1\nSTATUS=abstract"
        n.close()
    finally:
        sock.close()


def test_kernel_names_the_sender(listener: tuple[socket.socket, str]) -> None:
    """systemd's NotifyAccess=main matches the PID the kernel attaches (SCM_CREDENTIALS)."""
    sock, path = listener
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
    n = Notifier(path)
    assert n.watchdog()
    data, anc, _flags, _addr = sock.recvmsg(4096, socket.CMSG_SPACE(UCRED.size))
    assert data == b"WATCHDOG=1"
    creds = [c for c in anc if c[:2] == (socket.SOL_SOCKET, socket.SCM_CREDENTIALS)]
    assert len(creds) == 1
    assert UCRED.unpack(creds[0][2])[0] == os.getpid()
    n.close()


def test_status_cannot_inject_assignments(listener: tuple[socket.socket, str]) -> None:
    sock, path = listener
    n = Notifier(path)
    n.status("bad frame\nREADY=1\r\n")
    assert sock.recv(4096) == b"STATUS=bad frame READY=1  "
    with pytest.raises(ValueError, match="not a notification key"):
        n.notify(status="lower-case key")
    with pytest.raises(ValueError):
        n.notify(**{"READY=1\nSTATUS": "x"})
    assert not n.notify()  # nothing to say: nothing sent
    assert n.sent == 1
    n.close()


def test_no_op_without_notify_socket() -> None:
    n = Notifier.from_environ({})
    assert not n.enabled
    assert not any((n.ready("x"), n.status("x"), n.watchdog(), n.stopping(), n.send(b"READY=1")))
    assert (n.sent, n.errors, n.last_error) == (0, 0, None)
    with pytest.raises(ValueError):  # a bad key is caught outside systemd too
        n.notify(bad=1)


def test_unsupported_address_is_a_no_op_with_a_reason() -> None:
    n = Notifier("vsock:2:1234")
    assert not n.enabled and not n.ready()
    assert n.errors == 0 and "vsock:2:1234" in (n.last_error or "")


def test_send_errors_are_counted_not_raised(tmp_path: Path) -> None:
    n = Notifier(str(tmp_path / "nobody-listens"))
    assert n.enabled
    assert not n.ready()
    assert not n.watchdog()
    assert (n.sent, n.errors) == (0, 2)
    assert n.last_error is not None and "FileNotFoundError" in n.last_error
    n.close()
    assert not n.enabled and not n.watchdog() and n.errors == 2


def test_full_queue_does_not_block(listener: tuple[socket.socket, str]) -> None:
    """systemd not reading (hung, or busy): pings fail fast instead of stalling the loop."""
    sock, path = listener
    n = Notifier(path)
    pings = 2000  # far beyond the queue of an unread datagram socket

    def ping() -> None:
        for _ in range(pings):
            n.watchdog()

    returns(ping)  # nothing reads the socket: a blocking send would never return
    assert n.errors > 0 and n.sent + n.errors == pings
    assert n.last_error is not None and "BlockingIOError" in n.last_error
    assert len(_pending(sock)) == n.sent
    n.close()


@pytest.mark.parametrize(
    ("env", "expected_s"),
    [
        ({}, None),
        ({"WATCHDOG_USEC": "2000000"}, 2.0),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1234"}, 2.0),
        ({"WATCHDOG_USEC": "500", "WATCHDOG_PID": "1234"}, 0.0005),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "4321"}, None),  # another process's
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "12x"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "-5"}, None),
        ({"WATCHDOG_USEC": "2s"}, None),
        ({"WATCHDOG_USEC": ""}, None),
        ({"WATCHDOG_PID": "1234"}, None),
    ],
)
def test_watchdog_environment(env: dict[str, str], expected_s: float | None) -> None:
    assert watchdog_period_s(env, pid=1234) == expected_s


def test_watchdog_pid_defaults_to_this_process() -> None:
    mine = {"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())}
    assert watchdog_period_s(mine) == 3.0
    other = {"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid() + 1)}
    assert watchdog_period_s(other) is None


def test_pinger_pings_at_a_quarter_period(listener: tuple[socket.socket, str]) -> None:
    sock, path = listener
    n = Notifier(path)
    pinger = WatchdogPinger(n, period_s=2.0)
    assert pinger.interval_ns == 500_000_000
    ms = 1_000_000
    t0 = 10_000 * ms
    # A 1 kHz loop for 1.2 s: pings at 0, 0.5 s and 1.0 s only.
    sent_at = [k for k in range(1200) if pinger.maybe_ping(t0 + k * ms)]
    assert sent_at == [0, 500, 1000]
    # A 3 s stall: one ping when the loop comes back, none to catch up.
    assert pinger.maybe_ping(t0 + 4200 * ms)
    assert not pinger.maybe_ping(t0 + 4201 * ms)
    assert _pending(sock) == [b"WATCHDOG=1"] * 4
    n.close()


def test_pinger_rejects_bad_periods() -> None:
    n = Notifier(None)
    with pytest.raises(ValueError):
        WatchdogPinger(n, period_s=0.0)
    with pytest.raises(ValueError):
        WatchdogPinger(n, period_s=2.0, fraction=1.0)
