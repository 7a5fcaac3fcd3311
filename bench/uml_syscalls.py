"""What a system call costs inside user-mode-linux: why the HIL suite runs there at 10 ms.

    python bench/uml_syscalls.py [--out bench/results/uml_syscalls.json]

Boots the HIL suite's user-mode-linux kernel with vcan0 and times, inside it,
``time.monotonic_ns`` and ``os.getppid`` (one system call each there), an empty
non-blocking python-can receive on SocketCAN and a send.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._report import finish  # noqa: E402
from tests.hil.uml import run_in_uml  # noqa: E402

PROBE = """
import json, os, time
import can
def per_call_us(fn, n):
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e6
bus = can.Bus(interface="socketcan", channel="vcan0", receive_own_messages=False,
              ignore_config=True)
msg = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)
out = {
    "monotonic_ns_us": per_call_us(time.monotonic_ns, 20000),
    "getppid_us": per_call_us(os.getppid, 20000),
    "recv_empty_us": per_call_us(lambda: bus.recv(0.0), 5000),
    "send_us": per_call_us(lambda: bus.send(msg), 5000),
}
bus.shutdown()
print(json.dumps(out))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "uml_syscalls.json")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(dir=ROOT / "bench") as tmp:
        probe = Path(tmp) / "probe.py"
        probe.write_text(PROBE)
        res = run_in_uml([sys.executable, str(probe)], results_dir=Path(tmp), cwd=ROOT)
    if res.returncode != 0:
        print(res.stdout, res.stderr, file=sys.stderr)
        return 1
    out = json.loads(res.stdout.strip().splitlines()[-1])
    for k, v in out.items():
        print(f"  {k:18s} {v:8.1f} us")
    return finish(out, args.out)


if __name__ == "__main__":
    sys.exit(main())
