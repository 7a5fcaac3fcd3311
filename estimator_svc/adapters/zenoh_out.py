"""The estimate and the service's health over Eclipse Zenoh.

Key space, under ``<prefix>/<vehicle_id>``:

* ``friction/<corner>``: every estimate of each corner (JSON, schema `ESTIMATE_SCHEMA`);
* ``friction/vehicle``: a car's friction per axle and the lowest (`VEHICLE_SCHEMA`);
* ``reference``: the ground speed a car's corners use (`REFERENCE_SCHEMA`);
* ``status``: the service's health at the status period (schema `STATUS_SCHEMA`);
* ``alive``: a liveliness token while the service runs;
* with ``vss`` on, the friction in VSS terms on VSS keys outside that prefix (`vss`):
  ``Vehicle/ADAS/ESC/RoadFriction/{MostProbable,LowerBound,UpperBound}`` and the same under
  each corner's wheel, every ``vss_period_ms`` at most, valid estimates only;
* a queryable on every key answers its latest payload, and ``config`` the effective
  configuration (passwords and inline private
  keys redacted, `redact_secrets`).

Payloads carry their schema name and version and two times: ``t_mono_ns`` (the
period's monotonic time, the clock the loop runs on) and ``t_wall_ns``.

Publishing never waits. The loop only appends the fields to a bounded queue
(a full queue drops and counts); a publisher thread turns them into JSON and
puts them every `PUBLISH_INTERVAL_S` (a put with a subscriber connected costs
~20 us here, more than the loop should spend). The publishers use congestion
control BLOCK: a slow subscriber holds back the publisher thread, never the
loop, and nothing is lost until the outbox overflows (counted, as is a put
that raises). Queries are answered from
another thread of our own (Zenoh's callbacks only hand the query over), from
the latest payloads.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from . import vss

log = logging.getLogger("estimator_svc.zenoh")

ESTIMATE_SCHEMA = "friction_estimator.Estimate"
STATUS_SCHEMA = "friction_estimator.Status"
VEHICLE_SCHEMA = "friction_estimator.Vehicle"
REFERENCE_SCHEMA = "friction_estimator.GroundSpeed"
CORNER_NAMES = ("FL", "FR", "RL", "RR")
"""Corner names by their code in the estimate's ``corner`` field."""
SCHEMA_VERSION = 1
QUERY_QUEUE = 64
PUBLISH_INTERVAL_S = 0.005
"""The publisher thread's cycle: samples reach subscribers within about this long."""
PUBLISH_QUEUE = 5000
"""Samples waiting for the publisher thread at most (5 s at 1 kHz)."""
SECRET_KEYS = ("password", "private_key_pem")
"""Zenoh configuration keys whose values are secrets (the last ``/`` chunk of the key)."""
REDACTED = "<redacted>"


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
    extra: dict[str, Any] = field(default_factory=dict, repr=False)
    """Zenoh configuration keys passed through as they are (TLS, user/password, ACL, ...);
    not in the repr, which would show the password."""
    vss: bool = True
    """Also publish the friction on VSS keys (`vss`)."""
    vss_prefix: str = ""
    """Key chunks before the VSS path (none: ``Vehicle/...`` as KUKSA's provider expects)."""
    vss_period_s: float = 0.1
    """Shortest time between two VSS samples of a branch (0: every valid estimate)."""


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


def redact_secrets(tables: Any) -> Any:
    """A copy of configuration tables with every password and inline private key redacted.

    A key is secret if its last ``/`` chunk is one of `SECRET_KEYS`, whether written as a
    path (``"transport/auth/usrpwd/password"``) or nested. Answered by the ``config``
    queryable, so that a reader never sees the service's credentials.
    """
    if isinstance(tables, dict):
        return {
            k: REDACTED
            if isinstance(k, str) and k.rsplit("/", 1)[-1] in SECRET_KEYS and v is not None
            else redact_secrets(v)
            for k, v in tables.items()
        }
    if isinstance(tables, (list, tuple)):
        return [redact_secrets(v) for v in tables]
    return tables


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

    def __init__(
        self, zc: ZenohConfig, corners: tuple[str, ...], effective_config: dict[str, Any]
    ) -> None:
        self.zc = zc
        base = f"{zc.prefix}/{zc.vehicle_id}"
        self.corners = corners
        self.key_corner = {c: f"{base}/friction/{c}" for c in corners}
        self.key_estimate = self.key_corner[corners[0]]
        self.key_vehicle = f"{base}/friction/vehicle"
        self.key_reference = f"{base}/reference"
        self.key_status = f"{base}/status"
        self.key_config = f"{base}/config"
        self.key_alive = f"{base}/alive"
        branches = {c: vss.CORNER_BRANCHES[c] for c in corners if c in vss.CORNER_BRANCHES}
        self.vss_keys = {
            name: tuple(vss.key(f"{path}.{leaf}", zc.vss_prefix) for leaf in vss.LEAVES)
            for name, path in (*branches.items(), ("ESC", vss.ESC_BRANCH))
        }
        """The three VSS keys (MostProbable, LowerBound, UpperBound) of each corner and of the
        car (``ESC``), if ``vss`` is on."""
        self._vss_latest: dict[str, tuple[int, tuple[float, float, float]]] = {}
        self._vss_last: dict[str, int] = {}
        self._config_payload = json.dumps(
            {
                "schema": "friction_estimator.Config",
                "version": SCHEMA_VERSION,
                **redact_secrets(effective_config),
            },
            default=str,
        ).encode()
        self.latest: dict[str, bytes] = {}
        """The latest payload of each key, which the queryable answers."""
        self.published = 0
        self.dropped = 0
        self.queries = 0
        self._session: Any = None
        self._pubs: dict[str, Any] = {}
        self._token: Any = None
        self._queryable: Any = None
        self._queries: queue.Queue[Any] = queue.Queue(QUERY_QUEUE)
        self._outbox: collections.deque[tuple[str, str, int, dict[str, Any]]] = collections.deque()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._publisher: threading.Thread | None = None

    @property
    def is_open(self) -> bool:
        return self._session is not None

    @property
    def matching(self) -> bool:
        """Whether a subscriber matches the estimate's key (declarations arrive asynchronously)."""
        pub = self._pubs.get(self.key_estimate)
        return bool(pub is not None and pub.matching_status.matching)

    def open(self) -> None:
        """Open the session and declare everything (raises if Zenoh refuses the config)."""
        import zenoh

        self._session = zenoh.open(zenoh_config(self.zc))
        # BLOCK: only the publisher thread waits for a slow subscriber; the loop never does
        # (the outbox is bounded and drops, counted, if the thread falls behind).
        block = zenoh.CongestionControl.BLOCK
        keys = [*self.key_corner.values(), self.key_status]
        if len(self.corners) > 1:
            keys += [self.key_vehicle, self.key_reference]
        for key in keys:
            self._pubs[key] = self._session.declare_publisher(
                key, congestion_control=block, express=True
            )
        if self.zc.vss:
            text = zenoh.Encoding.TEXT_PLAIN
            for vkeys in self.vss_keys.values():
                for key in vkeys:
                    self._pubs[key] = self._session.declare_publisher(
                        key, encoding=text, congestion_control=block
                    )
        self._token = self._session.liveliness().declare_token(self.key_alive)
        base = f"{self.zc.prefix}/{self.zc.vehicle_id}"
        self._queryable = self._session.declare_queryable(f"{base}/**", self._on_query)
        self._thread = threading.Thread(target=self._answer, name="zenoh-queries", daemon=True)
        self._thread.start()
        self._publisher = threading.Thread(target=self._publish, name="zenoh-pub", daemon=True)
        self._publisher.start()

    def _publish(self) -> None:
        while not self._stop.wait(PUBLISH_INTERVAL_S):
            self._flush()
        self._flush()

    def _flush(self) -> None:
        box = self._outbox
        while box:
            key, schema, t_mono_ns, fields = box.popleft()
            payload = _payload(schema, t_mono_ns, fields)
            self.latest[key] = payload
            self._put(key, payload)
            if schema == ESTIMATE_SCHEMA and self.zc.vss:
                self._vss(t_mono_ns, fields)

    def _vss(self, t_ns: int, fields: dict[str, Any]) -> None:
        """The VSS samples an estimate makes: its corner's, and the car's (the corner of least
        friction among those valid within the last `ZenohConfig.vss_period_s`)."""
        code = int(fields.get("corner", 0))
        corner = CORNER_NAMES[code] if 0 <= code < len(CORNER_NAMES) else self.corners[0]
        lo, hi = fields.get("xi_lo", math.nan), fields.get("xi_hi", math.nan)
        if not fields.get("valid") or not (math.isfinite(lo) and math.isfinite(hi)):
            return
        values = vss.road_friction(float(fields["xi"]), float(lo), float(hi))
        self._vss_latest[corner] = (t_ns, values)
        period_ns = int(self.zc.vss_period_s * 1e9)
        if corner in self.vss_keys:
            self._vss_put(corner, t_ns, values, period_ns)
        fresh = [v for t, v in self._vss_latest.values() if t_ns - t <= period_ns]
        self._vss_put("ESC", t_ns, min(fresh), period_ns)

    def _vss_put(
        self, name: str, t_ns: int, values: tuple[float, float, float], period_ns: int
    ) -> None:
        last = self._vss_last.get(name)
        if last is not None and t_ns - last < period_ns:
            return
        self._vss_last[name] = t_ns
        for key, value in zip(self.vss_keys[name], values, strict=True):
            self._put(key, repr(float(value)).encode(), vss.ATTACHMENT)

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
            answers = {**self.latest, self.key_config: self._config_payload}
            try:
                for key, payload in answers.items():
                    if query.key_expr.intersects(key):
                        query.reply(key, payload)
            except Exception as exc:  # a query whose peer went away
                log.debug("query not answered: %s", exc)
            finally:
                query.drop()

    def _put(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        try:
            self._pubs[key].put(payload, attachment=attachment)
            self.published += 1
        except Exception:  # counted: publishing never stops the loop
            self.dropped += 1

    def _offer(self, key: str, schema: str, t_mono_ns: int, fields: dict[str, Any]) -> None:
        if len(self._outbox) >= PUBLISH_QUEUE:
            self.dropped += 1
            return
        self._outbox.append((key, schema, t_mono_ns, dict(fields)))

    def publish_estimate(self, t_mono_ns: int, fields: dict[str, Any]) -> None:
        """Queue one corner's estimate for publishing (field names of ``outputs.estimate``;
        its ``corner`` code picks the key)."""
        code = fields.get("corner")
        key = self.key_estimate
        if code is not None and 0 <= int(code) < len(CORNER_NAMES):
            key = self.key_corner.get(CORNER_NAMES[int(code)], key)
        self._offer(key, ESTIMATE_SCHEMA, t_mono_ns, fields)

    def publish_vehicle(self, t_mono_ns: int, fields: dict[str, Any]) -> None:
        """Queue the car's friction per axle and the lowest."""
        self._offer(self.key_vehicle, VEHICLE_SCHEMA, t_mono_ns, fields)

    def publish_reference(self, t_mono_ns: int, fields: dict[str, Any]) -> None:
        """Queue the ground speed the corners use."""
        self._offer(self.key_reference, REFERENCE_SCHEMA, t_mono_ns, fields)

    def publish_status(self, t_mono_ns: int, fields: dict[str, Any]) -> None:
        """Queue the service's health for publishing."""
        self._offer(self.key_status, STATUS_SCHEMA, t_mono_ns, fields)

    def close(self) -> None:
        """Undeclare everything and close the session."""
        self._stop.set()
        for thread in (self._publisher, self._thread):
            if thread is not None:
                thread.join(timeout=2.0)
        if self._session is not None:
            self._session.close()
            self._session = None
