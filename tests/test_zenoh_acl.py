"""Zenoh access with config/zenoh-secure.toml: mutual TLS, user/password and the ACL.

The service side is a real `ZenohOutput` session on the shipped configuration (certificates
from tools/make_zenoh_certs.sh, paths and port rewritten into tmp_path); every client is a
separate process (tests/zenoh_client.py) in client mode, multicast scouting off, connecting
to tls/127.0.0.1 only. A reader with a good certificate and credentials receives the
estimates and query answers (the positive control), and a client authenticated as the
service identity gets its samples, queryable and token through to that reader (the control
for the ACL's denials); every other client receives nothing and gets nothing in.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from estimator_svc.adapters.zenoh_out import ESTIMATE_SCHEMA, REDACTED, ZenohOutput, redact_secrets
from estimator_svc.runtime import config as cfg_mod

from .test_zenoh import _free_port

ROOT = Path(__file__).resolve().parents[1]
SECURE = ROOT / "config" / "zenoh-secure.toml"
MAKE_CERTS = ROOT / "tools" / "make_zenoh_certs.sh"
CLIENT = Path(__file__).with_name("zenoh_client.py")
EXAMPLE_DIR = "/etc/estimator-svc/zenoh"
EXAMPLE_LISTEN = "tls/127.0.0.1:7448"
READER_PASSWORD = "reader-secret"
N_PUT = 20
LINE_TIMEOUT_S = 30.0
"""Only bounds a failing test: how long a client's next line is waited for (beyond its own
waits for samples and tokens, 20 s)."""


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Our CA with the service, the reader and another client; a second CA with a reader."""
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl CLI")
    ours = tmp_path_factory.mktemp("zenoh")
    rogue = tmp_path_factory.mktemp("rogue")
    for d, cns in ((ours, ["estimator-reader", "estimator-other"]), (rogue, [])):
        subprocess.run(
            ["bash", str(MAKE_CERTS), str(d), *cns], check=True, capture_output=True, timeout=30
        )
    return {"dir": ours, "rogue": rogue}


def _secure(certs: dict[str, Path], tmp_path: Path) -> tuple[cfg_mod.ServiceConfig, str]:
    """The shipped file with its example directory and port replaced, loaded as the service."""
    port = _free_port()
    text = SECURE.read_text(encoding="utf-8")
    assert EXAMPLE_DIR in text and EXAMPLE_LISTEN in text
    text = text.replace(EXAMPLE_DIR, str(certs["dir"]))
    text = text.replace(EXAMPLE_LISTEN, f"tls/127.0.0.1:{port}")
    path = tmp_path / "zenoh-secure.toml"
    path.write_text(text, encoding="utf-8")
    cfg = cfg_mod.load(path)
    extra = cfg.zenoh.extra
    svc_password = extra["transport/auth/usrpwd/password"]
    (certs["dir"] / "users.txt").write_text(
        f"reader:{READER_PASSWORD}\nestimator-svc:{svc_password}\n", encoding="utf-8"
    )
    # Every file the configuration names is one the tool (or the test, users.txt) wrote.
    files = [v for v in extra.values() if isinstance(v, str) and v.startswith(str(certs["dir"]))]
    assert len(files) == 4 and all(Path(f).is_file() for f in files), files
    return cfg, f"tls/127.0.0.1:{port}"


def test_the_secure_config_is_tls_only_loopback_deny_by_default(
    certs: dict[str, Path], tmp_path: Path
) -> None:
    cfg, endpoint = _secure(certs, tmp_path)
    zc = cfg.zenoh
    assert zc.enabled and zc.listen == (endpoint,) and zc.connect == ()
    assert not zc.multicast_scouting
    extra = zc.extra
    assert extra["transport/link/protocols"] == ["tls"]
    assert extra["transport/link/tls/enable_mtls"] is True
    acl = extra["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    space = f"{zc.prefix}/{zc.vehicle_id}/**"
    assert all(rule["key_exprs"] == [space] for rule in acl["rules"])  # vehicle_id and ACL agree
    assert all(rule["permission"] == "allow" for rule in acl["rules"])
    # The password is not in the repr (nor in the config queryable's answer, test below).
    assert extra["transport/auth/usrpwd/password"] not in repr(zc)
    # Even a tcp endpoint added by mistake does not open: the session allows TLS links only.
    tcp = dataclasses.replace(zc, listen=(f"tcp/127.0.0.1:{_free_port()}",))
    out = ZenohOutput(tcp, ("FL",), cfg.raw)
    with pytest.raises(Exception, match="(?i)unsupported protocol: tcp"):
        try:
            out.open()
        finally:
            out.close()


def test_redact_secrets_hides_passwords_and_inline_private_keys() -> None:
    tables = {
        "zenoh": {
            "config": {
                "transport/auth/usrpwd/user": "estimator-svc",
                "transport/auth/usrpwd/password": "pw",
                "transport": {"auth": {"pubkey": {"private_key_pem": "K", "public_key_pem": "P"}}},
                "list": [{"password": "pw2"}],
            }
        }
    }
    out = redact_secrets(tables)["zenoh"]["config"]
    assert out["transport/auth/usrpwd/user"] == "estimator-svc"
    assert out["transport/auth/usrpwd/password"] == REDACTED
    assert out["transport"]["auth"]["pubkey"] == {
        "private_key_pem": REDACTED,
        "public_key_pem": "P",
    }
    assert out["list"] == [{"password": REDACTED}]
    assert tables["zenoh"]["config"]["transport/auth/usrpwd/password"] == "pw"  # a copy


class _Client:
    """One tests/zenoh_client.py process, its output lines read by a thread of its own."""

    def __init__(self, name: str, endpoint: str, base: str, *opts: str) -> None:
        self.name = name
        self.proc = subprocess.Popen(
            [sys.executable, str(CLIENT), "--connect", endpoint, "--base", base, "--name", name]
            + list(opts),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.stderr: list[str] = []
        assert self.proc.stdout is not None and self.proc.stderr is not None
        self.drains = [
            threading.Thread(target=self._drain, args=(stream, sink), daemon=True)
            for stream, sink in (
                (self.proc.stdout, self.lines.put),
                (self.proc.stderr, self.stderr.append),
            )
        ]
        for t in self.drains:
            t.start()

    @staticmethod
    def _drain(stream: Any, sink: Any) -> None:
        for line in stream:
            sink(line.rstrip("\n"))

    def line(self) -> str:
        try:
            return self.lines.get(timeout=LINE_TIMEOUT_S)
        except queue.Empty:
            raise AssertionError(f"{self.name}: no output; stderr: {self.stderr}") from None

    def send(self, cmd: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()

    def expect(self, word: str) -> None:
        got = self.line()
        assert got == word, f"{self.name}: {got!r} instead of {word!r}; stderr: {self.stderr}"

    def result(self) -> dict[str, Any]:
        """Quit (if still running) and the client's JSON result."""
        if self.proc.poll() is None:
            self.send("quit")
        self.proc.wait(timeout=LINE_TIMEOUT_S)
        for t in self.drains:
            t.join(timeout=LINE_TIMEOUT_S)
        res: dict[str, Any] = json.loads(self.line())
        res["stderr"] = "\n".join(self.stderr)
        return res

    def close(self) -> None:
        """Kill the process if it still runs, and close its pipes."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        for t in self.drains:
            t.join(timeout=LINE_TIMEOUT_S)
        for stream in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if stream is not None:
                with contextlib.suppress(BrokenPipeError):  # stdin, its process gone
                    stream.close()


def _feed(out: ZenohOutput, stop: threading.Event) -> None:
    """The service's side: an estimate every 10 ms, a status every 100 ms."""
    k = 0
    while not stop.wait(0.01):
        now = time.monotonic_ns()
        out.publish_estimate(now, {"xi": 1.0, "mu": 0.5, "valid": True, "seq": k})
        if k % 10 == 0:
            out.publish_status(now, {"state": "running"})
        k += 1


def test_only_the_authenticated_reader_receives_and_nobody_else_gets_in(
    certs: dict[str, Path], tmp_path: Path
) -> None:
    cfg, endpoint = _secure(certs, tmp_path)
    zc = cfg.zenoh
    base = f"{zc.prefix}/{zc.vehicle_id}"
    svc_password = zc.extra["transport/auth/usrpwd/password"]
    d, rogue = certs["dir"], certs["rogue"]
    ca = ("--ca", str(d / "ca.pem"))

    def cert(where: Path, cn: str) -> tuple[str, ...]:
        return ("--cert", str(where / f"{cn}.pem"), "--key", str(where / f"{cn}.key"))

    reader_cert = cert(d, "estimator-reader")
    creds = ("--user", "reader", "--password", READER_PASSWORD)
    svc_id = (*cert(d, "service"), "--user", "estimator-svc", "--password", svc_password)
    out = ZenohOutput(zc, ("FL",), cfg.raw)
    out.open()
    stop = threading.Event()
    feeder = threading.Thread(target=_feed, args=(out, stop), daemon=True)
    feeder.start()
    clients: list[_Client] = []

    def client(name: str, *opts: str, at: str = endpoint) -> _Client:
        c = _Client(name, at, base, *opts)
        clients.append(c)
        return c

    try:
        refused = {
            # (b) the TLS handshake fails: no client certificate, or one from another CA
            # (with the reader's CN and credentials)
            "no-cert": client("no-cert", *ca, *creds),
            "other-ca": client("other-ca", *ca, *cert(rogue, "estimator-reader"), *creds),
            # (c) TLS is fine, the Zenoh user/password is not
            "wrong-password": client(
                "wrong-password", *ca, *reader_cert, "--user", "reader", "--password", "guess"
            ),
            "no-password": client("no-password", *ca, *reader_cert),
            # plain tcp: nothing listens on tcp, and the TLS port does not speak it
            "tcp": client("tcp", *creds, at=endpoint.replace("tls/", "tcp/")),
        }
        # Good certificate and credentials, but neither matches an ACL subject.
        stranger = client("stranger", *ca, *cert(d, "estimator-other"), *creds)
        reader = client("reader", *ca, *reader_cert, *creds)
        for c in (stranger, reader):
            c.expect("ready")
        # Only now the tokens: Zenoh 1.10 does not show a client's token to a liveliness
        # subscriber of another client declared after it, even with history.
        # (d) authenticated as the reader, it tries to publish, answer queries and look alive.
        intruder = client("intruder", *ca, *reader_cert, *creds, "--spoof")
        # The same, as the service identity: what the ACL lets through, by the same path.
        control = client("control", *ca, *svc_id, "--spoof")
        for c in (intruder, control):
            c.expect("ready")
        t_end = time.monotonic() + 10
        while not out.matching and time.monotonic() < t_end:
            time.sleep(0.05)  # the reader's subscription reaches the service asynchronously
        assert out.matching
        for c in (intruder, control, stranger):
            c.send(f"put {N_PUT}")
        for c in (intruder, control, stranger):
            c.expect("put-done")
        # Until the reader has every sample the control put, and the tokens it is to see: by
        # then whatever of the intruder's got through would have come too.
        reader.send(f"samples control {N_PUT}")
        reader.expect("samples-done")
        reader.send(f"tokens {base}/alive {base}/alive/control")
        reader.expect("tokens-done")
        for c in (reader, stranger):
            c.send("query")
        for c in (reader, stranger):
            c.expect("query-done")
        res = {c.name: c.result() for c in clients}
    finally:
        stop.set()
        feeder.join(timeout=2)
        out.close()
        for c in clients:
            c.close()

    # The refused: no session at all, for the reason each case is about (Zenoh 1.10's words).
    why = {
        "no-cert": "CertificateRequired",
        "other-ca": "received fatal alert",
        "wrong-password": "Received a close message",
        "no-password": "Received a close message",
        "tcp": "TCP link",
    }
    for name in refused:
        r = res[name]
        assert r["opened"] is False and "Unable to connect" in r["error"], r
        assert why[name] in r["stderr"], (name, r["stderr"])

    # (a) The positive control: the reader gets the estimates, the status, the answers and
    # the service's liveliness token.
    r = res["reader"]
    counts = r["counts"]
    est, status = f"{base}/friction/FL", f"{base}/status"
    assert counts.get(f"{est} service", 0) > 100 and counts.get(f"{status} service", 0) > 10
    config_answers = [a for a in r["answers"] if a["key"] == f"{base}/config"]
    svc_config = [a for a in config_answers if a["origin"] == "service"]
    assert len(svc_config) == 1
    assert json.loads(svc_config[0]["payload"])["zenoh"]["vehicle_id"] == zc.vehicle_id
    assert svc_password not in svc_config[0]["payload"] and REDACTED in svc_config[0]["payload"]
    est_answers = [a for a in r["answers"] if a["key"] == est and a["origin"] == "service"]
    assert json.loads(est_answers[0]["payload"])["schema"] == ESTIMATE_SCHEMA
    assert f"{base}/alive" in r["tokens"]

    # The control: what the service identity sends reaches the reader (the ACL, not the
    # topology, stops the intruder).
    assert counts.get(f"{est} control") == N_PUT and counts.get(f"{status} control") == N_PUT
    assert any(a["origin"] == "control" for a in config_answers)
    assert f"{base}/alive/control" in r["tokens"]
    assert res["control"]["matching"] is True

    # (d) Nothing of the intruder's reaches the reader: no sample, no answer, no token; it
    # does not even see the reader's subscription.
    assert not any("intruder" in k for k in counts), counts
    assert not any(a["origin"] == "intruder" for a in r["answers"]), r["answers"]
    assert not any("intruder" in k for k in r["tokens"]), r["tokens"]
    assert res["intruder"]["matching"] is False
    # Only the service and the control ever published in the key space.
    assert {k.rsplit(" ", 1)[1] for k in counts} == {"service", "control"}

    # A client with a good certificate and password but no ACL subject: connected, and gets
    # nothing, neither samples (but its own, delivered locally) nor answers nor tokens.
    s = res["stranger"]
    assert s["opened"] is True
    assert [k for k in s["counts"] if not k.endswith(" stranger")] == [], s["counts"]
    assert s["answers"] == [] and s["tokens"] == [], s
