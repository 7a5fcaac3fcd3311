"""The receive path's plausibility checks: wheel-speed gradient, wheel vs vehicle speed, stuck.

Limits (default.toml ``[plausibility]``): 8000 rad/s^2; r |w| <= |v| + max(2 m/s, 0.2 |v|) with
r = 0.3 m; 500 equal raw readings at >= 0.5 m/s. The gradient allowance per sample on top of
8000 rad/s^2 x dt is 6 sqrt(2) x 0.02 rad/s (noise) + 2 x 0.005 rad/s (quantisation) = 0.1797
rad/s. The project's DBC quantises the wheel speed to 0.005 rad/s and the vehicle speed to
0.01 km/h, so every value below is sent exactly and compared exactly.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest

from estimator_svc.adapters.can.mapping import Mapping, resolve
from estimator_svc.adapters.can.rx import InputParser
from estimator_svc.runtime import config as cfg_mod
from sim_ecu.ecu import EcuConfig, SimulatedEcu
from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario

from ..conftest import truth_of
from .conftest import InputFrames

MS = 1_000_000
TOLERANCE_RADPS = 6 * math.sqrt(2) * 0.02 + 2 * 0.005
"""The documented per-sample allowance beyond the acceleration bound (module docstring)."""


class Feeder:
    """A parser fed the three inputs at 1 ms, as the service drains and updates each period."""

    def __init__(self, mapping: Mapping, frames: InputFrames) -> None:
        self.p = InputParser(mapping)
        self.frames = frames
        self.now = 0

    def wheel(self, w_radps: float, dt_ms: int = 1) -> bool:
        self.now += dt_ms * MS
        ok = self.p.feed(self.frames.frame("WheelSpeedsFront", WheelSpeed_FL=w_radps), self.now)
        self.p.update(self.now)
        return ok

    def period(self, v_mps: float, w_radps: float, tb_nm: float = 150.0) -> None:
        self.now += MS
        for msg in self.frames.all(v_mps * 3.6, w_radps, tb_nm):
            assert self.p.feed(msg, self.now)  # well-formed frames: the frame level accepts
        self.p.update(self.now)

    def valid(self, name: str = "wheel_speed") -> bool:
        return self.p.valid(name)


@pytest.fixture
def feeder(mapping: Mapping, frames: InputFrames) -> Feeder:
    f = Feeder(mapping, frames)
    f.period(10.0, 33.0)
    assert f.valid("vehicle_speed") and f.valid("wheel_speed") and f.valid("brake")
    return f


def _mapping(**plausibility: object) -> Mapping:
    return resolve(cfg_mod.load(overrides={"plausibility": plausibility}).can_spec())


def test_the_allowance_is_resolved_from_the_noise_and_the_quantisation(mapping: Mapping) -> None:
    lim, wheel = mapping.plausibility, mapping.inputs["wheel_speed"]
    assert lim.max_wheel_accel_radps2 == 8000.0 and wheel.radius_m == 0.3
    assert wheel.step_tolerance == pytest.approx(TOLERANCE_RADPS, rel=1e-12)


# -- gradient ----------------------------------------------------------------------------------


def test_a_wheel_speed_spike_is_dropped_counted_and_the_next_sample_accepted(
    feeder: Feeder,
) -> None:
    p = feeder.p
    seq = p.seq("wheel_speed")
    assert feeder.wheel(60.0)  # the frame is well-formed; its sample is not
    assert p.stats.implausible_gradient == 1 and p.stats.bad_frames == 1
    assert p.value("wheel_speed") == 33.0 and p.seq("wheel_speed") == seq
    assert feeder.valid()  # one dropped sample: the last good one is held, still valid
    feeder.wheel(34.0)
    assert p.value("wheel_speed") == 34.0 and p.seq("wheel_speed") == seq + 1
    assert p.stats.implausible_gradient == 1


@pytest.mark.parametrize(("step", "accepted"), [(8.17, True), (8.19, False)])
def test_the_bound_is_8000_rad_s2_times_dt_plus_the_allowance(
    feeder: Feeder, step: float, accepted: bool
) -> None:
    # 8000 x 1 ms + 0.1797 = 8.1797 rad/s: 8.17 lies 0.01 inside, 8.19 0.01 outside (two
    # quantisation steps, so neither is a rounding accident).
    feeder.wheel(33.0 + step)
    assert (feeder.p.value("wheel_speed") == 33.0 + step) is accepted
    assert feeder.p.stats.implausible_gradient == (0 if accepted else 1)


def test_frames_drained_together_are_spaced_by_their_counters(feeder: Feeder) -> None:
    # After a stall the loop drains several frames at one time stamp: a 5000 rad/s^2 ramp
    # sent every 1 ms must pass, judged by the frames' count, not their shared arrival time.
    p, frames = feeder.p, feeder.frames
    feeder.now += 3 * MS
    for k in range(1, 6):
        assert p.feed(frames.frame("WheelSpeedsFront", WheelSpeed_FL=33.0 + 5.0 * k), feeder.now)
    assert p.value("wheel_speed") == 58.0 and p.stats.implausible_gradient == 0
    # A lost frame (counter skipped) doubles the time: +12 rad/s is reachable in 2 ms only.
    frames.frame("WheelSpeedsFront", WheelSpeed_FL=0.0)  # sent, never received
    assert p.feed(frames.frame("WheelSpeedsFront", WheelSpeed_FL=70.0), feeder.now)
    assert p.value("wheel_speed") == 70.0 and p.stats.lost_frames == 1
    assert p.feed(frames.frame("WheelSpeedsFront", WheelSpeed_FL=82.0), feeder.now)
    assert p.value("wheel_speed") == 70.0 and p.stats.implausible_gradient == 1


def test_a_persistent_jump_invalidates_after_the_timeout_and_is_taken_once_reachable(
    feeder: Feeder,
) -> None:
    # 33 -> 150 rad/s: reachable after (117 - 0.18) / 8000 = 14.6 ms. Dropped at 1..14 ms; the
    # held value is older than the 10 ms timeout from 11 ms on. (At 40 m/s, 45 m/s at the wheel
    # is no speed mismatch.)
    feeder.period(40.0, 33.0)
    states = []
    for _ in range(15):
        feeder.wheel(150.0)
        states.append((feeder.p.value("wheel_speed"), feeder.valid()))
    assert states[:10] == [(33.0, True)] * 10
    assert states[10:14] == [(33.0, False)] * 4
    assert states[14] == (150.0, True)
    assert feeder.p.stats.implausible_gradient == 14


def test_after_a_timeout_the_next_sample_is_taken_as_it_is(feeder: Feeder) -> None:
    feeder.wheel(33.0)
    feeder.now += 11 * MS
    feeder.p.update(feeder.now)
    assert not feeder.valid() and feeder.p.stats.timeouts == 3
    feeder.wheel(120.0)  # a resynchronisation, as with the counter
    assert feeder.p.value("wheel_speed") == 120.0 and feeder.p.stats.implausible_gradient == 0


# -- wheel vs vehicle speed --------------------------------------------------------------------


def test_a_wheel_faster_than_the_vehicle_is_invalid_until_it_comes_back(feeder: Feeder) -> None:
    p = feeder.p
    # v = 10 m/s: the limit is 10 + max(2, 2) = 12 m/s, i.e. w <= 40 rad/s at r = 0.3 m.
    feeder.period(10.0, 39.5)
    assert feeder.valid() and p.stats.speed_mismatch == 0
    feeder.period(10.0, 41.0)  # 12.3 m/s
    assert not feeder.valid() and feeder.valid("vehicle_speed") and p.stats.speed_mismatch == 1
    feeder.period(10.0, 42.0)
    assert not feeder.valid() and p.stats.speed_mismatch == 1  # one episode, counted once
    feeder.period(10.0, 39.0)
    assert feeder.valid() and p.value("wheel_speed") == 39.0
    # A faster vehicle clears it too: 41 rad/s against 12 m/s (limit 14.4 m/s).
    feeder.period(10.0, 41.0)
    assert not feeder.valid() and p.stats.speed_mismatch == 2
    feeder.period(12.0, 41.0)
    assert feeder.valid()


@pytest.mark.parametrize(
    ("v_mps", "w_radps", "valid"),
    [
        (30.0, 0.0, True),  # a locked wheel: slower is never flagged
        (30.0, 119.9, True),  # 35.97 m/s against 30 + 20% = 36
        (30.0, 120.1, False),
        (0.0, 6.6, True),  # standstill: 1.98 m/s against the 2 m/s floor
        (0.0, 6.7, False),
    ],
)
def test_the_margin_is_the_larger_of_2_m_s_and_20_percent(
    mapping: Mapping, frames: InputFrames, v_mps: float, w_radps: float, valid: bool
) -> None:
    f = Feeder(mapping, frames)  # a fresh parser: the first sample has no gradient to obey
    f.period(v_mps, w_radps)
    assert f.valid() is valid and f.valid("vehicle_speed")


# -- stuck -------------------------------------------------------------------------------------


def test_a_stuck_wheel_speed_is_flagged_after_500_frames_and_clears_when_it_moves(
    feeder: Feeder,
) -> None:
    p = feeder.p
    for k in range(498):  # 499 equal readings with the fixture's first one
        feeder.period(10.0 - 0.001 * k, 33.0)
    assert feeder.valid() and p.stats.stuck == 0
    feeder.period(9.0, 33.0)  # the 500th
    assert not feeder.valid() and p.stats.stuck == 1 and feeder.valid("vehicle_speed")
    for k in range(100):
        feeder.period(9.0 - 0.001 * k, 33.0)
    assert not feeder.valid() and p.stats.stuck == 1
    feeder.period(8.9, 33.005)  # one quantisation step
    assert feeder.valid() and p.value("wheel_speed") == 33.005 and p.stats.stuck == 1


def test_a_stuck_vehicle_speed_is_flagged_too(feeder: Feeder) -> None:
    for k in range(600):
        feeder.period(10.0, 33.0 - 0.005 * (k % 2))
    assert not feeder.valid("vehicle_speed") and feeder.valid() and feeder.p.stats.stuck == 1


@pytest.mark.parametrize(("w_radps", "stuck"), [(0.0, False), (1.6, False), (1.7, True)])
def test_standstill_is_not_stuck(
    mapping: Mapping, frames: InputFrames, w_radps: float, stuck: bool
) -> None:
    # Below 0.5 m/s (w < 1.667 rad/s) a constant reading is a stopped wheel, not a fault. The
    # vehicle speed is 0 throughout (standstill too) and the brake constant (never checked).
    f = Feeder(mapping, frames)
    for _ in range(1200):
        f.period(0.0, w_radps)
    assert f.valid() is not stuck and f.valid("vehicle_speed") and f.valid("brake")
    assert f.p.stats.stuck == int(stuck)


def test_stuck_frames_zero_turns_the_check_off(frames: InputFrames) -> None:
    f = Feeder(_mapping(stuck_frames=0), frames)
    for _ in range(1200):
        f.period(10.0, 33.0)
    assert f.valid() and f.valid("vehicle_speed") and f.p.stats.stuck == 0


def test_the_counters_reach_the_status_and_summary(feeder: Feeder) -> None:
    stats = feeder.p.stats.as_dict()
    assert {"implausible_gradient", "speed_mismatch", "stuck"} <= set(stats)


# -- no false alarms on a physical plant -------------------------------------------------------


def _ecu_periods(name: str) -> Iterator[tuple[int, list[object]]]:
    ecu = SimulatedEcu(
        EcuConfig(get_scenario(name), default_sensors(NoiseModel.REALISTIC, seed=11)),
        truth_of(name, 1000.0),
    )
    for k in range(int(round(ecu.duration_s * 1000))):
        t = k * 1e-3
        yield k, [ecu.frame(m, t) for m in ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront")]


@pytest.mark.parametrize("scenario", ["paper", "hard-braking", "mu-jump", "ice"])
def test_the_simulated_plant_never_trips_a_check(mapping: Mapping, scenario: str) -> None:
    # Hard braking locks the wheel at up to 580 rad/s^2, mu-jump rings the tread at 1000, ice
    # and paper hold the speeds nearly constant; all with realistic sensor noise and
    # quantisation. Not one sample may be dropped, nor one period be invalid.
    p = InputParser(mapping)
    invalid = 0
    for k, msgs in _ecu_periods(scenario):
        for msg in msgs:
            assert p.feed(msg, k * MS)  # type: ignore[arg-type]
        p.update(k * MS)
        invalid += not all(p.valid(n) for n in ("vehicle_speed", "wheel_speed", "brake"))
    s = p.stats
    assert (s.implausible_gradient, s.speed_mismatch, s.stuck, invalid) == (0, 0, 0, 0)


def test_a_slow_sender_drained_in_a_burst_is_judged_on_its_frame_times(feeder: Feeder) -> None:
    # A sender at 10 ms although the DBC says 1 ms, drained two frames at one arrival time
    # after a stall: their receive times (the kernel's, for socketcan) give the real 10 ms,
    # so a hard-braking step of 12 rad/s (1200 rad/s^2, within the bound) is accepted...
    p, frames = feeder.p, feeder.frames
    t0 = 1_700_000_000.0
    feeder.now += 20 * MS
    assert p.feed(frames.frame("WheelSpeedsFront", t0, WheelSpeed_FL=40.0), feeder.now)
    assert p.feed(frames.frame("WheelSpeedsFront", t0 + 0.010, WheelSpeed_FL=28.0), feeder.now)
    assert p.value("wheel_speed") == 28.0 and p.stats.implausible_gradient == 0
    # ...while the same step 1 ms apart (12000 rad/s^2) is still refused.
    assert p.feed(frames.frame("WheelSpeedsFront", t0 + 0.011, WheelSpeed_FL=40.0), feeder.now)
    assert p.value("wheel_speed") == 28.0 and p.stats.implausible_gradient == 1


def _read_as_they_come(feeder: Feeder, t0: float, base: int, n: int) -> None:
    """Frames 1 ms apart, each read at once: the parser learns their spacing and clock."""
    for k in range(n):
        msg = feeder.frames.frame("WheelSpeedsFront", t0 + k * 1e-3, WheelSpeed_FL=33.0)
        assert feeder.p.feed(msg, base + k * MS)


def test_a_burst_lost_beyond_the_counters_range_is_counted_by_the_frames_times(
    feeder: Feeder,
) -> None:
    # The loop stalls 50 ms: ten frames wait in the socket's queue, the next 40 find it full
    # and are dropped (a 4-bit counter moves by 41 = 9 mod 16 and alone would take the next
    # frame for a stale one). The receive times, 1 ms apart, and the wait of the frames
    # before the gap say 40 are missing: counted, and the frame is taken.
    p, frames = feeder.p, feeder.frames
    t0, base = 1_700_000_000.0, feeder.now
    _read_as_they_come(feeder, t0, base, 20)
    for k in range(20, 30):  # queued, read together after the stall
        assert p.feed(
            frames.frame("WheelSpeedsFront", t0 + k * 1e-3, WheelSpeed_FL=33.0), base + 80 * MS
        )
    lost0 = p.stats.lost_frames
    for _ in range(40):
        frames.frame("WheelSpeedsFront", WheelSpeed_FL=33.0)  # sent, dropped by the full queue
    assert p.feed(frames.frame("WheelSpeedsFront", t0 + 70e-3, WheelSpeed_FL=33.0), base + 81 * MS)
    assert p.stats.lost_frames - lost0 == 40 and p.stats.stale_counter == 0


def test_a_paused_sender_is_not_taken_for_lost_frames(feeder: Feeder) -> None:
    # The sender stops for 200 ms and goes on with the next counter; we read every frame as
    # it comes. Its counter is in sequence and nothing of ours was backed up: nothing lost.
    p, frames = feeder.p, feeder.frames
    t0, base = 1_700_000_000.0, feeder.now
    _read_as_they_come(feeder, t0, base, 20)
    lost0 = p.stats.lost_frames
    assert p.feed(frames.frame("WheelSpeedsFront", t0 + 0.219, WheelSpeed_FL=33.0), base + 219 * MS)
    assert p.stats.lost_frames == lost0


def test_a_wall_clock_step_in_the_receive_times_is_not_counted_as_lost_frames(
    feeder: Feeder,
) -> None:
    # Receive times are wall-clock times: +1 h between two frames 1 ms apart on the
    # monotonic clock is the clock stepping. Nothing lost, the frame taken as it is.
    p, frames = feeder.p, feeder.frames
    t0 = 1_700_000_000.0
    for k in range(20):
        feeder.now += MS
        assert p.feed(
            frames.frame("WheelSpeedsFront", t0 + k * 1e-3, WheelSpeed_FL=33.0), feeder.now
        )
    lost0 = p.stats.lost_frames
    feeder.now += MS
    assert p.feed(frames.frame("WheelSpeedsFront", t0 + 3600.02, WheelSpeed_FL=33.0), feeder.now)
    assert p.stats.lost_frames == lost0 and p.valid("wheel_speed")


def test_a_counter_in_sequence_after_a_stall_of_both_ends_is_not_a_loss(feeder: Feeder) -> None:
    # The whole machine stalls 200 ms (sender and receiver alike): the frame before the gap
    # waited for us, the next one carries the next counter. Nothing was lost.
    p, frames = feeder.p, feeder.frames
    t0, base = 1_700_000_000.0, feeder.now
    _read_as_they_come(feeder, t0, base, 20)
    assert p.feed(frames.frame("WheelSpeedsFront", t0 + 20e-3, WheelSpeed_FL=33.0), base + 220 * MS)
    lost0 = p.stats.lost_frames
    assert p.feed(frames.frame("WheelSpeedsFront", t0 + 0.220, WheelSpeed_FL=33.0), base + 221 * MS)
    assert p.stats.lost_frames == lost0
