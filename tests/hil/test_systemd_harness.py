"""Proof of the systemd-in-user-mode-linux harness (:mod:`tests.hil.systemd_uml`).

One boot (module fixture) of real systemd runs a test script that drives small demo units with
``systemctl`` and leaves what it saw in the results folder; the tests below check it:

* a ``Type=notify`` shell service is ``activating`` until it sends ``READY=1`` through
  ``systemd-notify`` (``NotifyAccess=all``), then ``active (running)``, and
  ``systemctl status`` shows its ``STATUS=`` text;
* a ``WatchdogSec=`` Python service that is frozen with ``kill -STOP`` is killed and
  restarted by systemd (``NRestarts=1``, new main PID);
* ``systemctl stop`` stops a service; a ``User=`` service runs as a user that exists only in
  the guest's replacement ``/etc/passwd``; writes to the guest's ``/etc`` stay in the guest;
* ``systemctl poweroff --force --force`` ends the VM: the host gets the script's exit status
  and the journal without running into its timeout, and ``/`` is still mounted read-only.

Like ``test_uml_harness.py`` this does **not** skip without UML: CI installs it, so a missing
piece must fail loudly with the reason.
"""

from __future__ import annotations

import os
import sys
import tempfile
import textwrap
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.hil.systemd_uml import (
    SystemdUmlResult,
    run_systemd_in_uml,
    systemd_available,
    unit_path,
    with_system_user,
)

#: Host-side limit of the boot; the whole module should take well under a minute.
TIMEOUT_S = 90.0

WATCHDOG_PY = textwrap.dedent(
    """
    import os, socket, time

    addr = os.environ["NOTIFY_SOCKET"]
    if addr.startswith("@"):
        addr = "\\0" + addr[1:]
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.sendto(b"READY=1\\nSTATUS=pinging the watchdog", addr)
    period = int(os.environ["WATCHDOG_USEC"]) / 1e6 / 4
    while True:
        sock.sendto(b"WATCHDOG=1", addr)
        time.sleep(period)
    """
)

WHOAMI_PY = "import os, pwd; print(pwd.getpwuid(os.getuid()).pw_name)"


def units(results: Path) -> dict[str, str]:
    """The demo units; the watchdog demo's script lies in the shared results folder."""
    return {
        # Ready only once the test script creates the gate file.
        "notify-demo.service": textwrap.dedent(
            """\
            [Unit]
            Description=Type=notify demo (shell + systemd-notify)
            [Service]
            Type=notify
            NotifyAccess=all
            ExecStart=/bin/sh -c 'while [ ! -e /run/notify-demo.go ]; do sleep 0.1; done; \
            systemd-notify --ready --status="serving 42 requests"; exec sleep infinity'
            TimeoutStartSec=30
            """
        ),
        "watchdog-demo.service": textwrap.dedent(
            f"""\
            [Unit]
            Description=WatchdogSec= demo (Python pinging WATCHDOG=1)
            [Service]
            Type=notify
            ExecStart={unit_path(sys.executable)} {unit_path(results / "watchdog_demo.py")}
            WatchdogSec=3
            Restart=on-failure
            RestartSec=200ms
            # The frozen process gets SIGABRT (+SIGCONT); do not wait long for it to dump.
            TimeoutAbortSec=3
            """
        ),
        "user-demo.service": textwrap.dedent(
            f"""\
            [Unit]
            Description=User= demo (user from the replacement /etc/passwd)
            [Service]
            Type=oneshot
            RemainAfterExit=yes
            User=hildemo
            ExecStart={unit_path(sys.executable)} -c "{WHOAMI_PY}"
            """
        ),
    }


TEST_SCRIPT = textwrap.dedent(
    """\
    R="$HIL_RESULTS"
    show() {  # show UNIT PROPS FILE
        systemctl show -p "$2" "$1" >"$R/$3.txt"
    }
    wait_for() {  # wait_for UNIT PROP VALUE SECONDS: poll `systemctl show` for PROP=VALUE
        end=$(($(date +%s) + $4))
        while [ "$(systemctl show -p "$2" --value "$1")" != "$3" ]; do
            [ "$(date +%s)" -lt "$end" ] || { echo "timeout: $1 $2 != $3" >&2; return 1; }
            sleep 0.2
        done
    }
    rc=0
    systemctl is-system-running >"$R/system_state.txt"

    # --- Type=notify: activating until READY=1, then active (running) with STATUS= text ---
    systemctl start --no-block notify-demo.service
    wait_for notify-demo.service SubState start 20 || rc=1
    sleep 1  # still not ready a second later
    show notify-demo.service ActiveState,SubState,StatusText notify_before
    touch /run/notify-demo.go
    timeout 30 systemctl start notify-demo.service || rc=1  # returns once READY=1 arrived
    show notify-demo.service ActiveState,SubState,StatusText,MainPID notify_after
    systemctl status --no-pager notify-demo.service >"$R/notify_status.txt"
    timeout 30 systemctl stop notify-demo.service || rc=1
    show notify-demo.service ActiveState,SubState,Result,MainPID notify_stopped

    # --- WatchdogSec=: a frozen process is killed and restarted ---
    timeout 60 systemctl start watchdog-demo.service || rc=1
    show watchdog-demo.service ActiveState,SubState,MainPID,NRestarts,WatchdogUSec wd_before
    kill -STOP "$(systemctl show -p MainPID --value watchdog-demo.service)"
    wait_for watchdog-demo.service NRestarts 1 30 || rc=1
    wait_for watchdog-demo.service SubState running 30 || rc=1
    show watchdog-demo.service ActiveState,SubState,MainPID,NRestarts wd_after
    timeout 30 systemctl stop watchdog-demo.service || rc=1

    # --- /etc is writable, through an overlay that only the guest sees ---
    echo guest-only >/etc/hil-systemd-overlay-probe
    cat /etc/hil-systemd-overlay-probe >"$R/etc_probe.txt"

    # --- User= from the replacement /etc/passwd ---
    timeout 60 systemctl start user-demo.service || rc=1
    journalctl -b -u user-demo.service -o cat --no-pager >"$R/user_demo.txt"
    exit $rc
    """
)


def props(path: Path) -> dict[str, str]:
    """``systemctl show`` output (KEY=VALUE lines) as a dict."""
    pairs = (line.partition("=") for line in path.read_text().splitlines() if "=" in line)
    return {key: value for key, _, value in pairs}


@pytest.fixture(scope="module")
def host_tmp_marker() -> Iterator[Path]:
    """A file in the host's /tmp, created before the boot (systemd must never clean it)."""
    marker = Path(tempfile.gettempdir()) / f"hil_systemd_marker_{os.getpid()}_{uuid.uuid4().hex}"
    marker.write_text("host /tmp marker\n")
    yield marker
    marker.unlink(missing_ok=True)


@pytest.fixture(scope="module")
def booted(tmp_path_factory: pytest.TempPathFactory, host_tmp_marker: Path) -> SystemdUmlResult:
    reason = systemd_available()
    if reason is not None:
        pytest.fail(f"systemd-in-UML harness unavailable: {reason}", pytrace=False)
    results = tmp_path_factory.mktemp("systemd")
    (results / "watchdog_demo.py").write_text(WATCHDOG_PY)
    t0 = time.monotonic()
    result = run_systemd_in_uml(
        TEST_SCRIPT,
        results_dir=results,
        units=units(results),
        files=with_system_user("hildemo"),
        timeout_s=TIMEOUT_S,
    )
    print(
        f"\nsystemd-in-UML: boot to test unit {result.boot_s:.2f} s, "
        f"boot wall {result.wall_s:.2f} s, call {time.monotonic() - t0:.2f} s"
    )
    return result


def test_script_ran_and_poweroff_ended_the_vm(booted: SystemdUmlResult) -> None:
    assert booted.returncode == 0, booted.describe()
    assert booted.service_result == "success exited 0", booted.describe()
    assert booted.wall_s < TIMEOUT_S - 5, booted.describe()
    assert "timeout after" not in booted.console, booted.describe()
    assert "Startup finished" in booted.journal, booted.describe()
    state = (booted.results_dir / "system_state.txt").read_text().strip()
    assert state == "running", booted.describe()


def test_host_root_stayed_read_only(booted: SystemdUmlResult, host_tmp_marker: Path) -> None:
    assert booted.root_opts.split(",")[0] == "ro", booted.describe()
    assert host_tmp_marker.read_text() == "host /tmp marker\n"
    # The guest wrote to its /etc overlay; the host's /etc has no such file.
    assert (booted.results_dir / "etc_probe.txt").read_text() == "guest-only\n"
    assert not Path("/etc/hil-systemd-overlay-probe").exists()


def test_notify_service_is_active_only_after_ready(booted: SystemdUmlResult) -> None:
    results = booted.results_dir
    before = props(results / "notify_before.txt")
    assert (before["ActiveState"], before["SubState"]) == ("activating", "start"), before
    after = props(results / "notify_after.txt")
    assert (after["ActiveState"], after["SubState"]) == ("active", "running"), after
    assert after["StatusText"] == "serving 42 requests", after
    status = (results / "notify_status.txt").read_text()
    assert "Active: active (running)" in status, status
    assert 'Status: "serving 42 requests"' in status, status


def test_stop_stops_the_service(booted: SystemdUmlResult) -> None:
    stopped = props(booted.results_dir / "notify_stopped.txt")
    assert stopped == {
        "ActiveState": "inactive",
        "SubState": "dead",
        "Result": "success",
        "MainPID": "0",
    }, stopped


def test_watchdog_restarts_a_frozen_service(booted: SystemdUmlResult) -> None:
    before = props(booted.results_dir / "wd_before.txt")
    after = props(booted.results_dir / "wd_after.txt")
    assert before["WatchdogUSec"] == "3s", before
    assert (before["SubState"], before["NRestarts"]) == ("running", "0"), before
    assert (after["SubState"], after["NRestarts"]) == ("running", "1"), after
    assert after["MainPID"] != before["MainPID"], (before, after)
    assert "watchdog-demo.service: Watchdog timeout" in booted.journal, booted.describe()


def test_user_from_replacement_passwd(booted: SystemdUmlResult) -> None:
    assert "hildemo" in (booted.results_dir / "user_demo.txt").read_text().splitlines()


def test_safety_masks_cannot_be_replaced(tmp_path: Path) -> None:
    for name in ("systemd-remount-fs.service", "systemd-tmpfiles-setup.service.d/x.conf"):
        with pytest.raises(ValueError, match="stays masked"):
            run_systemd_in_uml("true", results_dir=tmp_path, units={name: "[Service]\n"})


def test_with_system_user_adds_a_new_user_only() -> None:
    files = with_system_user("hildemo")
    user = files["/etc/passwd"].splitlines()[-1].split(":")
    assert user[0] == "hildemo" and user[2] == user[3] and int(user[2]) < 1000, user
    assert files["/etc/group"].splitlines()[-1] == f"hildemo:x:{user[3]}:"
    with pytest.raises(ValueError):
        with_system_user("root")
