"""A separate subscriber process for tests/test_zenoh.py.

    python tests/zenoh_subscriber.py ENDPOINT BASE_KEY SECONDS

Connects to ENDPOINT (scouting off), subscribes to BASE_KEY/**, prints "ready", then
after SECONDS asks the queryable and the liveliness tokens and prints one JSON line.
"""

from __future__ import annotations

import json
import queue
import sys
import time

import zenoh


def main() -> int:
    endpoint, base, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    samples: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    with zenoh.open(conf) as session:
        # The callback only hands the sample over (no work in Zenoh's thread).
        session.declare_subscriber(
            f"{base}/**", lambda s: samples.put((str(s.key_expr), s.payload.to_bytes()))
        )
        print("ready", flush=True)
        time.sleep(seconds)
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
    by_key: dict[str, list[dict[str, object]]] = {}
    while not samples.empty():
        key, payload = samples.get()
        by_key.setdefault(key, []).append(json.loads(payload))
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
