"""The loop's busy time per period: four corners of a car against one corner, side by side.

    python bench/car_loop_cost.py [--periods 5000] [--out bench/results/car_loop_cost.json]

Both services run at 1 kHz on a scripted bus (no kernel, no real-time sleep), their input
frames made beforehand by the simulated ECUs and queued before each period: one corner with
the default configuration on the paper scenario's three 1 ms frames, the whole car with
config/car.toml on car-normal's frames (four wheels, four brakes, the accelerometer, the
drive torque, the vehicle speed). Each `Service.tick` is timed: it drains and decodes the
frames, steps the pipeline, encodes and sends the outputs (the MCAP log and Zenoh are off
in both, so that only the loop's own work counts). The two are interleaved in blocks, so a
change of the machine's speed hits both alike.
"""

from __future__ import annotations

import argparse
import collections
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import can

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._report import finish  # noqa: E402
from estimator_svc.runtime import config as cfg_mod  # noqa: E402
from estimator_svc.runtime.service import Service  # noqa: E402
from sim_ecu.car_ecu import CarEcu, CarEcuConfig, cached_car_truth  # noqa: E402
from sim_ecu.car_scenarios import get_car_scenario  # noqa: E402
from sim_ecu.car_sensors import default_car_sensors  # noqa: E402
from sim_ecu.ecu import EcuConfig, FrameSender, SimulatedEcu, cached_truth  # noqa: E402
from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario  # noqa: E402

TARGET_RATIO = 1.5
BLOCK = 500
"""Periods per block; the two services alternate block by block."""
NS = 1_000_000


class _Bus(can.BusABC):
    def __init__(self) -> None:
        self.rx: collections.deque[can.Message] = collections.deque()
        super().__init__(channel="bench")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.rx.popleft() if self.rx else None), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass


def _frames(ecu: FrameSender, periods: int) -> list[list[can.Message]]:
    """The frames due in each 1 ms period."""
    out: list[list[can.Message]] = [[] for _ in range(periods)]
    for t, _, name in ecu.schedule():
        k = int(round(t * 1000.0))
        if k < periods:
            out[k].append(ecu.frame(name, t))
    return out


class _Runner:
    def __init__(self, cfg: cfg_mod.ServiceConfig, frames: list[list[can.Message]]) -> None:
        self.bus = _Bus()
        self.svc = Service(cfg, bus=self.bus)
        self.frames = frames
        self.k = 0
        self.busy_ns: list[int] = []
        self.step_ns: list[int] = []
        step = self.svc.pipeline.step

        def timed(inputs: Any, periods: int) -> Any:
            t0 = time.perf_counter_ns()
            out = step(inputs, periods)
            self.step_ns.append(time.perf_counter_ns() - t0)
            return out

        self.svc.pipeline.step = timed  # type: ignore[method-assign]

    def block(self, n: int) -> None:
        svc, bus = self.svc, self.bus
        for _ in range(n):
            k = self.k
            bus.rx.extend(self.frames[k])
            svc.keeper.index = k
            t0 = time.perf_counter_ns()
            svc.tick(k * NS, 1, k * 1e-3)
            self.busy_ns.append(time.perf_counter_ns() - t0)
            self.k += 1


def _stats(ns: list[int]) -> dict[str, float]:
    us = sorted(x / 1000.0 for x in ns)
    return {
        "mean_us": statistics.fmean(us),
        "median_us": us[len(us) // 2],
        "p99_us": us[int(0.99 * (len(us) - 1))],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--periods", type=int, default=5000)
    parser.add_argument("--out", type=Path, default=Path("bench/results/car_loop_cost.json"))
    args = parser.parse_args()
    n = args.periods
    off = {
        "bus": {"interface": "virtual"},
        "log": {"enabled": False},
        "zenoh": {"enabled": False},
        "loop": {"period_ms": 1.0},  # car.toml runs at 100 Hz: both at 1 kHz here
    }
    paper = get_scenario("paper")
    one_ecu = SimulatedEcu(
        EcuConfig(paper, default_sensors(NoiseModel.REALISTIC), duration_s=n / 1000.0),
        cached_truth(paper),
    )
    car_sc = get_car_scenario("car-normal")
    car_ecu = CarEcu(
        CarEcuConfig(car_sc, default_car_sensors(NoiseModel.REALISTIC, 1), duration_s=n / 1000.0),
        cached_car_truth(car_sc),
    )
    one = _Runner(cfg_mod.load(overrides=off), _frames(one_ecu, n))
    car = _Runner(cfg_mod.load(ROOT / "config" / "car.toml", overrides=off), _frames(car_ecu, n))
    done = 0
    while done < n:
        m = min(BLOCK, n - done)
        one.block(m)
        car.block(m)
        done += m
    # The first block holds the start-up (first estimates, caches): left out of both.
    skip = min(BLOCK, n // 2)
    rows: dict[str, Any] = {
        "one corner, whole tick": _stats(one.busy_ns[skip:]),
        "four corners, whole tick": _stats(car.busy_ns[skip:]),
        "one corner, pipeline step": _stats(one.step_ns[skip:]),
        "four corners, pipeline step": _stats(car.step_ns[skip:]),
    }

    def mean(name: str) -> float:
        return float(rows[name]["mean_us"])

    ratio = mean("four corners, whole tick") / mean("one corner, whole tick")
    step_ratio = mean("four corners, pipeline step") / mean("one corner, pipeline step")
    print(f"{'loop':28s} {'mean us':>9s} {'median us':>10s} {'p99 us':>9s}")
    for name, r in rows.items():
        print(f"{name:28s} {r['mean_us']:9.1f} {r['median_us']:10.1f} {r['p99_us']:9.1f}")
    print(f"four corners / one corner, mean busy time per period: {ratio:.2f}")
    print(f"four corners / one corner, mean pipeline step: {step_ratio:.2f}")
    out = {"periods": n, "rows": rows, "ratio_mean": ratio, "step_ratio_mean": step_ratio}
    return finish(out, args.out, {f"four corners <= {TARGET_RATIO}x one corner": ratio <= 1.5})


if __name__ == "__main__":
    raise SystemExit(main())
