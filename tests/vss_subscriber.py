"""A separate VSS subscriber process for tests/test_vss.py, as a KUKSA provider would listen.

    python tests/vss_subscriber.py ENDPOINT

Connects to ENDPOINT (scouting off), subscribes to ``Vehicle/**``, prints "ready"; when a line
comes on standard input it waits a second more for samples in flight and prints one JSON line:
every sample in arrival order as [key, payload text, encoding, attachment text].
"""

from __future__ import annotations

import json
import sys
import threading
import time

import zenoh


def main() -> int:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    samples: list[list[str]] = []
    lock = threading.Lock()

    def take(s: zenoh.Sample) -> None:
        att = s.attachment.to_bytes().decode() if s.attachment is not None else ""
        with lock:
            samples.append([str(s.key_expr), s.payload.to_string(), str(s.encoding), att])

    with zenoh.open(conf) as session:
        session.declare_subscriber("Vehicle/**", take)
        print("ready", flush=True)
        sys.stdin.readline()
        time.sleep(1.0)
        with lock:
            print(json.dumps(samples), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
