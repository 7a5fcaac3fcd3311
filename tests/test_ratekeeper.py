"""Absolute deadlines and overrun accounting, on a fake clock."""

from __future__ import annotations

from estimator_svc.runtime.ratekeeper import Ratekeeper

MS = 1_000_000


class FakeClock:
    def __init__(self) -> None:
        self.now = 0
        self.extra = [0]
        """Oversleep added to each sleep [ns], cycled."""
        self.n = 0

    def __call__(self) -> int:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += int(round(seconds * 1e9)) + self.extra[self.n % len(self.extra)]
        self.n += 1


def test_deadlines_do_not_drift_with_work_and_oversleep() -> None:
    clock = FakeClock()
    clock.extra = [30_000, 70_000]
    rk = Ratekeeper(1e-3, clock=clock, sleep=clock.sleep)
    rk.start(0)
    assert rk.wait().index == 0  # the first period starts at once
    for k in range(1, 101):
        tick = rk.wait()
        assert tick.index == k and tick.periods == 1
        assert tick.now_ns - k * MS in (30_000, 70_000)
        clock.now += 200_000  # work
    assert rk.overruns == 0
    s = rk.stats()
    assert s["lateness_max_us"] == 70.0 and s["busy_fraction"] > 0.19


def test_an_overrun_skips_the_missed_deadlines_and_counts_them() -> None:
    clock = FakeClock()
    rk = Ratekeeper(1e-3, clock=clock, sleep=clock.sleep)
    rk.start(0)
    assert rk.wait().index == 0
    assert rk.wait().index == 1
    clock.now += int(3.5 * MS)  # a stall: deadlines 2, 3 and 4 pass
    tick = rk.wait()
    assert tick.index == 4 and tick.periods == 3 and rk.overruns == 2
    assert tick.lateness_ns == int(2.5 * MS)  # measured from the first deadline it missed
    nxt = rk.wait()
    assert nxt.index == 5 and nxt.now_ns == 5 * MS
