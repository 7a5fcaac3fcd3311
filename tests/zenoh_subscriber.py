"""A separate subscriber process for tests/test_zenoh.py and bench/outputs_bench.py.

    python tests/zenoh_subscriber.py ENDPOINT BASE_KEY SECONDS [SUFFIX=COUNT ...]

Connects to ENDPOINT (scouting off), subscribes to BASE_KEY/**, prints "ready", then
listens for SECONDS, or with SUFFIX=COUNT given until COUNT samples have come on each
BASE_KEY/SUFFIX (SECONDS then only bounds the wait); asks the queryable and the liveliness
tokens, counts what came meanwhile too and prints one JSON line.
"""

from __future__ import annotations

import contextlib
import json
import queue
import sys
import time

import zenoh


def main() -> int:
    endpoint, base, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    expect = {f"{base}/{k}": int(n) for k, n in (a.split("=", 1) for a in sys.argv[4:])}
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    samples: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    raw: dict[str, list[bytes]] = {}

    def take(timeout: float) -> None:
        """Move what the callback queued to ``raw``, waiting up to ``timeout`` for a sample."""
        with contextlib.suppress(queue.Empty):
            key, payload = samples.get(timeout=timeout)
            raw.setdefault(key, []).append(payload)
        while not samples.empty():
            key, payload = samples.get()
            raw.setdefault(key, []).append(payload)

    def complete() -> bool:
        return all(len(raw.get(k, [])) >= n for k, n in expect.items())

    with zenoh.open(conf) as session:
        # The callback only hands the sample over (no work in Zenoh's thread).
        session.declare_subscriber(
            f"{base}/**", lambda s: samples.put((str(s.key_expr), s.payload.to_bytes()))
        )
        print("ready", flush=True)
        if expect:
            t_end = time.monotonic() + seconds
            while not complete() and (left := t_end - time.monotonic()) > 0:
                take(min(left, 0.1))
        else:
            time.sleep(seconds)  # a benchmark's window: it counts what comes within it
        answers = {}
        for suffix in ("config", "status", "friction/FL"):
            for reply in session.get(f"{base}/{suffix}", timeout=2.0):
                if reply.ok is not None:
                    answers[suffix] = json.loads(reply.ok.payload.to_bytes())
        alive = [
            str(r.ok.key_expr)
            for r in session.liveliness().get(f"{base}/alive", timeout=2.0)
            if r.ok is not None
        ]
    take(0.0)  # and what came while it asked: a sample too many shows in the counts
    by_key = {k: [json.loads(p) for p in v] for k, v in raw.items()}
    print(
        json.dumps(
            {
                "counts": {k: len(v) for k, v in by_key.items()},
                "first": {k: v[0] for k, v in by_key.items()},
                "t_mono": {k: [s["t_mono_ns"] for s in v] for k, v in by_key.items()},
                "answers": answers,
                "alive": alive,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
