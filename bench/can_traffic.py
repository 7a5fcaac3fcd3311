"""Unrelated CAN traffic at a fixed rate, sent in bursts with one system call each.

    python bench/can_traffic.py CHANNEL [--rate 2000] [--id 0x555] [--burst-ms 10]
                                [--seconds S]

The soak's background load. ``cangen -g 0.5`` sends 2000 frames/s as 2000 writes and
2000 sleeps: inside user-mode-linux, where every system call is a ptrace round trip of
~40-300 us (bench/uml_syscalls.py), that alone took most of the guest's one CPU and
left the service starved (a 2-minute soak at a 10 ms period missed 50 of 12,430
periods without it and 17-43% of them with it). Here every ``--burst-ms`` the frames
due are handed to the kernel in one ``sendmmsg`` (through ctypes: Python's socket
module has no sendmmsg), so the bus carries the same frames per second for 1/20 of
the system calls. Each frame's 8 data bytes are a little-endian running count, like
``cangen -D i``. On SIGINT or SIGTERM, or after ``--seconds``, prints one JSON line:
``{"sent": N, "enobufs": N}``.
"""

from __future__ import annotations

import argparse
import ctypes
import errno
import json
import os
import signal
import socket
import struct
import sys
import time

CAN_FRAME = struct.Struct("=IB3x8s")
"""struct can_frame: can_id, len, pad/res0/len8_dlc, data[8] (16 bytes)."""


class _Iovec(ctypes.Structure):
    _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]


class _Msghdr(ctypes.Structure):
    _fields_ = [
        ("name", ctypes.c_void_p),
        ("namelen", ctypes.c_uint32),
        ("iov", ctypes.POINTER(_Iovec)),
        ("iovlen", ctypes.c_size_t),
        ("control", ctypes.c_void_p),
        ("controllen", ctypes.c_size_t),
        ("flags", ctypes.c_int),
    ]


class _Mmsghdr(ctypes.Structure):
    _fields_ = [("hdr", _Msghdr), ("len", ctypes.c_uint)]


class BurstSender:
    """Up to ``capacity`` frames of one ID sent with one ``sendmmsg``."""

    def __init__(self, channel: str, can_id: int, capacity: int) -> None:
        self.sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        self.sock.bind((channel,))
        # The socket receives nothing: a full receive queue must not cost the guest.
        self.sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, b"")
        self.can_id = can_id
        self.buf = ctypes.create_string_buffer(CAN_FRAME.size * capacity)
        self.iov = (_Iovec * capacity)()
        self.msgs = (_Mmsghdr * capacity)()
        base = ctypes.addressof(self.buf)
        for k in range(capacity):
            self.iov[k].base = base + k * CAN_FRAME.size
            self.iov[k].len = CAN_FRAME.size
            self.msgs[k].hdr.iov = ctypes.pointer(self.iov[k])
            self.msgs[k].hdr.iovlen = 1
        self.libc = ctypes.CDLL(None, use_errno=True)
        self.count = 0
        self.enobufs = 0

    def send(self, n: int) -> int:
        """Send the next n frames of the running count; returns how many the kernel took."""
        for k in range(n):
            payload = (self.count + k).to_bytes(8, "little")
            CAN_FRAME.pack_into(self.buf, k * CAN_FRAME.size, self.can_id, 8, payload)
        sent = self.libc.sendmmsg(self.sock.fileno(), self.msgs, n, 0)
        if sent < 0:
            err = ctypes.get_errno()
            if err != errno.ENOBUFS:
                raise OSError(err, os.strerror(err))
            self.enobufs += 1
            sent = 0
        self.count += sent
        return int(sent)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("channel")
    ap.add_argument("--rate", type=float, default=2000.0, help="frames per second")
    ap.add_argument("--id", type=lambda s: int(s, 0), default=0x555)
    ap.add_argument("--burst-ms", type=float, default=10.0)
    ap.add_argument("--seconds", type=float, default=float("inf"))
    args = ap.parse_args()
    period = args.burst_ms * 1e-3
    per_burst = max(1, round(args.rate * period))
    sender = BurstSender(args.channel, args.id, per_burst)
    stop = False

    def on_signal(signum: int, frame: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    t0 = time.monotonic()
    due = 0  # frames due since t0 at the rate: a late wake-up sends the backlog
    while not stop:
        now = time.monotonic()
        if now - t0 >= args.seconds:
            break
        target = int((now - t0) * args.rate)
        while due < target and not stop:
            n = min(per_burst, target - due)
            due += n
            sender.send(n)
        time.sleep(max(0.0, t0 + (due + per_burst) / args.rate - time.monotonic()))
    print(json.dumps({"sent": sender.count, "enobufs": sender.enobufs}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
