"""The estimate and the service's health over Eclipse Zenoh.

Key space, under ``<prefix>/<vehicle_id>``:

* ``friction/<corner>``: every estimate (JSON, schema `ESTIMATE_SCHEMA`);
* ``status``: the service's health at the status period (schema `STATUS_SCHEMA`);
* ``alive``: a liveliness token while the service runs;
* a queryable on ``friction/<corner>``, ``status`` and ``config`` answers the latest
  estimate, the latest status and the effective configuration.

Payloads carry their schema name and version and two times: ``t_mono_ns`` (the
period's monotonic time, the clock the loop runs on) and ``t_wall_ns``.

Publishing never waits: the publishers use congestion control DROP (a slow
subscriber loses samples, the loop keeps its period) and a put that raises is
counted and dropped. Queries are answered from a thread of our own (Zenoh's
callbacks only hand the query over), from the latest payloads, which the loop
replaces by reference.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger("estimator_svc.zenoh")

ESTIMATE_SCHEMA = "friction_estimator.Estimate"
STATUS_SCHEMA = "friction_estimator.Status"
SCHEMA_VERSION = 1
QUERY_QUEUE = 64


@dataclass(frozen=True)
class ZenohConfig:
    """The ``[zenoh]`` table."""

    enabled: bool
    mode: str
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    multicast_scouting: bool
    prefix: str
    vehicle_id: str
    extra: dict[str, Any] = field(default_factory=dict)
    """Zenoh configuration keys passed through as they are (TLS, user/password, ...)."""


def zenoh_config(zc: ZenohConfig) -> Any:
    """The `zenoh.Config` of a ``[zenoh]`` table."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(zc.mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(zc.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(zc.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(zc.multicast_scouting))
    for key, value in zc.extra.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def _payload(schema: str, t_mono_ns: int, fields: dict[str, Any]) -> bytes:
    body = {
        "schema": schema,
        "version": SCHEMA_VERSION,
        "t_mono_ns": t_mono_ns,
        "t_wall_ns": time.time_ns(),
        **fields,
    }
    # NaN is not JSON: a missing value is null.
    return json.dumps(body, allow_nan=True).replace("NaN", "null").encode()


class ZenohOutput:
    """Publishers, liveliness token and queryable of one service."""

    def __init__(self, zc: ZenohConfig, corner: str, effective_config: dict[str, Any]) -> None:
        self.zc = zc
        base = f"{zc.prefix}/{zc.vehicle_id}"
        self.key_estimate = f"{base}/friction/{corner}"
        self.key_status = f"{base}/status"
        self.key_config = f"{base}/config"
        self.key_alive = f"{base}/alive"
        self._config_payload = json.dumps(
            {"schema": "friction_estimator.Config", "version": SCHEMA_VERSION, **effective_config},
            default=str,
        ).encode()
        self.latest_estimate: bytes | None = None
        self.latest_status: bytes | None = None
        self.published = 0
        self.dropped = 0
        self.queries = 0
        self._session: Any = None
        self._pubs: dict[str, Any] = {}
        self._token: Any = None
        self._queryable: Any = None
        self._queries: queue.Queue[Any] = queue.Queue(QUERY_QUEUE)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def open(self) -> None:
        """Open the session and declare everything (raises if Zenoh refuses the config)."""
        import zenoh

        self._session = zenoh.open(zenoh_config(self.zc))
        drop = zenoh.CongestionControl.DROP
        for key in (self.key_estimate, self.key_status):
            self._pubs[key] = self._session.declare_publisher(
                key, congestion_control=drop, express=True
            )
        self._token = self._session.liveliness().declare_token(self.key_alive)
        base = f"{self.zc.prefix}/{self.zc.vehicle_id}"
        self._queryable = self._session.declare_queryable(f"{base}/**", self._on_query)
        self._thread = threading.Thread(target=self._answer, name="zenoh-queries", daemon=True)
        self._thread.start()

    def _on_query(self, query: Any) -> None:
        # Zenoh's thread: hand over, never block.
        try:
            self._queries.put_nowait(query)
        except queue.Full:
            self.dropped += 1

    def _answer(self) -> None:
        while not self._stop.is_set():
            try:
                query = self._queries.get(timeout=0.2)
            except queue.Empty:
                continue
            self.queries += 1
            answers = {
                self.key_estimate: self.latest_estimate,
                self.key_status: self.latest_status,
                self.key_config: self._config_payload,
            }
            try:
                for key, payload in answers.items():
                    if payload is not None and query.key_expr.intersects(key):
                        query.reply(key, payload)
            except Exception as exc:  # a query whose peer went away
                log.debug("query not answered: %s", exc)
            finally:
                query.drop()

    def _put(self, key: str, payload: bytes) -> None:
        try:
            self._pubs[key].put(payload)
            self.published += 1
        except Exception:  # counted: publishing never stops the loop
            self.dropped += 1

    def publish_estimate(self, t_mono_ns: int, fields: dict[str, Any]) -> None:
        """Publish one estimate (field names of ``outputs.estimate``)."""
        payload = _payload(ESTIMATE_SCHEMA, t_mono_ns, fields)
        self.latest_estimate = payload
        self._put(self.key_estimate, payload)

    def publish_status(self, t_mono_ns: int, fields: dict[str, Any]) -> None:
        """Publish the service's health."""
        payload = _payload(STATUS_SCHEMA, t_mono_ns, fields)
        self.latest_status = payload
        self._put(self.key_status, payload)

    def close(self) -> None:
        """Undeclare everything and close the session."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._session is not None:
            self._session.close()
            self._session = None
