"""deploy/: the systemd unit's sandbox and syntax, the networkd files, install.sh, the config.

Tools: ``systemd-analyze`` (package systemd) and ``shellcheck``, both installed by
``tools/system_deps.py``. A missing tool fails these tests instead of skipping them: CI has
both, and a silently skipped sandbox check is how a unit loses its hardening.

``systemd-analyze verify`` checks that the ExecStart= binary exists, and the unit names
/opt/estimator-svc/venv, which only install.sh creates. The test verifies a copy whose
ExecStart= points at this venv's ``estimator-svc`` (the only line that differs) under the
same file name. verify also loads the units ours depends on from the host and may warn
about those; its warnings keep the exit status 0, so the test fails on every line that
names our unit and ignores the others, and separately requires exit status 0 (which a
failure to load or enqueue our unit would break).

``systemd-analyze verify`` does not read systemd-networkd files. Their section and key
names are checked against the key table compiled into this systemd's
``systemd-networkd`` (strings such as ``CAN.BitRate``), so a misspelt or retired key fails.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from estimator_svc.apps.cli import main as cli_main
from estimator_svc.runtime.config import load
from tests.hil.systemd_uml import unit_path

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
UNIT = DEPLOY / "estimator-svc.service"
INSTALL = DEPLOY / "install.sh"
GATEWAY_CONFIG = DEPLOY / "estimator.toml"
NETWORK_FILES = (
    "estimator-svc-can0.network",
    "estimator-svc-vcan0.netdev",
    "estimator-svc-vcan0.network",
)
SHIPPED_EXEC = "/opt/estimator-svc/venv/bin/estimator-svc"
NETWORKD = ("/lib/systemd/systemd-networkd", "/usr/lib/systemd/systemd-networkd")

MAX_EXPOSURE = 2.0
"""systemd-analyze's overall exposure (0 safest .. 10); --threshold counts tenths."""
THRESHOLD_TENTHS = 20
TOOL_TIMEOUT_S = 60.0
INSTALL_TIMEOUT_S = 60.0

ACCEPTED_EXPOSURES = {
    "PrivateNetwork": "the CAN links live in the host's network namespace",
    "RestrictAddressFamilies_AF_INET_INET6": "Zenoh over TCP",
    "RestrictAddressFamilies_AF_UNIX": "sd_notify and the journal",
    "RestrictAddressFamilies_AF_NETLINK": "Zenoh lists the network interfaces",
    "RestrictAddressFamilies_OTHER": "AF_CAN counts as exotic",
    "RootDirectoryOrRootImage": "the venv runs from the host's /opt",
    "DeviceAllow": "ProtectClock= leaves read access to the RTC",
    "IPAddressDeny": "loopback stays open for Zenoh",
    "UMask": "logs are group-readable for group estimator",
    "SystemCallFilter_resources": "mbind (OpenBLAS), sched_setaffinity/sched_setscheduler",
    "MemoryDenyWriteExecute": "Numba's JIT compiles the joint filter's kernels",
}
"""The exposures systemd-analyze still counts, each for a reason the unit's comments give."""

HOST_COMMANDS = ("useradd", "userdel", "chgrp", "systemctl", "networkctl")
"""What install.sh may run on a real host; with --no-systemctl it must run none of them."""


def _tool(name: str) -> str:
    path = shutil.which(name)
    assert path is not None, f"{name} is missing: python3 tools/system_deps.py installs it"
    return path


def _run(
    argv: list[str], env: dict[str, str] | None = None, timeout_s: float = TOOL_TIMEOUT_S
) -> subprocess.CompletedProcess[str]:
    """Run a tool with the caller's environment, minus SYSTEMD_* overrides, plus ``env``."""
    full = {k: v for k, v in os.environ.items() if not k.startswith("SYSTEMD_")}
    full["LC_ALL"] = "C.UTF-8"
    full.update(env or {})
    return subprocess.run(
        argv, capture_output=True, text=True, timeout=timeout_s, env=full, check=False
    )


def unit_entries(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) of a unit file in order; repeated keys stay separate."""
    out = []
    section = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, sep, value = line.partition("=")
        assert sep, f"not a key=value line: {raw!r}"
        out.append((section, key.strip(), value.strip()))
    return out


def _values(entries: list[tuple[str, str, str]], section: str, key: str) -> list[str]:
    return [v for s, k, v in entries if s == section and k == key]


# -- the unit -------------------------------------------------------------------------------


def test_security_exposure_at_most_two() -> None:
    analyze = _tool("systemd-analyze")
    res = _run(
        [analyze, "--offline=true", "security", f"--threshold={THRESHOLD_TENTHS}", str(UNIT)]
    )
    assert res.returncode == 0, res.stdout + res.stderr
    m = re.search(r"Overall exposure level for estimator-svc\.service: ([0-9.]+)", res.stdout)
    assert m is not None, res.stdout
    assert float(m.group(1)) <= MAX_EXPOSURE


def test_only_the_accepted_exposures_remain() -> None:
    analyze = _tool("systemd-analyze")
    res = _run([analyze, "--offline=true", "security", "--json=short", str(UNIT)])
    assert res.returncode == 0, res.stderr
    items = json.loads(res.stdout)
    exposed = {i["json_field"] for i in items if not i["set"] and i["exposure"] is not None}
    assert exposed <= set(ACCEPTED_EXPOSURES), sorted(exposed - set(ACCEPTED_EXPOSURES))


def test_verify_is_clean(tmp_path: Path) -> None:
    analyze = _tool("systemd-analyze")
    venv_exec = Path(sys.prefix) / "bin" / "estimator-svc"
    assert os.access(venv_exec, os.X_OK), f"{venv_exec}: pip install -e . first"
    text = UNIT.read_text()
    assert text.count(SHIPPED_EXEC) == 1
    copy = tmp_path / UNIT.name
    # Quoted: the checkout, which holds the venv, may lie at a path with spaces.
    copy.write_text(text.replace(SHIPPED_EXEC, unit_path(venv_exec)))
    res = _run([analyze, "verify", "--man=no", str(copy)])
    lines = (res.stdout + res.stderr).splitlines()
    ours = [ln for ln in lines if str(copy) in ln or UNIT.name in ln]
    assert ours == [], "\n".join(lines)
    assert res.returncode == 0, "\n".join(lines)


def test_unit_contract() -> None:
    """What the daemon, install.sh and the gateway config rely on, in one place."""
    e = unit_entries(UNIT.read_text())
    svc = "Service"
    assert _values(e, svc, "Type") == ["notify"]
    assert _values(e, svc, "NotifyAccess") == ["main"]
    assert _values(e, svc, "Restart") == ["on-failure"]
    # The CLI's exit status for a configuration error (see test_config_error_exits_2).
    assert _values(e, svc, "RestartPreventExitStatus") == ["2"]
    assert _values(e, svc, "ExecStartPre") == []  # its failure would restart-loop
    assert _values(e, svc, "WatchdogSec") == ["2s"]
    assert _values(e, svc, "User") == ["estimator"]
    assert _values(e, svc, "DynamicUser") == []
    assert _values(e, svc, "CapabilityBoundingSet") == [""]
    assert _values(e, svc, "AmbientCapabilities") == [""]
    assert _values(e, svc, "PrivateNetwork") == []
    # Numba's JIT needs writable memory made executable (the unit says why it is off).
    assert _values(e, svc, "MemoryDenyWriteExecute") == []
    assert _values(e, svc, "RestrictRealtime") == ["yes"]
    families = " ".join(_values(e, svc, "RestrictAddressFamilies")).split()
    assert set(families) == {"AF_CAN", "AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"}
    assert _values(e, "Unit", "StartLimitIntervalSec") and _values(e, "Unit", "StartLimitBurst")
    (exec_start,) = _values(e, svc, "ExecStart")
    assert exec_start == f"{SHIPPED_EXEC} run --config %E/estimator-svc/estimator.toml"
    assert _values(e, svc, "ConfigurationDirectory") == ["estimator-svc"]
    assert _values(e, svc, "LogsDirectory") == ["estimator-svc"]
    assert _values(e, svc, "StateDirectory") == ["estimator-svc"]
    script = INSTALL.read_text()
    assert "PREFIX=/opt/estimator-svc\nVENV=$PREFIX/venv\n" in script
    assert "CONFIG_DIR=/etc/estimator-svc\nCONFIG=$CONFIG_DIR/estimator.toml\n" in script
    assert "SVC_USER=estimator\n" in script


def test_config_error_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """RestartPreventExitStatus=2 stops the restarts only because `run` exits 2 on a bad file."""
    bad = tmp_path / "bad.toml"
    bad.write_text('[bus]\nchanel = "can0"\n')
    assert cli_main(["run", "--config", str(bad)]) == 2
    assert cli_main(["run", "--config", str(tmp_path / "missing.toml")]) == 2
    assert cli_main(["check-config", str(bad)]) == 2
    assert "chanel" in capsys.readouterr().err


# -- networkd files -------------------------------------------------------------------------


def _networkd_strings() -> bytes:
    for path in NETWORKD:
        if os.path.exists(path):
            return Path(path).read_bytes()
    raise AssertionError(f"systemd-networkd not found at {NETWORKD}: install systemd")


@pytest.mark.parametrize("name", NETWORK_FILES)
def test_networkd_keys_exist(name: str) -> None:
    table = _networkd_strings()
    entries = unit_entries((DEPLOY / name).read_text())
    assert entries
    for section, key, _value in entries:
        assert f"\0{section}.{key}\0".encode() in table, f"{name}: [{section}] {key}= unknown"


def test_can_link_settings() -> None:
    e = unit_entries((DEPLOY / "estimator-svc-can0.network").read_text())
    assert _values(e, "Match", "Name") == ["can0"]
    assert _values(e, "CAN", "BitRate") == ["500K"]
    assert _values(e, "Link", "RequiredForOnline") == ["no"]
    (restart,) = _values(e, "CAN", "RestartSec")
    res = _run([_tool("systemd-analyze"), "timespan", restart])
    assert res.returncode == 0 and "100ms" in res.stdout, res.stdout + res.stderr
    vcan = unit_entries((DEPLOY / "estimator-svc-vcan0.netdev").read_text())
    assert _values(vcan, "NetDev", "Kind") == ["vcan"]
    assert b"\0vcan\0" in _networkd_strings()


# -- the gateway configuration --------------------------------------------------------------


def test_gateway_config_passes_check_config(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["check-config", str(GATEWAY_CONFIG)]) == 0
    assert "ok; bus socketcan can0" in capsys.readouterr().out
    cfg = load(GATEWAY_CONFIG)
    assert (cfg.bus.interface, cfg.bus.channel, cfg.bus.bitrate) == ("socketcan", "can0", 0)
    assert cfg.log.enabled and cfg.log.directory == Path("/var/log/estimator-svc")
    assert cfg.zenoh.enabled and not cfg.zenoh.multicast_scouting
    assert list(cfg.zenoh.listen) == ["tcp/127.0.0.1:7447"] and not cfg.zenoh.connect
    # Real-time scheduling comes from the unit; the daemon could not raise itself there.
    assert cfg.loop.realtime_priority == 0


# -- install.sh -----------------------------------------------------------------------------


def test_shellcheck_clean() -> None:
    res = _run([_tool("shellcheck"), "--shell=sh", str(INSTALL)])
    assert res.returncode == 0, res.stdout + res.stderr


@pytest.fixture
def host_guard(tmp_path: Path) -> tuple[dict[str, str], Path]:
    """PATH with stand-ins for the host commands that record any call, and the venv's bin."""
    guard = tmp_path / "guard-bin"
    guard.mkdir()
    calls = tmp_path / "host-calls.log"
    for name in HOST_COMMANDS:
        script = guard / name
        script.write_text(f'#!/bin/sh\necho "{name} $*" >> "{calls}"\nexit 97\n')
        script.chmod(0o755)
    path = os.pathsep.join([str(guard), str(Path(sys.prefix) / "bin"), os.environ["PATH"]])
    return {"PATH": path}, calls


def _install(root: Path, env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    res = _run(
        [str(INSTALL), "--root", str(root), "--no-systemctl", *args],
        env=env,
        timeout_s=INSTALL_TIMEOUT_S,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    return res


def snapshot(root: Path) -> dict[str, tuple[int, int, str]]:
    """Every path below root: (mode, mtime [ns], sha256 of a file's content)."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        digest = hashlib.sha256(p.read_bytes()).hexdigest() if stat.S_ISREG(st.st_mode) else ""
        out[str(p.relative_to(root))] = (st.st_mode, st.st_mtime_ns, digest)
    return out


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if not p.is_dir()}


def test_install_is_idempotent_and_uninstall_keeps_config_and_logs(
    tmp_path: Path, host_guard: tuple[dict[str, str], Path]
) -> None:
    env, calls = host_guard
    root = tmp_path / "root"
    first = _install(root, env, "--no-venv", "--vcan", "--enable", "--start")
    assert "would run: useradd" in first.stdout
    assert f"{root}/etc/estimator-svc/estimator.toml: ok" in first.stdout
    installed = {
        "etc/systemd/system/estimator-svc.service",
        "etc/estimator-svc/estimator.toml",
        *(f"etc/systemd/network/{n}" for n in NETWORK_FILES),
    }
    # check-config compiled the joint filter's kernels into the unit's cache directory
    # (Numba's index and object files), for the service's first start to load.
    files = _files(root)
    cache = {f for f in files if f.startswith("var/cache/estimator-svc/")}
    assert cache and all(f.endswith((".nbi", ".nbc")) for f in cache), sorted(cache)
    assert files - cache == installed
    for rel in installed - {"etc/estimator-svc/estimator.toml"}:
        assert (root / rel).read_bytes() == (DEPLOY / Path(rel).name).read_bytes()
        assert stat.S_IMODE((root / rel).stat().st_mode) == 0o644
    config = root / "etc/estimator-svc/estimator.toml"
    assert config.read_bytes() == GATEWAY_CONFIG.read_bytes()
    assert stat.S_IMODE(config.stat().st_mode) == 0o640

    before = snapshot(root)
    second = _install(root, env, "--no-venv", "--vcan", "--enable", "--start")
    assert snapshot(root) == before
    assert "installed " not in second.stdout

    # A user's configuration and bit rate survive a reinstall; the unit is ours to replace.
    config.write_text(config.read_text().replace('vehicle_id = "default"', 'vehicle_id = "v7"'))
    can = root / "etc/systemd/network/estimator-svc-can0.network"
    can.write_text(can.read_text().replace("BitRate=500K", "BitRate=1M"))
    unit = root / "etc/systemd/system/estimator-svc.service"
    unit.write_text(unit.read_text() + "# local edit\n")
    third = _install(root, env, "--no-venv")
    assert 'vehicle_id = "v7"' in config.read_text()
    assert "BitRate=1M" in can.read_text()
    assert unit.read_bytes() == UNIT.read_bytes()
    assert f"kept {config}" in third.stdout

    logs = root / "var/log/estimator-svc"
    logs.mkdir(parents=True)
    (logs / "estimator-20250101T000000-000.mcap").write_bytes(b"\x89MCAP0\r\n")
    (root / "opt/estimator-svc/venv/bin").mkdir(parents=True)  # as a real install leaves it
    _install(root, env, "--uninstall")
    assert _files(root) == {
        "etc/estimator-svc/estimator.toml",
        "etc/systemd/network/estimator-svc-can0.network",  # changed by the user: kept
        "var/log/estimator-svc/estimator-20250101T000000-000.mcap",
    }
    assert not (root / "opt/estimator-svc").exists()

    _install(root, env, "--uninstall", "--purge")
    assert _files(root) == set()
    assert not (root / "etc/estimator-svc").exists() and not logs.exists()
    assert not calls.exists(), calls.read_text()


def test_install_refuses_bad_arguments(
    tmp_path: Path, host_guard: tuple[dict[str, str], Path]
) -> None:
    env, calls = host_guard
    for args in (["--bogus"], ["--purge"], [str(tmp_path)]):
        res = _run([str(INSTALL), "--root", str(tmp_path / "r"), "--no-systemctl", *args], env=env)
        assert res.returncode == 1, (args, res.stdout, res.stderr)
        assert "install.sh: error:" in res.stderr
    res = _run([str(INSTALL), "--help"], env=env)
    assert res.returncode == 0 and "--no-systemctl" in res.stdout
    assert not calls.exists()


def test_host_mode_calls_into_a_root(tmp_path: Path) -> None:
    """Without --no-systemctl: the account and systemd commands, pointed at --root.

    Stand-ins replace them (and ``id``, so the root check passes for any user); the
    ``useradd`` stand-in adds the user to the root's passwd and group files, as the real one
    does with ``--root``.
    """
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    (root / "etc/passwd").write_text("root:x:0:0::/root:/bin/sh\n")
    (root / "etc/group").write_text("root:x:0:\n")
    bin_dir = tmp_path / "stub-bin"
    bin_dir.mkdir()
    calls = tmp_path / "calls.log"
    stubs = {
        "id": "echo 0",
        "useradd": (
            f'echo "useradd $*" >> "{calls}"\n'
            "r=${1#--root=}\n"
            'echo "estimator:x:990:990::/nonexistent:/usr/sbin/nologin" >> "$r/etc/passwd"\n'
            'echo "estimator:x:990:" >> "$r/etc/group"'
        ),
        "systemctl": f'echo "systemctl $*" >> "{calls}"\ncase "$*" in *is-*) exit 1 ;; esac',
    }
    for name in ("userdel", "chgrp", "networkctl"):
        stubs[name] = f'echo "{name} $*" >> "{calls}"'
    for name, body in stubs.items():
        (bin_dir / name).write_text(f"#!/bin/sh\n{body}\n")
        (bin_dir / name).chmod(0o755)
    env = {
        "PATH": os.pathsep.join([str(bin_dir), str(Path(sys.prefix) / "bin"), os.environ["PATH"]])
    }

    def run(*args: str) -> list[str]:
        calls.unlink(missing_ok=True)
        res = _run([str(INSTALL), "--root", str(root), "--no-venv", *args], env=env)
        assert res.returncode == 0, res.stdout + res.stderr
        return calls.read_text().splitlines() if calls.exists() else []

    config = f"{root}/etc/estimator-svc/estimator.toml"
    assert run("--enable") == [
        f"useradd --root={root} --system --user-group --no-create-home --home-dir /nonexistent"
        " --shell /usr/sbin/nologin --comment friction estimator estimator",
        f"chgrp 990 {config}",
        f"systemctl --root={root} enable systemd-networkd.service",
        f"systemctl --root={root} disable systemd-networkd-wait-online.service",
        f"systemctl --root={root} enable estimator-svc.service",
    ]
    assert run() == [f"chgrp 990 {config}"]  # the user exists now
    assert run("--uninstall") == [f"userdel --root={root} estimator"]
