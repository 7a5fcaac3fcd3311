"""Cost of the outputs: MCAP logging and Zenoh publishing, per loop period, side by side.

    python bench/outputs_bench.py [--periods 20000] [--zenoh-seconds 60]
                                  [--out bench/results/outputs.json]

1. Per-period cost: the service's period run back to back (the simulated ECU's
   three 1 ms frames queued before each, no sleeping) with nothing, the MCAP log,
   Zenoh (a subscriber process connected) and both; the median time per period
   and its difference to the plain one, from interleaved blocks so that drifts of
   the shared machine fall on all four alike. The MCAP writer thread runs as in
   the service, so its share of the interpreter is in the figure.
2. Zenoh at 1 kHz for ``--zenoh-seconds``: the service on the scheduled ECU
   frames in real time, a subscriber in a separate process counting what arrives.
3. In real time for ``--rt-seconds`` each, in separate processes pinned to core 0: the
   service plain, with the MCAP log, and with the log and Zenoh; CPU, wake-up lateness,
   missed periods (what the writer and publisher threads cost the loop).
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
from estimator_svc import config as cfg_mod  # noqa: E402
from estimator_svc.service import Service  # noqa: E402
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


def per_period(periods: int, log_dir: Path) -> dict[str, Any]:
    sc = get_scenario("paper")
    ecu = SimulatedEcu(EcuConfig(sc, default_sensors(NoiseModel.REALISTIC)), cached_truth(sc))
    n_frames = int(sc.duration_s * 1000)
    frames = [
        [ecu.frame(n, k * 1e-3) for n in ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront")]
        for k in range(n_frames)
    ]
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    variants = {
        "plain": {},
        "mcap": {"log": {"enabled": True, "directory": str(log_dir)}},
        "zenoh": {"zenoh": {"enabled": True, "listen": [endpoint], "vehicle_id": "bench"}},
        "both": {
            "log": {"enabled": True, "directory": str(log_dir)},
            "zenoh": {
                "enabled": True,
                "listen": [f"tcp/127.0.0.1:{_free_port()}"],
                "vehicle_id": "bench2",
            },
        },
    }
    services = {}
    for name, over in variants.items():
        q = _Queued()
        svc = Service(cfg_mod.load(overrides=over), bus=q.bus)  # type: ignore[arg-type]
        svc.open()
        services[name] = (svc, q.bus)
    subs = []
    for name in ("zenoh", "both"):
        svc = services[name][0]
        assert svc.zenoh is not None
        ep = svc.cfg.zenoh.listen[0]
        base = f"{svc.cfg.zenoh.prefix}/{svc.cfg.zenoh.vehicle_id}"
        p = subprocess.Popen(
            [sys.executable, str(SUBSCRIBER), ep, base, "3600"],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        pub = svc.zenoh._pubs[svc.zenoh.key_estimate]
        t_end = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < t_end:
            time.sleep(0.05)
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
    for svc, _ in services.values():
        svc.close()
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
    pub = svc.zenoh._pubs[svc.zenoh.key_estimate]
    while not pub.matching_status.matching:
        time.sleep(0.05)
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
from estimator_svc import config as cfg_mod
from estimator_svc.ratekeeper import set_realtime
from estimator_svc.service import Service
from sim_ecu.scheduled_bus import FrameTable, ScheduledBus
set_realtime(0, (0,))
mode, table, seconds = sys.argv[1], Path(sys.argv[2]), float(sys.argv[3])
over = {}
if mode in ("log", "both"):
    over["log"] = {"enabled": True, "directory": tempfile.mkdtemp()}
if mode == "both":
    over["zenoh"] = {"enabled": True, "listen": ["tcp/127.0.0.1:0"], "vehicle_id": "rt"}
svc = Service(cfg_mod.load(overrides=over))
svc.bus = ScheduledBus(FrameTable.load(table), skew=1e-3)
svc.open()
r0 = resource.getrusage(resource.RUSAGE_SELF)
t0 = time.monotonic()
s = svc.run(seconds)
wall = time.monotonic() - t0
r1 = resource.getrusage(resource.RUSAGE_SELF)
cpu = (r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime) / wall
print(json.dumps({"cpu_fraction": cpu, "loop": s["loop"], "log": s["log"]}))
"""


def real_time(seconds: float, table: Path) -> dict[str, Any]:
    """The service plain, with the log, with both, each in its own process."""
    import subprocess

    out = {}
    for mode in ("plain", "log", "both"):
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
            f"  {name:6s} median {pp['median_us'][name]:6.1f} us  p99 {pp['p99_us'][name]:6.1f} us"
            f"  cost {pp['cost_us'][name]:+6.1f} us"
        )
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
            f"  {mode:6s} CPU {100 * r['cpu_fraction']:5.1f}%  lateness p99 "
            f"{lp['lateness_p99_us']:6.0f} us  missed {lp['overruns']:5.0f}"
        )
    out = {"per_period": pp, "zenoh_real_time": zr, "real_time": rt}
    targets = {
        "mcap_cost_le_50us": pp["cost_us"]["mcap"] <= TARGET_MCAP_US,
        "zenoh_cost_le_20us": pp["cost_us"]["zenoh"] <= TARGET_ZENOH_US,
        # One estimate per period; the subscriber must have every one.
        "zenoh_zero_loss": zr["estimates_received"] >= zr["estimate_periods"],
    }
    return finish(out, args.out, targets)


if __name__ == "__main__":
    sys.exit(main())
