"""How many frames per second the receive path absorbs at 1 kHz before it falls behind.

    python bench/rx_capacity.py [--seconds 5] [--out bench/results/rx_capacity.json]

The service runs in real time (its own process, loop on core 0, nothing else in it) on
the simulated ECU's frames released on the clock by an in-process bus
(`sim_ecu.scheduled_bus.ScheduledBus`), with the mapped input messages sent ever faster
(each frame a valid one: counters advance, checksums hold, so every frame takes the
whole decode and check path). For each rate: frames due by the end, frames drained,
the backlog left, missed periods, wake-up lateness and the loop's busy time per period.
The receive path keeps up at a rate when every frame due by the last deadline was drained and
the loop's work stays under 90% of the period (a missed period is caught up: the next
wake-up drains what came meanwhile, up to 2000 frames). The highest such rate is given
as a multiple of what the service needs (its mapped messages at 1 kHz), with the missed
periods beside it.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._report import finish  # noqa: E402

CYCLES_MS = (1.0, 0.25, 0.1, 0.06, 0.05, 0.04, 0.03, 0.025)
TARGET_RATIO = 1.0

WORKER = """
import json, sys, time
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.adapters.can.mapping import resolve
from estimator_svc.runtime.service import Service, apply_realtime
from sim_ecu.ecu import PLANT_MESSAGES, EcuConfig, SimulatedEcu, cached_truth
from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario
from sim_ecu.scheduled_bus import ScheduledBus, frame_table
cycle_s, seconds = float(sys.argv[1]) * 1e-3, float(sys.argv[2])
cfg = cfg_mod.load(overrides={"loop": {"cpu_affinity": [0]}})
apply_realtime(0, cfg.loop.cpu_affinity)
mapping = resolve(cfg.can_spec())
sc = get_scenario("paper")
mapped = {m.db.name for m in mapping.rx.values()}
cycles = {n: (cycle_s if n in mapped else 1e3) for n in PLANT_MESSAGES}
ecu = SimulatedEcu(EcuConfig(sc, default_sensors(NoiseModel.REALISTIC), cycle_s=cycles),
                   cached_truth(sc))
table = frame_table(ecu, mapping.can_filters())
svc = Service(cfg, mapping=mapping)
bus = ScheduledBus(table)
svc.bus = bus
svc.open()
bus.start()
s = svc.run(seconds)
# Frames due by the last period's deadline: the last wake-up drained them all, if it kept up.
last_deadline_ns = svc.keeper.t0_ns + svc.keeper.index * svc.keeper.period_ns
elapsed = (last_deadline_ns - bus._t0_ns) * 1e-9
due = int((table.t_s <= elapsed).sum())
print(json.dumps({
    "cycle_ms": cycle_s * 1e3,
    "mapped_messages": len(mapping.rx),
    "frames_per_s": len(mapping.rx) / cycle_s,
    "due": due,
    "drained": s["rx"]["frames"],
    "accepted": s["rx"]["accepted"],
    "bad_frames": s["rx"]["bad_frames"],
    "loop": s["loop"],
}))
"""


def run_rate(cycle_ms: float, seconds: float) -> dict[str, Any]:
    res = subprocess.run(
        [sys.executable, "-c", WORKER, str(cycle_ms), str(seconds)],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    out: dict[str, Any] = json.loads(res.stdout.strip().splitlines()[-1])
    per_period = out["frames_per_s"] * 1e-3
    periods = out["loop"]["wakeups"] + out["loop"]["overruns"]
    out["backlog"] = out["due"] - out["drained"]
    out["missed_fraction"] = out["loop"]["overruns"] / max(1, periods)
    # Nothing left behind (a real bus would overflow the socket's queue and drop): every
    # frame due by the last deadline was drained, give or take a period's worth (the
    # schedule's clock starts a little before the loop's).
    # And the loop has time left: a period's work (mostly draining) under 90% of the
    # period. Beyond, a missed period is caught up at the next wake-up only while the work
    # fits on average; a real socket's queue overflows (drops) once it does not.
    out["keeps_up"] = out["backlog"] <= per_period + 1 and out["loop"]["busy_fraction"] < 0.9
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "rx_capacity.json")
    args = ap.parse_args()
    rows = []
    print(
        f"{'frames/s':>9s} {'due':>8s} {'drained':>8s} {'backlog':>8s} {'missed':>7s} "
        f"{'p99 us':>7s} {'busy us':>8s}  keeps up"
    )
    for cycle_ms in CYCLES_MS:
        r = run_rate(cycle_ms, args.seconds)
        rows.append(r)
        lp = r["loop"]
        print(
            f"{r['frames_per_s']:9.0f} {r['due']:8d} {r['drained']:8d} {r['backlog']:8d} "
            f"{100 * r['missed_fraction']:6.2f}% {lp['lateness_p99_us']:7.0f} "
            f"{1e3 * lp['busy_fraction']:8.1f}  {'yes' if r['keeps_up'] else 'no'}"
        )
    need = rows[0]["mapped_messages"] * 1000.0
    ok = [r["frames_per_s"] for r in rows if r["keeps_up"]]
    best = max(ok) if ok else 0.0
    # And with the loop's timing intact: no more missed periods than 2% (this VM's plain
    # loop misses 0.5-1.5% at 1 kHz).
    timely = [r["frames_per_s"] for r in rows if r["keeps_up"] and r["missed_fraction"] <= 0.02]
    best_timely = max(timely) if timely else 0.0
    print(
        f"absorbs {best:.0f} frames/s at 1 kHz without leaving any behind: {best / need:.1f}x "
        f"the {need:.0f} frames/s the service needs; {best_timely:.0f} frames/s "
        f"({best_timely / need:.1f}x) with at most 2% of the periods missed"
    )
    out = {
        "rows": rows,
        "needed_frames_per_s": need,
        "capacity_frames_per_s": best,
        "capacity_timely_frames_per_s": best_timely,
    }
    return finish(
        out, args.out, {"absorbs_what_the_service_needs": best_timely / need >= TARGET_RATIO}
    )


if __name__ == "__main__":
    sys.exit(main())
