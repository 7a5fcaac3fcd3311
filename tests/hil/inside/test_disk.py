"""A full disk (a small tmpfs) under the log: estimating and sending go on, log data is
dropped and counted, and logging resumes when space returns."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from .conftest import CHANNEL, PERIOD_MS, TIMEOUT_MS, Dump, Processes, read_dump, wait_for

INPUTS = ("vehicle_speed", "wheel_speed", "brake")


def _config(workdir: Path, log_dir: Path) -> Path:
    lines = [
        "[bus]",
        'interface = "socketcan"',
        f'channel = "{CHANNEL}"',
        "[loop]",
        f"period_ms = {PERIOD_MS}",
        *(f"[inputs.{n}]\ntimeout_ms = {TIMEOUT_MS}" for n in INPUTS),
        "[log]",
        "enabled = true",
        f'directory = "{log_dir}"',
        "chunk_kib = 16",
        "flush_s = 0.5",
        "min_free_mib = 0",  # this 2 MiB disk is always below a floor: keep every file here
    ]
    path = workdir / "disk.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_full_disk_never_stops_the_estimates_and_logging_resumes(
    procs: Processes, workdir: Path
) -> None:
    disk = Path("/run/hil-small-disk")
    disk.mkdir(exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)], check=True)
    try:
        log_dir = disk / "logs"
        log_dir.mkdir()
        # Leave ~128 KiB free: the log fills it within a few seconds.
        filler = disk / "filler"
        free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
        filler.write_bytes(b"\0" * (free - 128 * 1024))
        dump = procs.candump()
        svc = procs.service(_config(workdir, log_dir))
        wait_for(lambda: "running on" in svc.text() or svc.popen.poll() is not None, 60, "svc")
        ecu = procs.ecu("--scenario", "ice", "--duration", "30")
        wait_for(lambda: os.statvfs(disk).f_bavail < 4, 60, "the disk to fill")
        time.sleep(3.0)  # full for a while: the service keeps estimating
        t_freed = time.time()
        filler.unlink()
        time.sleep(6.0)
        ecu.popen.kill()
        procs.stop(svc)
        procs.stop(dump)
        assert svc.popen.returncode == 0, svc.text()
        stats = json.loads((workdir / "service-stats.json").read_text())
        d: Dump = read_dump(dump.log)
        est = [m.timestamp for m, _ in d.of("FrictionEstimate")]
        # Estimates every period throughout, full disk or not: no gap beyond the loop's
        # wake-up slack inside UML (a few periods).
        assert len(est) > 100 and float(np.diff(est).max()) < 0.25
        log = stats["log"]
        assert log["write_errors"] >= 1 and log["dropped"] > 0, log
        # A new file was opened once space returned, and it holds estimates logged after it.
        files = sorted(log_dir.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
        assert len(files) >= 2, files
        with files[-1].open("rb") as f:
            times = [m.log_time * 1e-9 for _, _, m in make_reader(f).iter_messages(["/estimate"])]
        assert times and max(times) > t_freed + 2.0
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)
