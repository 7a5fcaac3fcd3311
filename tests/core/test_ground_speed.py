"""The ground-speed filter against a known speed, under bias, noise, grade and wheel lock."""

from __future__ import annotations

import numpy as np
import pytest

from estimator_svc.core import ground_speed as gs

RATE_HZ = 100.0
H = 1.0 / RATE_HZ
G = 9.81


def _drive(seed: int) -> dict[str, np.ndarray]:
    """A 30 s drive: accelerate, cruise on a 2% grade, brake gently, then hard with the front
    left wheel locking; a constant accelerometer bias of 0.12 m/s^2."""
    t = np.arange(0.0, 30.0, H)
    a = np.select(
        [t < 6.0, t < 14.0, t < 20.0, t < 24.0, t < 25.5],
        [1.0, 0.0, -1.5, 0.0, -8.0],
        0.0,
    )
    # The speed of a car whose acceleration the samples show (trapezoidal integration).
    v = 15.0 + np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1])) * H])
    # g sin(theta) of a 2% grade, reached over 2 s (a road's grade changes over tens of metres)
    grade = 0.02 * G * np.clip((t - 8.0) / 2.0, 0.0, 1.0) * np.clip((20.0 - t) / 2.0, 0.0, 1.0)
    rng = np.random.default_rng(seed)
    accel = a + grade + 0.12 + rng.normal(0.0, 0.05, t.size)
    # Slip ratio per wheel: driven front wheels in traction, every wheel braked.
    slip = np.zeros((t.size, 4))
    slip[:, :2] += np.where(a > 0, -0.02 * a, 0.0)[:, None]  # faster than the car
    slip += np.where(a < 0, -0.004 * a, 0.0)[:, None]  # slower than the car
    locked = (t > 24.3) & (t < 25.5)
    slip[locked, 0] = 1.0  # front left stops turning
    wheels = v[:, None] * (1.0 - slip) + rng.normal(0.0, 0.01, (t.size, 4))
    # The friction each wheel uses and its net torque's sign, as the service derives them
    # from its torques: driven front wheels in traction, every wheel braked.
    used = np.zeros((t.size, 4))
    used[:, :2] += np.where(a > 0, a / (0.6 * G), 0.0)[:, None]
    used += np.where(a < 0, -a / G, 0.0)[:, None]
    used[locked, 0] = 1.0
    torque = np.zeros((t.size, 4))
    torque[:, :2] -= np.where(a > 0, 1.0, 0.0)[:, None]
    torque += np.where(a < 0, 1.0, 0.0)[:, None]
    return {"t": t, "v": v, "accel": accel, "wheels": wheels, "used": used, "torque": torque}


def _run(d: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    cfg = gs.default_ground_speed_config()
    st = gs.initial_state(cfg, float(d["wheels"][0, 2]), 0.1, float(d["accel"][0]))
    est = np.empty(d["t"].size)
    sig = np.empty(d["t"].size)
    est[0], sig[0] = st.x[0], 0.1
    for k in range(1, d["t"].size):
        weights = gs.wheel_weights(cfg, st.x[0], d["used"][k], d["torque"][k], H)
        st, out = gs.step(st, cfg, H, float(d["accel"][k]), d["wheels"][k], weights)
        est[k], sig[k] = out.speed_mps, out.sigma_mps
    return est, sig


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_speed_follows_the_truth_within_its_band(seed: int) -> None:
    d = _drive(seed)
    est, sig = _run(d)
    err = est - d["v"]
    settled = d["t"] > 2.0  # the bias and the grade are learnt from the free-rolling start
    # Calibrated: the truth within 3 standard deviations nearly always (a Gaussian would miss
    # 0.3%; the slip noise is one-sided, so allow 2%).
    inside = np.abs(err[settled]) <= 3.0 * sig[settled]
    assert inside.mean() >= 0.98, inside.mean()
    # Useful: within 5 cm/s while the rear wheels roll free (accelerating and cruising), where
    # a wheel-speed noise of 1 cm/s and the rear wheels' 0.03% rolling slip allow it.
    free = settled & (d["t"] < 14.0)
    assert np.max(np.abs(err[free])) < 0.05


def test_hard_braking_and_a_locked_wheel_leave_the_speed_to_the_accelerometer() -> None:
    d = _drive(4)
    est, sig = _run(d)
    hard = (d["t"] > 24.0) & (d["t"] < 25.5)
    # The locked wheel reads 0 m/s; the reference does not follow it (its error stays within
    # its band, and below 0.3 m/s over the 1.5 s: the bias learnt beforehand integrated).
    assert np.max(np.abs(est[hard] - d["v"][hard])) < 0.3
    assert np.all(np.abs(est[hard] - d["v"][hard]) <= 3.0 * sig[hard])
    # Its uncertainty grows through the stop, as the wheels count for nothing.
    assert sig[hard][-1] > 2.0 * sig[hard][0]


def test_an_abs_reference_declared_independent_is_told_apart_from_a_ground_speed() -> None:
    d = _drive(5)
    quantum = 0.01 / 3.6
    abs_chk = gs.DerivedCheck(0, 0)
    gnss_chk = gs.DerivedCheck(0, 0)
    exact_chk = gs.DerivedCheck(0, 0)
    rng = np.random.default_rng(6)
    for k in range(d["t"].size):
        wheels = d["wheels"][k]
        expected = d["v"][k] * d["used"][k] / gs.DERIVED_SLIP_STIFFNESS * np.sign(d["torque"][k])
        abs_ref = float(np.round(np.mean(wheels[:2]) / quantum) * quantum)  # from the wheels
        gnss = float(d["v"][k] + rng.normal(0.0, 0.05))
        abs_chk = gs.check_derived(abs_chk, abs_ref, wheels, expected, quantum)
        gnss_chk = gs.check_derived(gnss_chk, gnss, wheels, expected, quantum)
        # A noiseless ground speed (a test rig's) equals the free-rolling rear wheels in
        # traction: that alone must not make it look wheel-derived.
        exact = float(np.round(d["v"][k] / quantum) * quantum)
        exact_chk = gs.check_derived(exact_chk, exact, wheels, expected, quantum)
    assert gs.looks_wheel_derived(abs_chk)
    assert not gs.looks_wheel_derived(gnss_chk)
    assert exact_chk.samples >= gs.WHEEL_DERIVED_SAMPLES
    assert not gs.looks_wheel_derived(exact_chk)
