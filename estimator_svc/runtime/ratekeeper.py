"""Fixed-period timing on absolute monotonic deadlines (openpilot's Ratekeeper, in spirit).

Deadlines are ``t0 + k * period`` on ``time.monotonic_ns``, so lateness never
accumulates. A wake-up later than a whole period counts the periods it
missed as overruns and skips their deadlines; the caller learns how many
periods passed so it can advance its model time by all of them.

Lateness (wake-up time minus deadline) is kept in a ring buffer for
percentiles, with the running maximum and count over the whole run.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

PR_SET_TIMERSLACK = 29
LATENESS_WINDOW = 1 << 16
"""Wake-ups kept for the lateness percentiles (about a minute at 1 kHz)."""


def set_timer_slack_ns(slack_ns: int = 1) -> bool:
    """Lower this thread's timer slack (Linux's default of 50 us delays every sleep)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return int(libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def set_realtime(priority: int, cpus: tuple[int, ...] = ()) -> list[str]:
    """Ask for SCHED_FIFO at ``priority`` (0: leave the policy) and pin to ``cpus``.

    Returns the problems met, as messages; a gateway without the rights runs
    on, slower.
    """
    problems = []
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
        except OSError as exc:
            problems.append(f"CPU affinity {list(cpus)} refused: {exc.strerror}")
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as exc:
            problems.append(f"SCHED_FIFO {priority} refused: {getattr(exc, 'strerror', exc)}")
    return problems


@dataclass(frozen=True)
class Tick:
    """One wake-up of the loop."""

    index: int
    """Index of the period this wake-up serves (skipped periods included)."""
    now_ns: int
    lateness_ns: int
    """Wake-up time minus the deadline it slept for (the first missed one after an overrun)."""
    periods: int
    """Periods since the previous wake-up: 1, or more after an overrun."""


class Ratekeeper:
    """Sleeps to absolute deadlines and keeps timing statistics."""

    def __init__(
        self,
        period_s: float,
        clock: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.period_ns = int(round(period_s * 1e9))
        if self.period_ns <= 0:
            raise ValueError(f"period must be > 0, got {period_s}")
        self._clock = clock
        self._sleep = sleep
        self.t0_ns: int | None = None
        self.index = -1
        self.overruns = 0
        self.wakeups = 0
        self.max_lateness_ns = 0
        # Filled now so its pages are resident from the start (memory stays flat).
        self._lateness = np.full(LATENESS_WINDOW, 0, dtype=np.int64)
        self.busy_ns = 0
        self._work_start_ns = 0

    def start(self, t0_ns: int | None = None) -> None:
        """Set the first deadline (now by default)."""
        self.t0_ns = self._clock() if t0_ns is None else t0_ns
        self.index = -1

    def wait(self) -> Tick:
        """Sleep until the next deadline and report the wake-up."""
        if self.t0_ns is None:
            self.start()
        assert self.t0_ns is not None
        if self.index >= 0:
            self.busy_ns += self._clock() - self._work_start_ns
        target = self.index + 1
        deadline = self.t0_ns + target * self.period_ns
        now = self._clock()
        if now < deadline:
            self._sleep((deadline - now) * 1e-9)
            now = self._clock()
        late = now - deadline
        missed = max(0, late // self.period_ns)
        if missed:
            self.overruns += int(missed)
            target += int(missed)
            late -= int(missed) * self.period_ns
        periods = target - self.index
        self.index = target
        self._lateness[self.wakeups % LATENESS_WINDOW] = now - deadline
        self.wakeups += 1
        self.max_lateness_ns = max(self.max_lateness_ns, now - deadline)
        self._work_start_ns = now
        return Tick(target, now, int(now - deadline), int(periods))

    def lateness_us(self) -> np.ndarray:
        """Lateness of the most recent wake-ups [us]."""
        n = min(self.wakeups, LATENESS_WINDOW)
        return self._lateness[:n].astype(float) * 1e-3

    def stats(self) -> dict[str, float]:
        """p50/p99/max lateness [us], overruns and duty cycle."""
        lat = self.lateness_us()
        elapsed = max(1, (self.index + 1) * self.period_ns)
        return {
            "wakeups": float(self.wakeups),
            "overruns": float(self.overruns),
            "lateness_p50_us": float(np.percentile(lat, 50)) if lat.size else 0.0,
            "lateness_p99_us": float(np.percentile(lat, 99)) if lat.size else 0.0,
            "lateness_max_us": self.max_lateness_ns * 1e-3,
            "busy_fraction": self.busy_ns / elapsed,
        }
