"""Playback throughput, next to the bare cost of reading and decoding the same log.

    python bench/playback_bench.py [--minutes 10] [--fleet 8] [--fleet-seconds 60]
                                   [--out bench/results/playback.json]

1. A candump log of ``--minutes`` at 1 kHz (vehicle speed, front and rear wheel
   speeds, front brake torque: 4000 frames/s, about 2.4 M frames in 10 minutes)
   from the simulated ECU. In one run: python-can's reader alone, reader plus
   cantools decoding of every frame, and ``playback`` (the service's period over
   every 1 ms of the log); frames per second and multiples of real time.
2. ``--fleet`` logs of ``--fleet-seconds`` each, played back one after the other
   and on all local cores (``--jobs``); the speed-up.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import can  # noqa: E402
import cantools  # noqa: E402

from bench._report import finish  # noqa: E402
from estimator_svc.apps.playback import periods_of, play_many, replay  # noqa: E402
from estimator_svc.runtime import config as cfg_mod  # noqa: E402
from sim_ecu.ecu import PLANT_MESSAGES, EcuConfig, SimulatedEcu, cached_truth  # noqa: E402
from sim_ecu.scenarios import NoiseModel, default_sensors, get_scenario  # noqa: E402
from sim_ecu.scheduled_bus import frame_table  # noqa: E402

MESSAGES = ("VehicleSpeed", "WheelSpeedsFront", "WheelSpeedsRear", "BrakeTorqueFront")
TARGET_REALTIME = 100.0
TARGET_VS_DECODE = 3.0
TARGET_SPEEDUP = 1.8


def write_log(path: Path, seconds: float) -> int:
    """A candump log of the ECU's 1 kHz frames, the scenario repeated to fill ``seconds``."""
    sc = get_scenario("paper")
    cycles = {name: (1e-3 if name in MESSAGES else 1e3) for name in PLANT_MESSAGES}
    ecu = SimulatedEcu(
        EcuConfig(sc, default_sensors(NoiseModel.REALISTIC), cycle_s=cycles), cached_truth(sc)
    )
    table = frame_table(ecu)
    keep = [i for i, fid in enumerate(table.ids.tolist()) if fid in (0x100, 0x101, 0x102, 0x110)]
    t0 = 1_700_000_000.0
    n = 0
    with path.open("w") as f:
        rep = 0
        while True:
            for i in keep:
                t = table.t_s[i] + rep * table.span_s
                if t >= seconds:
                    return n
                data = table.data[i].tobytes().hex().upper()
                f.write(f"({t0 + t:.6f}) can0 {int(table.ids[i]):03X}#{data}\n")
                n += 1
            rep += 1


def read_only(path: Path) -> float:
    t = time.perf_counter()
    for _ in can.LogReader(str(path)):
        pass
    return time.perf_counter() - t


def read_decode(path: Path) -> float:
    db = cantools.database.load_file(str(ROOT / "dbc" / "friction_estimator.dbc"), strict=True)
    t = time.perf_counter()
    for msg in can.LogReader(str(path)):
        db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--fleet", type=int, default=8)
    ap.add_argument("--fleet-seconds", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "playback.json")
    args = ap.parse_args()
    out: dict[str, Any] = {}
    cfg = cfg_mod.load()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "drive.log"
        seconds = 60.0 * args.minutes
        frames = write_log(log, seconds)
        t_read = read_only(log)
        t_decode = read_decode(log)
        t = time.perf_counter()
        records = replay(cfg, periods_of(log, cfg.loop.period_s))
        t_play = time.perf_counter() - t
        out["single"] = {
            "log_seconds": seconds,
            "frames": frames,
            "periods": len(records),
            "read_s": t_read,
            "read_decode_s": t_decode,
            "playback_s": t_play,
            "playback_frames_per_s": frames / t_play,
            "playback_x_realtime": seconds / t_play,
            "read_decode_x_realtime": seconds / t_decode,
            "playback_over_read_decode": t_play / t_decode,
        }
        s = out["single"]
        print(f"{frames} frames, {seconds / 60:g} min of log:")
        print(f"  read only        {t_read:7.1f} s  {seconds / t_read:6.1f}x real time")
        print(f"  read + decode    {t_decode:7.1f} s  {seconds / t_decode:6.1f}x real time")
        print(
            f"  playback         {t_play:7.1f} s  {s['playback_x_realtime']:6.1f}x real time, "
            f"{s['playback_frames_per_s']:.0f} frames/s, {s['playback_over_read_decode']:.2f}x "
            "read + decode"
        )
        fleet = [Path(tmp) / f"car{i}.log" for i in range(args.fleet)]
        for p in fleet:
            write_log(p, args.fleet_seconds)
        jobs = os.cpu_count() or 1
        t = time.perf_counter()
        play_many(fleet, None, Path(tmp) / "serial", 1)
        t_serial = time.perf_counter() - t
        t = time.perf_counter()
        play_many(fleet, None, Path(tmp) / "parallel", jobs)
        t_par = time.perf_counter() - t
        out["fleet"] = {
            "logs": args.fleet,
            "log_seconds": args.fleet_seconds,
            "jobs": jobs,
            "serial_s": t_serial,
            "parallel_s": t_par,
            "speedup": t_serial / t_par,
        }
        print(
            f"{args.fleet} logs of {args.fleet_seconds:g} s: serial {t_serial:.1f} s, "
            f"{jobs} processes {t_par:.1f} s, speed-up {t_serial / t_par:.2f}x"
        )
    targets = {
        "playback_ge_100x_realtime": out["single"]["playback_x_realtime"] >= TARGET_REALTIME,
        "playback_within_3x_read_decode": out["single"]["playback_over_read_decode"]
        <= TARGET_VS_DECODE,
        "fleet_speedup_ge_1p8": out["fleet"]["speedup"] >= TARGET_SPEEDUP,
    }
    return finish(out, args.out, targets)


if __name__ == "__main__":
    sys.exit(main())
