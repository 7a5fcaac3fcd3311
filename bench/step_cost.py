"""Step-cost benchmark: microseconds per estimator step, and batch throughput.

    python bench/step_cost.py [--out bench/results/step_cost.json] [--quick]

* One corner, CPython floats: microseconds per period for each estimator (and for the
  service's one-corner default, the implicit STA with the joint filter beside it) at
  1 kHz, at 100 Hz (ten internal sub-steps per period) and at 1 kHz with the
  wheel speed arriving at 100 Hz (a prediction per period, a re-run of the ten
  periods at each sample). Best and median of several repetitions: the
  machine is shared and the best is the least disturbed.
* A host reference (one million pure-Python additions, best of the repetitions),
  printed first: the machines are shared and their speed moves between sessions.
* A batch of N independent traces stepped together on arrays (playback, a
  four-corner gateway): trace-steps per second for N = 1, 64 and 4096.

The whole estimator step is timed (observer, convergence monitors and xi
recovery), on a measurement stream of a braking car.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimator_svc.analysis.offline import build  # noqa: E402
from estimator_svc.core import estimator as est_mod  # noqa: E402
from estimator_svc.core import observer as obs  # noqa: E402
from estimator_svc.core.design import default_noise_spec  # noqa: E402
from estimator_svc.core.estimator import EstimatorKind  # noqa: E402
from estimator_svc.core.params import paper_parameters  # noqa: E402

TARGET_SINGLE_US = 30.0
TARGET_BATCH_STEPS_PER_S = 2e6


def _stream(n: int, rate_hz: float, wheel_every: int = 1) -> list[obs.Measurement]:
    """A braking car: 0.9 m/s^2 deceleration, 0.3 m/s of slip, 150 N m."""
    h = 1.0 / rate_hz
    out = []
    for k in range(n):
        v = 28.0 - 0.9 * k * h
        fresh = k % wheel_every == 0
        kw = k - k % wheel_every
        w = (28.0 - 0.9 * kw * h - 0.3) / 0.3
        out.append(obs.Measurement(v, w, 150.0, fresh))
    return out


def time_single(
    kind: EstimatorKind,
    rate_hz: float,
    steps: int,
    reps: int,
    wheel_every: int = 1,
    joint: bool = False,
) -> dict[str, float]:
    """Microseconds per period for one corner (with the joint filter beside it if ``joint``)."""
    est = build(kind, rate_hz, default_noise_spec(), paper_parameters(), joint=joint)
    stream = _stream(steps, rate_hz, wheel_every)
    samples = []
    for _ in range(reps):
        st = est_mod.initial_state(est, stream[0])
        t0 = time.perf_counter()
        for m in stream[1:]:
            st, _ = est_mod.step(st, m, est)
        samples.append((time.perf_counter() - t0) / (len(stream) - 1) * 1e6)
    return {"best_us": min(samples), "median_us": statistics.median(samples)}


def time_batch(kind: EstimatorKind, batch: int, steps: int, reps: int) -> dict[str, float]:
    """Trace-steps per second for a batch of independent traces."""
    est = build(kind, 1000.0, default_noise_spec(), paper_parameters())
    stream = _stream(steps, 1000.0)
    rng = np.random.default_rng(1)
    spread = rng.uniform(0.9, 1.1, batch)  # different traces: speeds scaled by +/-10%
    ones = np.ones(batch, dtype=bool)
    ms = [
        obs.Measurement(m.v_mps * spread, m.wr_radps * spread, np.full(batch, m.tb_nm), ones)
        for m in stream
    ]
    samples = []
    for _ in range(reps):
        st = est_mod.initial_state(est, ms[0])
        t0 = time.perf_counter()
        for m in ms[1:]:
            st, _ = est_mod.step(st, m, est)
        samples.append(batch * (len(ms) - 1) / (time.perf_counter() - t0))
    return {"best_steps_per_s": max(samples), "median_steps_per_s": statistics.median(samples)}


def host_reference_ms(reps: int) -> float:
    """Best time of a fixed pure-Python loop (one million additions) [ms].

    The machines are shared and their speed moves by 2x between sessions; printed next to
    the step cost, this says how fast the host was in the same run.
    """
    samples = []
    for _ in range(reps):
        t0 = time.perf_counter()
        total = 0
        for i in range(1_000_000):
            total += i
        samples.append((time.perf_counter() - t0) * 1e3)
    return min(samples)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench/results/step_cost.json"))
    parser.add_argument("--quick", action="store_true", help="fewer steps and repetitions")
    args = parser.parse_args()
    steps, reps = (600, 2) if args.quick else (5000, 7)
    reference_ms = host_reference_ms(reps)
    print(f"host reference: one million pure-Python additions in {reference_ms:.1f} ms (best)\n")
    single = []
    print(f"{'estimator':22s} {'case':28s} {'best us':>9s} {'median us':>10s}")
    # The observers alone, then the service's one-corner default: the implicit STA with the
    # joint filter beside it (xi_filter = "joint").
    cases = [(kind, False) for kind in EstimatorKind] + [(EstimatorKind.IMPLICIT_STA, True)]
    for kind, joint in cases:
        name = kind.value + (" + joint" if joint else "")
        for label, rate, every in (
            ("1 kHz", 1000.0, 1),
            ("100 Hz (10 sub-steps)", 100.0, 1),
            ("1 kHz, wheel speed 100 Hz", 1000.0, 10),
        ):
            n = steps if rate == 1000.0 else max(steps // 10, 50)
            r = time_single(kind, rate, n, reps, every, joint)
            single.append({"estimator": name, "case": label, **r})
            print(f"{name:22s} {label:28s} {r['best_us']:9.1f} {r['median_us']:10.1f}")
    batch_rows = []
    print(f"\n{'estimator':13s} {'N':>6s} {'best steps/s':>14s} {'median steps/s':>15s}")
    for kind in EstimatorKind:
        for n in (1, 64, 4096):
            k = {1: steps, 64: steps // 5, 4096: steps // 50}[n]
            r = time_batch(kind, n, max(k, 20), max(reps // 2, 1))
            batch_rows.append({"estimator": kind.value, "batch": n, **r})
            print(
                f"{kind.value:13s} {n:6d} {r['best_steps_per_s']:14.3g} "
                f"{r['median_steps_per_s']:15.3g}"
            )
    imp_single = next(
        r for r in single if r["estimator"] == "implicit-sta" and r["case"] == "1 kHz"
    )
    imp_batch = max(r["best_steps_per_s"] for r in batch_rows if r["estimator"] == "implicit-sta")
    targets = [
        {
            "target": f"one corner <= {TARGET_SINGLE_US:g} us per step (implicit STA, 1 kHz)",
            "met": imp_single["median_us"] <= TARGET_SINGLE_US,
            "detail": (
                f"best {imp_single['best_us']:.1f} us, median {imp_single['median_us']:.1f} us"
            ),
        },
        {
            "target": f"batch >= {TARGET_BATCH_STEPS_PER_S:.0e} observer steps/s on one core",
            "met": imp_batch >= TARGET_BATCH_STEPS_PER_S,
            "detail": f"best {imp_batch:.3g} steps/s",
        },
    ]
    print()
    for t in targets:
        print(f"[{'met' if t['met'] else 'NOT MET'}] {t['target']}: {t['detail']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "host_reference_ms": reference_ms,
                "single": single,
                "batch": batch_rows,
                "targets": targets,
            },
            indent=1,
        )
    )
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
