"""Cost of the outputs: MCAP logging and Zenoh publishing, per loop period, side by side.

    python bench/outputs_bench.py [--periods 20000] [--zenoh-seconds 60]
                                  [--out bench/results/outputs.json]

1. Per-period cost: the service's period run back to back (the simulated ECU's
   three 1 ms frames queued before each, no sleeping) with nothing, the MCAP log,
   Zenoh (a subscriber process connected) and both, the outputs in the worker
   process (the default) and in threads of the service (``-thread``); the median
   time per period and its difference to the plain one, from interleaved blocks so
   that drifts of the shared machine fall on all alike. Writer and publisher
   threads run as in the service, so their share of the interpreter is in the
   ``-thread`` figures; the worker's own CPU time is reported beside.
2. Zenoh at 1 kHz for ``--zenoh-seconds``: the service on the scheduled ECU
   frames in real time, a subscriber in a separate process counting what arrives.
3. In real time for ``--rt-seconds`` each, in separate processes with the loop pinned to
   core 0: the service plain, with the MCAP log, with the log and Zenoh, the outputs in
   the worker process and in threads; CPU of the service and of its worker, wake-up
   lateness, missed periods (what the outputs cost the loop).
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._report import finish  # noqa: E402
from estimator_svc.adapters.zenoh_out import ZenohOutput  # noqa: E402
from estimator_svc.runtime import config as cfg_mod  # noqa: E402
from estimator_svc.runtime.service import Service  # noqa: E402
from sim_ecu.ecu import EcuConfig, SimulatedEcu, cached_truth  # noqa: E402
from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario  # noqa: E402

SUBSCRIBER = ROOT / "tests" / "zenoh_subscriber.py"
BLOCK = 500
TARGET_MCAP_US = 50.0
TARGET_ZENOH_US = 20.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Queued:
    """Minimal python-can bus: frames queued by the benchmark, sends counted."""

    def __init__(self) -> None:
        import collections

        import can

        class Bus(can.BusABC):
            def __init__(self) -> None:
                self.q: collections.deque[can.Message] = collections.deque()
                super().__init__(channel="bench")

            def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
                return (self.q.popleft() if self.q else None), True

            def send(self, msg: can.Message, timeout: float | None = None) -> None:
                pass

        self.bus = Bus()


def wait_matching(svc: Service, timeout_s: float = 10.0) -> None:
    """Until the estimate publisher sees a subscriber (in the worker or in this process)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if svc.worker is not None:
            svc.worker.poll()
            if svc.worker.report.get("zenoh", {}).get("matching"):
                return
        elif isinstance(svc.zenoh, ZenohOutput) and svc.zenoh.matching:
            return
        time.sleep(0.05)
    raise RuntimeError("no subscriber matched")


def per_period(periods: int, log_dir: Path) -> dict[str, Any]:
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(NoiseModel.REALISTIC)), cached_truth(sc))
    n_frames = int(sc.duration_s * 1000)
    frames = [
        [ecu.frame(n, k * 1e-3) for n in ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront")]
        for k in range(n_frames)
    ]

    def zenoh(vid: str) -> dict[str, Any]:
        ep = f"tcp/127.0.0.1:{_free_port()}"
        return {"enabled": True, "listen": [ep], "vehicle_id": vid}

    log = {"enabled": True, "directory": str(log_dir)}
    thread = {"output_worker": "thread"}
    variants: dict[str, dict[str, Any]] = {
        "plain": {},
        "mcap": {"log": log},
        "mcap-thread": {"log": log, "loop": thread},
        "zenoh": {"zenoh": zenoh("bench1")},
        "zenoh-thread": {"zenoh": zenoh("bench2"), "loop": thread},
        "both": {"log": log, "zenoh": zenoh("bench3")},
    }
    services = {}
    for name, over in variants.items():
        q = _Queued()
        svc = Service(cfg_mod.load(overrides=over), bus=q.bus)  # type: ignore[arg-type]
        svc.open()
        services[name] = (svc, q.bus)
    subs = []
    for svc, _ in services.values():
        if svc.zenoh is None:
            continue
        ep = svc.cfg.zenoh.listen[0]
        base = f"{svc.cfg.zenoh.prefix}/{svc.cfg.zenoh.vehicle_id}"
        p = subprocess.Popen(
            [sys.executable, str(SUBSCRIBER), ep, base, "3600"],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        wait_matching(svc)
        subs.append(p)
    times: dict[str, list[float]] = {name: [] for name in variants}
    k = {name: 0 for name in variants}
    done = 0
    while done < periods:
        for name, (svc, bus) in services.items():
            for _ in range(BLOCK):
                i = k[name]
                bus.q.extend(frames[i % n_frames])  # type: ignore[attr-defined]
                svc.keeper.index = i
                t = time.perf_counter_ns()
                svc.tick(time.monotonic_ns(), 1, i * 1e-3)
                times[name].append((time.perf_counter_ns() - t) * 1e-3)
                k[name] = i + 1
        done += BLOCK
    for svc, bus in services.values():
        svc.close()
        bus.shutdown()
    for p in subs:
        p.kill()
        p.wait()
    med = {name: float(np.median(v)) for name, v in times.items()}
    return {
        "periods": periods,
        "median_us": med,
        "p99_us": {name: float(np.percentile(v, 99)) for name, v in times.items()},
        "cost_us": {name: med[name] - med["plain"] for name in variants},
        "mcap_dropped": services["mcap"][0].mcap.dropped,  # type: ignore[union-attr]
    }


def handover(log_dir: Path, n: int = 20000) -> dict[str, dict[str, float]]:
    """What the loop itself spends on the outputs a period [us], per output and where they
    run: for the log the three received frames and the inputs, estimate, observer and loop
    records; for Zenoh one estimate; with the worker, the one write into its pipe. Timed
    alone (best of 5), without the worker's CPU competing on this 2-core machine."""
    import timeit

    from estimator_svc.adapters import mcap_log as mlog
    from estimator_svc.runtime.service import frame_values

    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(NoiseModel.REALISTIC)), cached_truth(sc))
    frames = [ecu.frame(n, 0.0) for n in ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront")]
    out: dict[str, dict[str, float]] = {}
    for where in ("process", "thread"):
        for outputs in ("log", "zenoh", "both"):
            over: dict[str, Any] = {"loop": {"output_worker": where}}
            if outputs in ("log", "both"):
                over["log"] = {"enabled": True, "directory": str(log_dir)}
            if outputs in ("zenoh", "both"):
                over["zenoh"] = {"enabled": True, "listen": [f"tcp/127.0.0.1:{_free_port()}"]}
            q = _Queued()
            svc = Service(cfg_mod.load(overrides=over), bus=q.bus)  # type: ignore[arg-type]
            svc.open()
            for k in range(50):
                q.bus.q.extend(frames)  # type: ignore[attr-defined]
                svc.tick(time.monotonic_ns(), 1, k * 1e-3)
            result = svc.pipeline.step(svc.reader.read(), 1)
            assert result.stepped

            def period(svc: Service = svc, result: Any = result) -> None:
                mcap, zen, worker = svc.mcap, svc.zenoh, svc.worker
                if mcap is not None:
                    for msg in frames:
                        mcap.record(mlog.RX, 0, frame_values(msg))
                    svc.outputs.record_period(0, result, svc.state, svc.cfg.corners)
                    mcap.record(mlog.LOOP, 0, (1, 10.0, 1, 0))
                if zen is not None:
                    zen.publish_estimate(0, svc.published)
                if worker is not None:
                    worker.flush()

            best = min(timeit.repeat(period, number=n // 5, repeat=5)) / (n // 5) * 1e6
            out.setdefault(where, {})[outputs] = best
            svc.close()  # the thread mode's writer drains its queue here
            q.bus.shutdown()
    return out


def zenoh_real_time(seconds: float) -> dict[str, Any]:
    from sim_ecu.ecu import PLANT_MESSAGES
    from sim_ecu.scheduled_bus import ScheduledBus, frame_table

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    cfg = cfg_mod.load(
        overrides={"zenoh": {"enabled": True, "listen": [endpoint], "vehicle_id": "rt"}}
    )
    svc = Service(cfg)
    sc = get_scenario("paper")
    ecu = SimulatedEcu(
        EcuConfig(
            sc, default_sensors(NoiseModel.REALISTIC), cycle_s={n: 1e-3 for n in PLANT_MESSAGES}
        ),
        cached_truth(sc),
    )
    svc.bus = ScheduledBus(frame_table(ecu, svc.mapping.can_filters()))
    svc.open()
    assert svc.zenoh is not None
    sub = subprocess.Popen(
        [sys.executable, str(SUBSCRIBER), endpoint, "vehicle/rt", str(seconds + 3.0)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert sub.stdout is not None and sub.stdout.readline().strip() == "ready"
    wait_matching(svc)
    summary = svc.run(seconds)
    published = svc.zenoh.published
    out, _ = sub.communicate(timeout=120)
    res = json.loads(out.strip().splitlines()[-1])
    received = res["counts"].get("vehicle/rt/friction/FL", 0)
    sent = summary["estimates"]
    return {
        "seconds": seconds,
        "estimate_periods": int(summary["loop"]["wakeups"]),
        "zenoh_puts": published,
        "estimates_received": received,
        "status_received": res["counts"].get("vehicle/rt/status", 0),
        "zenoh_dropped": svc.zenoh.dropped,
        "estimates_computed": sent,
        "loop": summary["loop"],
    }


RT_WORKER = """
import json, resource, sys, tempfile, time
from pathlib import Path
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import Service, apply_realtime
from sim_ecu.scheduled_bus import FrameTable, ScheduledBus
mode, table, seconds = sys.argv[1], Path(sys.argv[2]), float(sys.argv[3])
# The loop on core 0, as `loop.cpu_affinity = [0]` does; a worker process moves off it.
over = {"loop": {"cpu_affinity": [0], "output_worker": "thread" if "thread" in mode else "process"}}
if mode != "plain":
    over["log"] = {"enabled": True, "directory": tempfile.mkdtemp()}
if mode.startswith("both"):
    over["zenoh"] = {"enabled": True, "listen": ["tcp/127.0.0.1:0"], "vehicle_id": "rt"}
cfg = cfg_mod.load(overrides=over)
apply_realtime(0, cfg.loop.cpu_affinity)
svc = Service(cfg)
svc.bus = ScheduledBus(FrameTable.load(table), skew=1e-3)
svc.open()
def cpu_s(who):
    r = resource.getrusage(who)
    return r.ru_utime + r.ru_stime
r0 = cpu_s(resource.RUSAGE_SELF)
t0 = time.monotonic()
s = svc.run(seconds)  # ends with the worker finished and waited for
wall = time.monotonic() - t0
cpu = (cpu_s(resource.RUSAGE_SELF) - r0) / wall
worker_cpu = cpu_s(resource.RUSAGE_CHILDREN) / wall
print(json.dumps({"cpu_fraction": cpu, "worker_cpu_fraction": worker_cpu, "loop": s["loop"],
                  "log": s["log"]}))
"""


def real_time(seconds: float, table: Path) -> dict[str, Any]:
    """The service plain, with the log, with both, each in its own process."""
    import subprocess

    out = {}
    for mode in ("plain", "log", "log-thread", "both", "both-thread"):
        res = subprocess.run(
            [sys.executable, "-c", RT_WORKER, mode, str(table), str(seconds)],
            capture_output=True,
            text=True,
            check=True,
            cwd=ROOT,
        )
        out[mode] = json.loads(res.stdout.strip().splitlines()[-1])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--periods", type=int, default=20000)
    ap.add_argument("--zenoh-seconds", type=float, default=60.0)
    ap.add_argument("--rt-seconds", type=float, default=30.0)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "outputs.json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        pp = per_period(args.periods, Path(tmp))
    print(f"per period, {pp['periods']} periods each, interleaved blocks of {BLOCK}:")
    for name in pp["median_us"]:
        print(
            f"  {name:12s} median {pp['median_us'][name]:6.1f} us  p99 {pp['p99_us'][name]:6.1f} us"
            f"  cost {pp['cost_us'][name]:+6.1f} us"
        )
    with tempfile.TemporaryDirectory() as tmp:
        ho = handover(Path(tmp))
    print("hand-over per period (the loop's own time, best of 5) [us]:")
    for where, row in ho.items():
        print(f"  {where:8s} " + "  ".join(f"{k} {v:5.1f}" for k, v in row.items()))
    zr = zenoh_real_time(args.zenoh_seconds)
    print(
        f"zenoh {zr['seconds']:g} s at 1 kHz: {zr['zenoh_puts']} puts, "
        f"{zr['estimates_received']} estimates received by the subscriber process, "
        f"{zr['status_received']} status, dropped {zr['zenoh_dropped']}"
    )
    from bench.service_bench import make_table

    table = args.out.parent / "frames.npz"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    make_table(table)
    rt = real_time(args.rt_seconds, table)
    print(f"real time, {args.rt_seconds:g} s each:")
    for mode, r in rt.items():
        lp = r["loop"]
        print(
            f"  {mode:11s} CPU {100 * r['cpu_fraction']:5.1f}% (+ worker "
            f"{100 * r['worker_cpu_fraction']:4.1f}%)  lateness p50 "
            f"{lp['lateness_p50_us']:5.0f} us p99 {lp['lateness_p99_us']:6.0f} us  "
            f"missed {lp['overruns']:5.0f}  busy {1e3 * lp['busy_fraction']:5.1f} us/period "
            f"({1e3 * (lp['busy_fraction'] - rt['plain']['loop']['busy_fraction']):+5.1f})"
        )
    out = {"per_period": pp, "handover_us": ho, "zenoh_real_time": zr, "real_time": rt}

    def busy(mode: str) -> float:
        return float(rt[mode]["loop"]["busy_fraction"])

    targets = {
        # The loop's own time on each output (the default worker process), timed alone.
        "mcap_handover_le_50us": ho["process"]["log"] <= TARGET_MCAP_US,
        "zenoh_handover_le_20us": ho["process"]["zenoh"] <= TARGET_ZENOH_US,
        # Back to back with the workers and subscribers competing for the 2 cores.
        "mcap_cost_le_50us": pp["cost_us"]["mcap"] <= TARGET_MCAP_US,
        "zenoh_cost_le_20us": pp["cost_us"]["zenoh"] <= TARGET_ZENOH_US,
        # In real time at 1 kHz: the loop's mean busy time per period, against the plain loop.
        "real_time_log_cost_le_50us": 1e3 * (busy("log") - busy("plain")) <= TARGET_MCAP_US,
        "real_time_zenoh_cost_le_20us": 1e3 * (busy("both") - busy("log")) <= TARGET_ZENOH_US,
        # One estimate per period; the subscriber must have every one.
        "zenoh_zero_loss": zr["estimates_received"] >= zr["estimate_periods"],
    }
    return finish(out, args.out, targets)


if __name__ == "__main__":
    sys.exit(main())
