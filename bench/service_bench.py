"""Service benchmark: latency, loop timing, CPU and memory, and accuracy over the bus.

    python bench/service_bench.py [--seconds 60] [--soak-minutes 10] [--uml] [--quick]
                                  [--out bench/results/service.json]

Each timing figure comes from a separate process running the service alone
on a `ScheduledBus`: the simulated ECU's frames (all six plant messages at
1 kHz, filtered as the kernel would) released at their send times, with no
sender thread in the process. The other core is kept busy by a spinning
process pinned to it; the service is pinned to core 0.

1. Loop at 1 kHz for ``--seconds`` with and without SCHED_FIFO: wake-up
   lateness p50/p99/max, missed periods; end-to-end latency from a wheel
   speed frame's arrival to the estimate frame that used it; CPU as a
   fraction of one core.
2. The same latency with the ECU in a thread of the same process on
   python-can's virtual bus (``estimator-svc demo``'s set-up).
3. RSS over a ``--soak-minutes`` run, sampled every 10 s; flat means the
   last sample is within 1 MB of the one at 20 s (after start-up).

Next to the service, a bare loop on the same deadlines with no work runs in
the same conditions: what the platform itself gives (lateness, missed
periods, and the CPU that 1000 wake-ups a second cost on this VM).
4. With ``--uml``: the service and sim-ecu at 1 ms inside user-mode-linux on
   real vcan, for reference (not real time there).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGET_LATENCY_MARGIN_MS = 0.5
TARGET_FIFO_P99_US = 200.0
TARGET_CPU_FRACTION = 0.25
TARGET_RSS_MB = 80.0
RSS_SAMPLE_S = 10.0
CLOCK_SKEW = 1e-3
"""The ECU's clock runs 0.1% fast: its frames sweep through the service's period once a
second, so the latency covers every phase instead of one fixed offset."""


def _cpu_s() -> float:
    """CPU time of this process so far, user and system [s]."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def make_table(path: Path, extra_frames_per_s: float = 0.0) -> None:
    """Encode the simulated ECU's frames (all six plant messages at 1 kHz) for the workers,
    filtered like the service's kernel filters."""
    from estimator_svc.adapters.can.mapping import resolve
    from estimator_svc.runtime import config as cfg_mod
    from sim_ecu.ecu import PLANT_MESSAGES, EcuConfig, SimulatedEcu, cached_truth
    from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario
    from sim_ecu.scheduled_bus import frame_table

    sc = get_scenario("paper")
    ecu = SimulatedEcu(
        EcuConfig(
            sc, default_sensors(NoiseModel.REALISTIC), cycle_s={n: 1e-3 for n in PLANT_MESSAGES}
        ),
        cached_truth(sc),
    )
    filters = resolve(cfg_mod.load().can_spec()).can_filters()
    frame_table(ecu, filters, extra_frames_per_s).save(path)


def worker(table_path: Path, seconds: float, fifo: bool, cpu: int | None) -> dict[str, Any]:
    """Run the service alone on the scheduled frames and report its own figures."""
    from estimator_svc.runtime import config as cfg_mod
    from estimator_svc.runtime.ratekeeper import set_realtime
    from estimator_svc.runtime.service import Service
    from sim_ecu.scheduled_bus import FrameTable, ScheduledBus

    problems = set_realtime(50 if fifo else 0, (cpu,) if cpu is not None else ())
    svc = Service(cfg_mod.load(), bus=None)
    table = FrameTable.load(table_path)
    bus = ScheduledBus(table, skew=CLOCK_SKEW)
    svc.bus = bus
    rss: list[tuple[float, float]] = []
    done = threading.Event()
    t0 = time.monotonic()

    def sample() -> None:
        # A thread that wakes every 10 s: the loop itself does no extra work.
        while not done.wait(RSS_SAMPLE_S):
            rss.append((time.monotonic() - t0, _rss_mb()))

    sampler = threading.Thread(target=sample, daemon=True)
    rss.append((0.0, _rss_mb()))
    sampler.start()
    c0 = _cpu_s()
    bus.start()
    summary = svc.run(seconds)
    wall = time.monotonic() - t0
    done.set()
    cpu_s = _cpu_s() - c0
    return {
        "seconds": wall,
        "fifo": fifo,
        "problems": problems,
        "cpu_fraction": cpu_s / wall,
        "rss_mb": rss,
        "rss_after_run_mb": _rss_mb(),
        "loop": summary["loop"],
        "latency_ms": summary.get("latency_ms"),
        "rx": summary["rx"],
        "estimates": summary["estimates"],
        "frames_offered_per_s": table.offered_per_s,
        "frames_received_per_s": summary["rx"]["frames"] / wall,
    }


def bare_worker(seconds: float, fifo: bool, cpu: int | None) -> dict[str, Any]:
    """The same 1 kHz deadlines with no work at all: what the platform gives."""
    from estimator_svc.runtime.ratekeeper import Ratekeeper, set_realtime, set_timer_slack_ns

    problems = set_realtime(50 if fifo else 0, (cpu,) if cpu is not None else ())
    set_timer_slack_ns(1)
    rk = Ratekeeper(1e-3)
    c0 = _cpu_s()
    t0 = time.monotonic()
    rk.start()
    n = int(round(seconds * 1000))
    while rk.index < n:
        rk.wait()
    wall = time.monotonic() - t0
    cpu_s = _cpu_s() - c0
    return {
        "seconds": wall,
        "fifo": fifo,
        "problems": problems,
        "cpu_fraction": cpu_s / wall,
        "loop": rk.stats(),
    }


def _spawn_worker(table: Path | None, seconds: float, fifo: bool, busy: bool) -> dict[str, Any]:
    spinner = None
    if busy and (os.cpu_count() or 1) > 1:
        spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        os.sched_setaffinity(spinner.pid, {1})
    try:
        argv = [
            sys.executable,
            __file__,
            "--worker",
            str(table) if table is not None else "bare",
            "--seconds",
            str(seconds),
            "--cpu",
            "0",
        ]
        if fifo:
            argv.append("--fifo")
        out = subprocess.run(argv, capture_output=True, text=True, check=True, cwd=ROOT)
        return json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        if spinner is not None:
            spinner.kill()
            spinner.wait()


def in_process_ecu(seconds: float) -> dict[str, Any]:
    """The demo's set-up: ECU thread and service thread on python-can's virtual bus."""
    from estimator_svc.apps.bus_run import run_on_virtual_bus
    from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario

    run = run_on_virtual_bus(get_scenario("paper"), default_sensors(NoiseModel.REALISTIC), seconds)
    return {"loop": run.summary["loop"], "latency_ms": run.summary.get("latency_ms")}


def in_uml(seconds: float) -> dict[str, Any]:
    """Service and sim-ecu at 1 ms on real vcan inside user-mode-linux (for reference)."""
    from tests.hil.uml import GUEST_RESULTS_DIR, run_in_uml

    results = ROOT / "bench" / "results" / "uml"
    results.mkdir(parents=True, exist_ok=True)
    cfg = results / "svc.toml"
    cfg.write_text('[bus]\ninterface = "socketcan"\nchannel = "vcan0"\n')
    script = (
        f"cd {ROOT} && (python -m estimator_svc run --config {GUEST_RESULTS_DIR}/svc.toml "
        f"--stats-out {GUEST_RESULTS_DIR}/stats.json --log-level WARNING &) && sleep 3 && "
        f"python -m sim_ecu.cli run --scenario paper --duration {seconds} --quiet && "
        "sleep 0.5 && pkill -TERM -f 'estimator_svc run' && sleep 2"
    )
    res = run_in_uml(["sh", "-c", script], results_dir=results, cwd=ROOT, timeout_s=300)
    stats_path = results / "stats.json"
    if res.returncode is None or not stats_path.exists():
        return {"error": res.describe() if hasattr(res, "describe") else "no result"}
    s = json.loads(stats_path.read_text())
    return {"loop": s["loop"], "latency_ms": s.get("latency_ms"), "estimates": s["estimates"]}


def _save(path: Path, out: dict[str, Any]) -> None:
    """Write what is measured so far (a long run keeps its figures if a later part fails)."""
    path.write_text(json.dumps(out, indent=2) + "\n")


def _fmt(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--soak-minutes", type=float, default=10.0)
    ap.add_argument("--uml", action="store_true")
    ap.add_argument("--quick", action="store_true", help="10 s runs, 1 min soak")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "service.json")
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--fifo", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--cpu", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        if str(args.worker) == "bare":
            print(json.dumps(bare_worker(args.seconds, args.fifo, args.cpu)))
        else:
            print(json.dumps(worker(args.worker, args.seconds, args.fifo, args.cpu)))
        return 0
    seconds = 10.0 if args.quick else args.seconds
    soak_s = 60.0 if args.quick else 60.0 * args.soak_minutes
    out: dict[str, Any] = {"period_ms": 1.0}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    table = args.out.parent / "frames.npz"
    make_table(table)
    print(f"loop runs: {seconds:g} s each, other core busy, service pinned to core 0")
    out["normal"] = _spawn_worker(table, seconds, fifo=False, busy=True)
    out["fifo"] = _spawn_worker(table, seconds, fifo=True, busy=True)
    out["bare_normal"] = _spawn_worker(None, seconds, fifo=False, busy=True)
    out["bare_fifo"] = _spawn_worker(None, seconds, fifo=True, busy=True)
    _save(args.out, out)
    print(
        f"{'run':11s} {'p50 us':>7s} {'p99 us':>7s} {'max us':>8s} {'missed':>6s} "
        f"{'lat p50':>8s} {'lat p99':>8s} {'cpu':>6s}"
    )
    for key in ("normal", "fifo", "bare_normal", "bare_fifo"):
        r = out[key]
        lp, lat = r["loop"], r.get("latency_ms") or {}
        print(
            f"{key:11s} {lp['lateness_p50_us']:7.0f} {lp['lateness_p99_us']:7.0f} "
            f"{lp['lateness_max_us']:8.0f} {lp['overruns']:6.0f} {_fmt(lat.get('p50')):>8s} "
            f"{_fmt(lat.get('p99')):>8s} {100 * r['cpu_fraction']:5.1f}%"
            + (f"  ({'; '.join(r['problems'])})" if r["problems"] else "")
        )
    out["in_process_ecu"] = in_process_ecu(9.0)
    lat = out["in_process_ecu"]["latency_ms"] or {}
    print(
        f"ECU thread in the same process (virtual bus): latency p50/p99 "
        f"{_fmt(lat.get('p50'))}/{_fmt(lat.get('p99'))} ms, "
        f"missed {out['in_process_ecu']['loop']['overruns']:.0f}"
    )
    _save(args.out, out)
    print(f"soak: {soak_s / 60:g} min for RSS")
    out["soak"] = _spawn_worker(table, soak_s, fifo=False, busy=False)
    rss = np.array([r for _, r in out["soak"]["rss_mb"]])
    print(
        f"RSS first/last/max {rss[0]:.1f}/{rss[-1]:.1f}/{rss.max():.1f} MB over "
        f"{out['soak']['seconds'] / 60:.1f} min; CPU {100 * out['soak']['cpu_fraction']:.1f}%"
    )
    _save(args.out, out)
    if args.uml:
        out["uml"] = in_uml(3.0)
        u = out["uml"]
        if "error" not in u:
            print(
                f"inside UML (1 ms, real vcan): latency p50/p99 {_fmt(u['latency_ms']['p50'])}/"
                f"{_fmt(u['latency_ms']['p99'])} ms, missed {u['loop']['overruns']:.0f}"
            )
        else:
            print(f"inside UML: {u['error']}")
    checks = {
        "latency_p99_le_period_plus_0p5ms": (out["normal"]["latency_ms"] or {}).get("p99", 1e9)
        <= 1.0 + TARGET_LATENCY_MARGIN_MS,
        "fifo_zero_missed": out["fifo"]["loop"]["overruns"] == 0,
        "fifo_p99_le_200us": out["fifo"]["loop"]["lateness_p99_us"] <= TARGET_FIFO_P99_US,
        "cpu_le_25pct": out["normal"]["cpu_fraction"] <= TARGET_CPU_FRACTION,
        "cpu_minus_bare_loop_le_25pct": out["normal"]["cpu_fraction"]
        - out["bare_normal"]["cpu_fraction"]
        <= TARGET_CPU_FRACTION,
        "rss_le_80mb": float(rss.max()) <= TARGET_RSS_MB,
        "rss_flat_1mb": float(rss[-1] - rss[min(2, rss.size - 1)]) <= 1.0
        if rss.size > 2
        else False,
    }
    from bench._report import finish

    return finish(out, args.out, checks)


if __name__ == "__main__":
    sys.exit(main())
