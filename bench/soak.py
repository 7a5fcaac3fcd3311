"""Soak on real vcan inside user-mode-linux: the service under all inputs plus unrelated traffic.

    python bench/soak.py [--minutes 10] [--cycle-ms 1] [--period-ms 1] [--unrelated 2000]
                         [--out bench/results/soak.json]

Inside a UML guest (`tests/hil/uml.py`): the service (log and Zenoh on, kernel filters on),
sim-ecu sending every plant message at ``--cycle-ms`` (the paper scenario repeated) and
``bench/can_traffic.py`` adding ``--unrelated`` frames/s on an ID nobody maps (in 10 ms
bursts of one system call: ``cangen``'s call per frame starved the guest). RSS of the
service and of its output worker every 10 s; at the end the ECU's sent counts against what
the service received (every mapped frame received, rejected, or counted missing from the
4-bit counter sequence), its exit status, restarts and loop figures. Memory drift is taken
over the last 10 minutes, never from before the first minute: a soak longer than 11
minutes leaves the start-up's warm-up out. The guest's system calls cost 40-300 us each
(bench/uml_syscalls.py), so the rates it can carry are lower than a real kernel's; the
table says what it carried.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._report import finish  # noqa: E402

GUEST = r"""
import json, os, signal, subprocess, sys, time
from pathlib import Path
res = Path(sys.argv[1]); minutes, cycle_ms, period_ms, unrelated = map(float, sys.argv[2:6])
work = Path("/run/soak"); work.mkdir()
cfg = work / "svc.toml"
timeout = max(10 * cycle_ms, 2 * period_ms)
cfg.write_text("\n".join([
    "[bus]", 'interface = "socketcan"', 'channel = "vcan0"',
    "[loop]", f"period_ms = {period_ms}",
    *[f"[inputs.{n}]\ntimeout_ms = {timeout}" for n in ("vehicle_speed", "wheel_speed", "brake")],
    "[log]", "enabled = true", f'directory = "{work}/logs"',
    "[zenoh]", "enabled = true", 'listen = ["tcp/127.0.0.1:7447"]',
]) + "\n")
py = sys.executable
svc_log = open(res / "service.log", "wb")
svc = subprocess.Popen([py, "-m", "estimator_svc", "run", "--config", str(cfg),
                        "--stats-out", str(res / "stats.json")], stdout=svc_log, stderr=svc_log)
time.sleep(8)
ecu = subprocess.Popen([py, "-m", "sim_ecu.cli", "run", "--scenario", "paper",
                        "--interface", "socketcan", "--channel", "vcan0",
                        "--all-cycles-ms", str(cycle_ms), "--duration", str(minutes * 60 + 5)],
                       stdout=subprocess.PIPE, stderr=open(res / "ecu.err", "wb"))
gen = subprocess.Popen([py, str(Path.cwd() / "bench" / "can_traffic.py"), "vcan0", "--rate",
                        str(unrelated), "--id", "0x555"],
                       stdout=subprocess.PIPE) if unrelated > 0 else None

def rss_kb(pid):
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None

def worker_pid():
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                cmdline = open(f"/proc/{p}/cmdline", "rb").read()
                if b"estimator_svc.adapters.output_worker" in cmdline:
                    return int(p)
            except OSError:
                pass

samples = []
t0 = time.monotonic()
wpid = None
while time.monotonic() - t0 < minutes * 60:
    time.sleep(10)
    wpid = wpid or worker_pid()
    t = round(time.monotonic() - t0, 1)
    samples.append((t, rss_kb(svc.pid), rss_kb(wpid) if wpid else None))
    if svc.poll() is not None:
        break
ecu.send_signal(signal.SIGINT)
ecu_out, _ = ecu.communicate(60)
unrelated_sent = None
if gen is not None:
    gen.terminate()
    unrelated_sent = json.loads(gen.communicate(10)[0].decode().strip().splitlines()[-1])
time.sleep(0.5)
alive = svc.poll() is None
svc.send_signal(signal.SIGTERM)
svc.wait(60)
(res / "soak_guest.json").write_text(json.dumps({
    "service_alive_at_end": alive, "service_exit": svc.returncode,
    "ecu": json.loads(ecu_out.decode().strip().splitlines()[-1]) if ecu_out.strip() else None,
    "rss_kb": samples, "unrelated": unrelated_sent,
}))
"""


def _drift(samples: list[tuple[float, int]], t_base: float) -> tuple[float, float, float]:
    """RSS [kB] at the first sample from ``t_base`` on, at the last, and the relative drift."""
    if not samples:
        return 0.0, 0.0, float("nan")
    base = next((v for t, v in samples if t >= t_base), samples[0][1])
    last = samples[-1][1]
    return base, last, (last - base) / base if base else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--cycle-ms", type=float, default=1.0)
    ap.add_argument("--period-ms", type=float, default=1.0)
    ap.add_argument("--unrelated", type=float, default=2000.0)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "soak.json")
    args = ap.parse_args()
    from tests.hil.uml import GUEST_RESULTS_DIR, run_in_uml

    results = args.out.parent / "soak"
    results.mkdir(parents=True, exist_ok=True)
    guest = results / "soak_guest.py"
    guest.write_text(GUEST)
    res = run_in_uml(
        [
            sys.executable,
            f"{GUEST_RESULTS_DIR}/soak_guest.py",
            GUEST_RESULTS_DIR,
            str(args.minutes),
            str(args.cycle_ms),
            str(args.period_ms),
            str(args.unrelated),
        ],
        results_dir=results,
        cwd=ROOT,
        env={"PYTHONPATH": str(ROOT)},
        timeout_s=args.minutes * 60 + 600,
    )
    g_path, s_path = results / "soak_guest.json", results / "stats.json"
    if not g_path.exists() or not s_path.exists():
        print(res.stdout[-3000:], res.stderr[-3000:], res.console[-3000:])
        return 1
    g: dict[str, Any] = json.loads(g_path.read_text())
    s: dict[str, Any] = json.loads(s_path.read_text())
    mapped = ("VehicleSpeed", "WheelSpeedsFront", "BrakeTorqueFront")
    sent = sum(int(g["ecu"]["sent"].get(n, 0)) for n in mapped) if g["ecu"] else 0
    rx = s["rx"]
    accounted = rx["frames"] + rx["lost_frames"]
    service = [(t, a) for t, a, _ in g["rss_kb"] if a]
    worker = [(t, w) for t, _, w in g["rss_kb"] if w]
    # Drift over the last 10 minutes, after the first minute at the least (a longer soak
    # leaves the start-up's warm-up out of it).
    t_base = max(60.0, (service[-1][0] if service else 0.0) - 600.0)
    base, last, drift = _drift(service, t_base)
    w_base, w_last, w_drift = _drift(worker, t_base)
    print(
        f"soak {args.minutes:g} min in UML: inputs every {args.cycle_ms:g} ms, loop "
        f"{args.period_ms:g} ms, {args.unrelated:g} unrelated frames/s"
    )
    print(
        f"  service alive at the end: {g['service_alive_at_end']}, exit {g['service_exit']}, "
        f"observer restarts {s['restarts']}, bus lost {s['bus']['lost']}"
    )
    if g.get("unrelated"):
        u = g["unrelated"]
        print(f"  unrelated frames sent {u['sent']} (ENOBUFS {u['enobufs']})")
    print(
        f"  mapped frames sent {sent}, received {rx['frames']}, counted missing "
        f"{rx['lost_frames']}: accounted {accounted} ({accounted - sent:+d})"
    )
    loop = s["loop"]
    print(
        f"  loop missed {loop['overruns']:.0f} of {loop['wakeups'] + loop['overruns']:.0f} "
        f"periods, latest wake-up {loop['lateness_max_us'] / 1000:.0f} ms late; input "
        f"timeouts {rx['timeouts']}"
    )
    print(
        f"  RSS {base / 1024:.1f} MB at {t_base / 60:.1f} min -> {last / 1024:.1f} MB "
        f"({100 * drift:+.2f}%)"
    )
    if worker:
        print(
            f"  output worker RSS {w_base / 1024:.1f} MB at {t_base / 60:.1f} min -> "
            f"{w_last / 1024:.1f} MB ({100 * w_drift:+.2f}%)"
        )
    out = {"args": vars(args) | {"out": str(args.out)}, "guest": g, "stats": s}
    targets = {
        "no_crash": bool(g["service_alive_at_end"]) and g["service_exit"] == 0,
        # The estimator never had to start over (a stall beyond max_catch_up periods).
        "no_observer_restart": s["restarts"] == 0,
        "rss_drift_lt_1pct": abs(drift) < 0.01,
        "worker_rss_drift_lt_1pct": abs(w_drift) < 0.01,
        "every_input_frame_accounted": accounted == sent,
    }
    return finish(out, args.out, targets)


if __name__ == "__main__":
    sys.exit(main())
