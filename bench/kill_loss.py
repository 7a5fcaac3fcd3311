"""How much of the MCAP log a ``kill -9`` of the service loses, in seconds, at random moments.

    python bench/kill_loss.py [--runs 10] [--seed 5] [--out bench/results/kill_loss.json]

The service runs in real time at 1 kHz on a virtual bus (its own process, ``flush_s = 0.5``)
and is killed with SIGKILL at a random moment 0.6-2.0 s after its log opened, ``--runs``
times in each output mode:

* ``thread``: the log's writer is a thread of the killed process, so the kill cuts the file;
  ``mcap-recover``'s `recover` rebuilds it. A chunk closes at least every ``flush_s``, plus the
  writer's 0.1 s cycle and the scheduling of the machine: the target is under 1 s.
* ``process``: the worker process outlives the service, drains the pipe and finishes the
  file. What is lost is the killed period and scheduling: the target is under 0.3 s.

The loss is the wall-clock time of the kill minus the log time of the last ``/loop`` record
in the file. It depends on how busy the machine is, which is why it is measured here and
not asserted in the tests (tests/test_mcap_log.py checks the same in records: everything
handed to the worker reaches its file, and a crash loses at most the records since the
last chunk close).
"""

from __future__ import annotations

import argparse
import contextlib
import random
import signal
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
from estimator_svc.adapters.mcap_log import recover  # noqa: E402

FLUSH_S = 0.5
TARGET_S = {"thread": 1.0, "process": 0.3}
FINISH_TIMEOUT_S = 30.0
"""How long the orphaned worker is given to finish its file."""

RUNNER = """
import sys
from estimator_svc.runtime import config as cfg_mod
from estimator_svc.runtime.service import Service
cfg = cfg_mod.load(overrides={"bus": {"interface": "virtual", "channel": "kill"},
                              "loop": {"output_worker": sys.argv[2]},
                              "log": {"enabled": True, "directory": sys.argv[1],
                                      "flush_s": float(sys.argv[3])}})
svc = Service(cfg)
svc.open()
print("running", flush=True)
svc.run()
"""


def _last_loop_ns(path: Path) -> int:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return max(m.log_time for _, _, m in make_reader(f).iter_messages(topics=["/loop"]))


def _finished(path: Path) -> bool:
    from mcap.reader import make_reader

    with contextlib.suppress(Exception), path.open("rb") as f:
        return make_reader(f).get_summary() is not None
    return False


def kill_once(directory: Path, mode: str, after_s: float) -> float:
    """Start a logging service, SIGKILL it ``after_s`` after its log opened; the loss [s]."""
    proc = subprocess.Popen(
        [sys.executable, "-c", RUNNER, str(directory), mode, str(FLUSH_S)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "running"
    time.sleep(after_s)
    killed_ns = time.time_ns()
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    (path,) = list(directory.glob("*.mcap"))
    if mode == "thread":
        out = directory / "recovered.mcap"
        recover(path, out)
        path = out
    else:
        t_end = time.monotonic() + FINISH_TIMEOUT_S
        while not _finished(path):
            if time.monotonic() > t_end:
                raise RuntimeError(f"the worker did not finish {path}")
            time.sleep(0.1)
    return (killed_ns - _last_loop_ns(path)) * 1e-9


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "kill_loss.json")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    rows: dict[str, Any] = {}
    print(f"{'mode':8s} {'runs':>4s} {'median s':>9s} {'max s':>7s} {'target s':>9s}")
    with tempfile.TemporaryDirectory() as tmp:
        for mode in ("thread", "process"):
            losses = []
            for run in range(args.runs):
                d = Path(tmp) / f"{mode}{run}"
                d.mkdir()
                losses.append(kill_once(d, mode, rng.uniform(0.6, 2.0)))
            rows[mode] = {
                "losses_s": losses,
                "median_s": float(np.median(losses)),
                "max_s": max(losses),
                "target_s": TARGET_S[mode],
            }
            r = rows[mode]
            print(
                f"{mode:8s} {args.runs:4d} {r['median_s']:9.3f} {r['max_s']:7.3f} "
                f"{r['target_s']:9.1f}"
            )
    out = {"flush_s": FLUSH_S, "modes": rows}
    targets = {
        f"{mode}: every kill loses under {TARGET_S[mode]:g} s": all(
            0.0 <= s < TARGET_S[mode] for s in rows[mode]["losses_s"]
        )
        for mode in rows
    }
    return finish(out, args.out, targets)


if __name__ == "__main__":
    sys.exit(main())
