"""A Zenoh client process for tests/test_zenoh_acl.py, driven on its standard input.

    python tests/zenoh_client.py --connect ENDPOINT --base KEY --name NAME
        [--ca PEM] [--cert PEM --key PEM] [--user U --password P] [--spoof]

Opens a session in client mode (multicast scouting off, no listener, only ENDPOINT) with
TLS settings and credentials as given; if that fails, prints one JSON line
``{"opened": false, "error": ...}`` and exits (Zenoh's warnings, which say why, go to
standard error, although Zenoh writes them on file descriptor 1). Otherwise subscribes to
KEY/** (not with ``--spoof``) and to the liveliness tokens under it (with history; the
callbacks only queue); with ``--spoof`` declares what an intruder would: a queryable on
KEY/** answering ``{"origin": NAME}`` (from a thread of its own), a liveliness token
KEY/alive/NAME and a publisher on KEY/friction/FL. Prints ``ready``, then obeys one command
a line:

``put N``  waits up to 2 s for the publisher to match a subscriber (recorded), then puts N
           samples on KEY/friction/FL and N on KEY/status with ``session.put`` (sent whether
           or not a subscriber is known), marked ``"origin": NAME``; prints ``put-done``;
``query``  queries KEY/config, KEY/status and KEY/friction/FL (all queryables, every reply);
           prints ``query-done``;
``samples ORIGIN N``  waits up to `WAIT_S` until N samples marked ORIGIN have come on each of
           KEY/friction/FL and KEY/status; prints ``samples-done`` (the result shows the counts);
``tokens KEY ...``  waits up to `WAIT_S` until each liveliness token KEY has been seen; prints
           ``tokens-done``;
``quit``   (or end of input) closes the session and prints the result as one JSON line.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import queue
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

MATCH_WAIT_S = 2.0
WAIT_S = 20.0
"""Only bounds a failing test: how long ``samples`` and ``tokens`` wait for what they expect."""


def _config(args: argparse.Namespace) -> zenoh.Config:
    conf = zenoh.Config()

    def put(key: str, value: Any) -> None:
        conf.insert_json5(key, json.dumps(value))

    put("mode", "client")
    put("connect/endpoints", [args.connect])
    put("listen/endpoints", [])
    put("scouting/multicast/enabled", False)
    put("scouting/gossip/enabled", False)
    tls = "transport/link/tls"
    if args.ca:
        put(f"{tls}/root_ca_certificate", args.ca)
        put(f"{tls}/verify_name_on_connect", True)
    if args.cert:
        put(f"{tls}/connect_certificate", args.cert)
        put(f"{tls}/connect_private_key", args.key)
        put(f"{tls}/enable_mtls", True)
    if args.user is not None:
        put("transport/auth/usrpwd/user", args.user)
        put("transport/auth/usrpwd/password", args.password)
    return conf


def _origin(payload: bytes) -> str:
    """Who sent a sample: its ``origin`` field, or ``service`` for the service's schemas."""
    try:
        body = json.loads(payload)
    except ValueError:
        return "unparsable"
    if not isinstance(body, dict):
        return "unparsable"
    if "origin" in body:
        return str(body["origin"])
    return "service" if str(body.get("schema", "")).startswith("friction_estimator.") else "?"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--base", required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--ca")
    ap.add_argument("--cert")
    ap.add_argument("--key")
    ap.add_argument("--user")
    ap.add_argument("--password", default="")
    ap.add_argument("--spoof", action="store_true")
    args = ap.parse_args()
    # Zenoh's log (why a session did not open) is written on file descriptor 1: send it to
    # standard error and keep standard output for the lines of the protocol.
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    sys.stdout = out
    zenoh.init_log_from_env_or("warn")

    base = args.base
    result: dict[str, Any] = {"name": args.name, "opened": False}
    try:
        session = zenoh.open(_config(args))
    except Exception as exc:  # zenoh.ZError: no endpoint would take us
        result["error"] = str(exc)
        print(json.dumps(result), flush=True)
        return 0
    samples: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    queries: queue.SimpleQueue[Any] = queue.SimpleQueue()
    result.update(opened=True, matching=None, answers=[])
    with session:
        if not args.spoof:  # a spoofer's publisher must match remote subscribers only
            session.declare_subscriber(
                f"{base}/**", lambda s: samples.put((str(s.key_expr), s.payload.to_bytes()))
            )
        tokens: queue.SimpleQueue[str] = queue.SimpleQueue()
        session.liveliness().declare_subscriber(
            f"{base}/**", lambda s: tokens.put(str(s.key_expr)), history=True
        )
        pub = None
        stop = threading.Event()
        if args.spoof:
            marker = json.dumps({"schema": "friction_estimator.Config", "origin": args.name})

            def answer() -> None:  # our own thread: no Zenoh calls in Zenoh's callbacks
                while not stop.is_set():
                    try:
                        q = queries.get(timeout=0.1)
                    except queue.Empty:
                        continue
                    try:
                        q.reply(q.key_expr, marker)
                    finally:
                        q.drop()

            threading.Thread(target=answer, daemon=True).start()
            session.declare_queryable(f"{base}/**", queries.put)
            session.liveliness().declare_token(f"{base}/alive/{args.name}")
            pub = session.declare_publisher(f"{base}/friction/FL")
        counts: collections.Counter[str] = collections.Counter()
        seen: set[str] = set()

        def take(timeout: float) -> None:
            """Count what the callbacks queued, waiting up to ``timeout`` for a sample."""
            with contextlib.suppress(queue.Empty):
                key, payload = samples.get(timeout=timeout)
                counts[f"{key} {_origin(payload)}"] += 1
            while not samples.empty():
                key, payload = samples.get()
                counts[f"{key} {_origin(payload)}"] += 1
            while not tokens.empty():
                seen.add(tokens.get())

        def wait(done: Callable[[], bool]) -> None:
            t_end = time.monotonic() + WAIT_S
            take(0.0)
            while not done() and time.monotonic() < t_end:
                take(0.05)

        print("ready", flush=True)
        while line := sys.stdin.readline():
            cmd = line.split()
            if not cmd:
                continue
            if cmd[0] == "put":
                n = int(cmd[1])
                block = zenoh.CongestionControl.BLOCK  # none lost on the way
                if pub is not None:
                    t_end = time.monotonic() + MATCH_WAIT_S
                    while not pub.matching_status.matching and time.monotonic() < t_end:
                        time.sleep(0.02)
                    result["matching"] = pub.matching_status.matching
                for k in range(n):
                    body = {"schema": "friction_estimator.Estimate", "origin": args.name, "k": k}
                    for key in (f"{base}/friction/FL", f"{base}/status"):
                        session.put(key, json.dumps(body), congestion_control=block)
                    time.sleep(0.005)
                print("put-done", flush=True)
            elif cmd[0] == "query":
                for suffix in ("config", "status", "friction/FL"):
                    # Every queryable, every reply (by default one reply a key would be kept).
                    replies = session.get(
                        f"{base}/{suffix}",
                        target=zenoh.QueryTarget.ALL,
                        consolidation=zenoh.ConsolidationMode.NONE,
                        timeout=1.5,
                    )
                    for reply in replies:
                        if reply.ok is not None:
                            payload = reply.ok.payload.to_bytes()
                            result["answers"].append(
                                {
                                    "key": str(reply.ok.key_expr),
                                    "origin": _origin(payload),
                                    "payload": payload.decode(errors="replace"),
                                }
                            )
                print("query-done", flush=True)
            elif cmd[0] == "samples":
                origin, n = cmd[1], int(cmd[2])
                keys = [f"{base}/{suffix} {origin}" for suffix in ("friction/FL", "status")]
                wait(lambda keys=keys, n=n: all(counts[k] >= n for k in keys))
                print("samples-done", flush=True)
            elif cmd[0] == "tokens":
                wanted = set(cmd[1:])
                wait(lambda wanted=wanted: wanted <= seen)
                print("tokens-done", flush=True)
            elif cmd[0] == "quit":
                break
        stop.set()
    take(0.0)
    result["counts"] = dict(counts)
    result["tokens"] = sorted(seen)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
