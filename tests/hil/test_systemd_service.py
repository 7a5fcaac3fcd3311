"""The real systemd unit (deploy/estimator-svc.service) under real systemd.

One boot of systemd 252 in user-mode-linux (:mod:`tests.hil.systemd_uml`, host root read-only)
installs the service the way a gateway gets it -- ``deploy/install.sh --no-venv`` puts the
unit, the user ``estimator`` and the configuration in place and runs ``check-config``; the
venv the unit names (``/opt/estimator-svc/venv``) is a symlink to this checkout's venv --
and a simulated ECU feeds ``vcan0``.  The guest script drives the unit with ``systemctl``,
records what it saw (``systemctl show`` snapshots stamped with the guest's monotonic clock,
``/proc/uptime``, which is the clock of systemd's ``*TimestampMonotonic`` properties and of
``journalctl -o short-monotonic`` in a guest that never suspends) and copies the MCAP files
out; the tests below check:

1. ``Type=notify``: the unit is ``activating (start)`` with its process running and no status
   text for the whole start-up, and becomes ``active (running)`` only once the service sent
   READY=1 (after it logged ``running on``, i.e. after the bus, the output worker with the
   MCAP log and Zenoh were open: Zenoh listens by then and the log file exists);
2. ``systemctl status`` shows the service's STATUS= text (state and frame count);
3. ``kill -STOP`` of the main process: systemd's watchdog (WatchdogSec=2s) kills it and
   Restart=on-failure starts a new one, NRestarts goes to 1;
4. ``systemctl stop`` ends it within 2 s and leaves a finished MCAP file (summary and index,
   messages on ``/estimate``);
5. a configuration with an unknown key fails the start with the service's ``config error:``
   line in the journal, exit status 2, Result=exit-code and no restart
   (RestartPreventExitStatus=2).

The unit is used as shipped, with one test-only drop-in (:func:`drop_in`).  The guest's
configuration is deploy/estimator.toml with the bus on ``vcan0``, a 10 ms loop and the inputs
every 20 ms: every system call in UML is a ptrace round trip, so the 1 ms loop of a real kernel
cannot keep up, and on a loaded host neither can a 10 ms loop with its inputs at the same rate
(see tests/hil/inside/conftest.py).

Like the other UML tests this does not skip when UML is missing: it fails with the reason.
"""

from __future__ import annotations

import os
import re
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.summary import Summary

from sim_ecu.ecu import cached_truth
from sim_ecu.scenarios import get_scenario
from tests.hil.systemd_uml import (
    SystemdUmlResult,
    run_systemd_in_uml,
    systemd_available,
    unit_path,
)
from tests.hil.uml import (
    GUEST_RESULTS_DIR,
    UML_CYCLE_MS,
    UML_PERIOD_MS,
    default_guest_env,
    guest_dirs,
)

REPO = Path(__file__).resolve().parents[2]
UNIT_NAME = "estimator-svc.service"
UNIT = REPO / "deploy" / UNIT_NAME
GATEWAY_CONFIG = REPO / "deploy" / "estimator.toml"
CONFIG_PATH = "/etc/estimator-svc/estimator.toml"
GUEST_CONFIG_PATH = "/etc/hil-estimator/vcan0.toml"
BROKEN_CONFIG_PATH = "/etc/hil-estimator/broken.toml"
LOG_DIR = "/var/log/estimator-svc"
SCENARIO = "ice"
PERIOD_MS = UML_PERIOD_MS
CYCLE_MS = UML_CYCLE_MS
INPUT_TIMEOUT_MS = 10 * CYCLE_MS
BAD_KEY = "loop.perod_ms"
HOMES = (Path("/root"), Path("/home"), Path("/run/user"))
"""What the unit's ProtectHome=yes hides from the service."""
PRIVATE_TMP = (Path("/tmp"), Path("/var/tmp"))
"""What the unit's PrivateTmp=yes replaces for the service."""

TIMEOUT_S = 360.0
"""Host-side limit of the boot.  The whole run took 35-55 s on a 2-CPU machine at ~50 us a
guest system call; on a loaded host (~265 us) the service alone takes ~22 s to start (its
imports), and it starts twice."""

STOP_LIMIT_S = 2.0
"""`systemctl stop` ends the service within this."""
RESTART_SLACK_S = 3.0
"""Allowed beyond WatchdogSec + RestartSec from the STOP to the new process.  The timeout
itself comes at most WatchdogSec + `WATCHDOG_LATE_S` after the STOP.  Then: the
frozen process and its output worker get SIGABRT (+SIGCONT), print every thread's traceback
(PYTHONFAULTHANDLER) and die (about 0.1 s in UML); systemd's restart timer may fire up to
0.25 s late (sd-event's default timer accuracy); fork and exec of the new process.  3 s
leaves room for a loaded CI machine, but not for a restart that waits for a SIGKILL after
TimeoutAbortSec (= TimeoutStopSec, 15 s)."""
WATCHDOG_LATE_S = 0.5
"""How late systemd's watchdog may fire after WatchdogSec without a ping: its timer has
sd-event's default accuracy of 0.25 s (measured here: 2.00-2.16 s after the STOP), plus
scheduling in UML."""
NO_RESTART_WAIT_S = 4
"""How long the script watches a unit failed by a configuration error for a restart: four
times RestartSec."""


def unit_setting(key: str) -> str:
    """The value of ``key=`` in the shipped unit (the last assignment wins, as in systemd)."""
    values = re.findall(rf"^{key}=(.*)$", UNIT.read_text(), flags=re.M)
    assert values, f"{UNIT.name} has no {key}="
    return values[-1].strip()


def seconds(value: str) -> float:
    """A systemd time span of the simple kinds the unit uses (``2s``, ``1s``, ``500ms``)."""
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(ms|s|min)?", value)
    assert m, f"cannot read the time span {value!r}"
    return float(m[1]) * {"ms": 1e-3, "s": 1.0, "min": 60.0, None: 1.0}[m[2]]


def drop_in() -> str:
    """The only change to the shipped unit, for where this checkout and its Python lie.

    The service runs this checkout's venv (``/opt/estimator-svc/venv`` is a symlink to it), the
    package the venv has from the checkout (an editable install) and the venv's base
    interpreter.  The unit hides the homes (``ProtectHome=yes``) and ``/tmp`` and ``/var/tmp``
    (``PrivateTmp=yes``) from the service, but the checkout may lie below ``/root`` or
    ``/tmp``, and this machine's interpreter is a pyenv build below ``/root``.  The harness
    shows them all in the guest (:func:`tests.hil.uml.guest_dirs`); for the service,
    ``ProtectHome=tmpfs`` keeps the homes hidden (an empty tmpfs instead of an inaccessible
    directory) and ``BindReadOnlyPaths=`` puts just those directories back, read-only.  A
    gateway's venv is built from /usr/bin/python3 below /opt (install.sh) and needs none of
    this.
    """
    dirs = [Path(d) for d in guest_dirs()]
    in_home = [d for d in dirs if any(d.is_relative_to(h) for h in HOMES)]
    in_tmp = [d for d in dirs if any(d.is_relative_to(t) for t in PRIVATE_TMP)]
    if not in_home and not in_tmp:
        return ""
    lines = [
        "# tests/hil/test_systemd_service.py: the checkout or its Python lies where the unit",
        "# hides it from the service; see drop_in() there. Not needed on a gateway.",
        "[Service]",
    ]
    if in_home:
        lines.append("ProtectHome=tmpfs")
    lines.append("BindReadOnlyPaths=" + " ".join(unit_path(d) for d in sorted(in_home + in_tmp)))
    return "\n".join(lines) + "\n"


def guest_config() -> str:
    """deploy/estimator.toml with the bus on vcan0 and the loop at `PERIOD_MS`."""
    text, n = re.subn(
        r'^channel = "can0"', 'channel = "vcan0"', GATEWAY_CONFIG.read_text(), flags=re.M
    )
    assert n == 1, f'{GATEWAY_CONFIG.name}: no single channel = "can0" line to replace'
    lines = ["", "# tests/hil/test_systemd_service.py: UML is slow (see there)", "[loop]"]
    lines.append(f"period_ms = {PERIOD_MS}")
    for name in ("vehicle_speed", "wheel_speed", "brake"):
        lines += [f"[inputs.{name}]", f"timeout_ms = {INPUT_TIMEOUT_MS}"]
    return text + "\n".join(lines) + "\n"


def broken_config() -> str:
    """`guest_config` with a misspelt key."""
    good = f"period_ms = {PERIOD_MS}\n"
    text = guest_config()
    assert text.count(good) == 1
    return text.replace(good, f"{BAD_KEY.split('.')[1]} = {PERIOD_MS}\n")


TEST_SCRIPT = textwrap.dedent(
    r"""
    R="$HIL_RESULTS"
    U=estimator-svc.service
    rc=0
    fail() { echo "FAIL: $*" >&2; rc=1; }
    up() { read -r u _ </proc/uptime; echo "$u"; }
    mark() { echo "$1 $(up)" >>"$R/marks.txt"; }
    # snap FILE PROPS: append "@ UPTIME" and the KEY=VALUE lines; the lines are left in $S
    snap() {
        t=$(up)
        S=$(systemctl show -p "$2" "$U")
        printf '@ %s\n%s\n' "$t" "$S" >>"$R/$1.txt"
    }
    # until_state FILE PROPS SECONDS COND: snapshot every 0.2 s until COND (a shell test on
    # $S) holds. Not faster: UML has one CPU, and each snapshot costs a few process starts.
    until_state() {
        end=$(($(date +%s) + $3))
        while :; do
            snap "$1" "$2"
            eval "$4" && return 0
            [ "$(date +%s)" -lt "$end" ] || { fail "timeout waiting in $1"; return 1; }
            sleep 0.2
        done
    }
    val() { printf '%s\n' "$S" | sed -n "s/^$1=//p"; }
    mark script
    systemctl is-system-running >"$R/system_state.txt"

    # --- install as on a gateway; the unit's venv is this checkout's ------------------------
    mkdir -p /opt/estimator-svc && ln -s "$HIL_VENV" /opt/estimator-svc/venv
    sh "$HIL_REPO/deploy/install.sh" --no-venv "$HIL_REPO" >"$R/install.txt" 2>&1 \
        || fail "install.sh"
    mark installed
    systemctl cat "$U" >"$R/unit_cat.txt" 2>&1
    stat -c '%U:%G %a' /etc/estimator-svc/estimator.toml >"$R/config_owner.txt"
    # The test's configuration (vcan0, 10 ms) into the installed file (keeps owner and mode).
    cat /etc/hil-estimator/vcan0.toml >/etc/estimator-svc/estimator.toml

    # --- the simulated ECU on vcan0, for the whole run ---------------------------------------
    python -m sim_ecu.cli run --scenario "$HIL_SCENARIO" --interface socketcan \
        --channel vcan0 --all-cycles-ms "$HIL_CYCLE_MS" --duration 300 --quiet \
        >"$R/ecu.txt" 2>&1 &
    ECU=$!

    # --- 1. activating until READY=1, then active (running) ----------------------------------
    P=ActiveState,SubState,MainPID,StatusText
    T=ExecMainStartTimestampMonotonic,ActiveEnterTimestampMonotonic,MainPID,NRestarts
    mark start
    systemctl start --no-block "$U"
    until_state start "$P" 90 \
        '[ "$(val ActiveState)" = active ] || [ "$(val ActiveState)" = failed ]'
    mark left_activating
    # What READY=1 promised: Zenoh listens (127.0.0.1:7447 in LISTEN), the MCAP log exists.
    grep -i ' 0100007F:1D17 00000000:0000 0A ' /proc/net/tcp >"$R/ready_listen.txt"
    ls "$LOGS" >"$R/ready_logs.txt"
    timeout 60 systemctl start "$U" || fail "start"
    snap started "$T,WatchdogUSec,ActiveState,SubState"

    # --- 2. STATUS= in systemctl status (frames counted once the ECU's frames arrive) -------
    sleep 2
    systemctl status --no-pager --lines=0 "$U" >"$R/status.txt" 2>&1

    # --- 2b. the wall clock jumps +1 h, then back: no missed ping, no restart ---
    snap jump_before NRestarts,MainPID,ActiveState
    mark jump
    date -s "@$(( $(date +%s) + 3600 ))" >/dev/null || fail "date +1h"
    sleep 3
    date -s "@$(( $(date +%s) - 3600 ))" >/dev/null || fail "date -1h"
    sleep 3
    mark jump_end
    snap jump_after NRestarts,MainPID,ActiveState,SubState,StatusText

    # --- 3. watchdog: a frozen main process is killed and restarted --------------------------
    pid=$(systemctl show -p MainPID --value "$U")
    echo "$pid" >"$R/wd_pid.txt"
    mark wd_stop
    kill -STOP "$pid"
    until_state wd "$P,NRestarts" 60 \
        '[ "$(val ActiveState)" = active ] && [ "$(val MainPID)" != "$pid" ]'
    mark wd_active
    snap wd_after "$T,ActiveState,SubState"
    sleep 2

    # --- 4. systemctl stop: quick, with a finished MCAP file ---------------------------------
    # (No `systemctl show` afterwards: systemd unloads an inactive unit nothing refers to, and
    # its properties start over. The journal has systemd's times and the service's last line.)
    mark stop
    timeout 30 systemctl stop "$U" || fail "stop"
    mark stopped
    mkdir -p "$R/mcap"
    ls -t "$LOGS" >"$R/mcap/newest_first.txt"
    cp "$LOGS"/*.mcap "$R/mcap/" || fail "no MCAP file in $LOGS"

    # --- 5. a configuration error: failed at once, no restart --------------------------------
    snap bad_before NRestarts
    cat /etc/hil-estimator/broken.toml >/etc/estimator-svc/estimator.toml
    mark bad_start
    timeout 60 systemctl start "$U" >"$R/bad_start.txt" 2>&1
    echo $? >"$R/bad_start_rc.txt"
    mark bad_failed
    snap bad ActiveState,SubState,Result,ExecMainCode,ExecMainStatus,ExecMainPID,NRestarts
    sleep "$HIL_NO_RESTART_WAIT"
    snap bad_later ActiveState,SubState,Result,ExecMainCode,ExecMainStatus,ExecMainPID,NRestarts
    # The service's lines carry syslog priorities: -p err holds the config error and no info.
    journalctl -b -u "$U" -p err -o cat --no-pager >"$R/journal_err.txt" 2>&1
    mark end

    kill "$ECU" 2>/dev/null
    wait "$ECU" 2>/dev/null
    exit $rc
    """
)


# --- reading what the guest left -----------------------------------------------------------


@dataclass
class Snap:
    """One ``systemctl show`` snapshot and the guest's monotonic time when it was taken."""

    t: float
    props: dict[str, str]

    def __getitem__(self, key: str) -> str:
        return self.props[key]


def snaps(path: Path) -> list[Snap]:
    """The snapshots `snap` appended to ``path``, oldest first."""
    out: list[Snap] = []
    for line in path.read_text().splitlines():
        if line.startswith("@ "):
            out.append(Snap(float(line[2:]), {}))
        elif "=" in line and out:
            key, _, value = line.partition("=")
            out[-1].props[key] = value
    return out


def mono_s(snap: Snap, prop: str) -> float:
    """A ``*TimestampMonotonic`` property [s]."""
    return int(snap[prop]) / 1e6


JOURNAL_LINE = re.compile(r"^\[\s*(\d+\.\d+)\]\s+\S+\s+([^:]+):\s(.*)$")


def journal(result: SystemdUmlResult) -> list[tuple[float, str, str]]:
    """``(monotonic s, identifier[pid], message)`` of each short-monotonic journal line."""
    out = []
    for line in result.journal.splitlines():
        m = JOURNAL_LINE.match(line)
        if m:
            out.append((float(m[1]), m[2], m[3]))
    return out


def first(entries: list[tuple[float, str, str]], text: str, after: float = 0.0) -> float:
    """Time of the first journal line after ``after`` whose message contains ``text``."""
    times = [t for t, _, msg in entries if text in msg and t >= after]
    assert times, f"no journal line with {text!r} after {after:.3f} s"
    return times[0]


def count(entries: list[tuple[float, str, str]], text: str, after: float = 0.0) -> int:
    return sum(1 for t, _, msg in entries if text in msg and t >= after)


@dataclass
class Run:
    result: SystemdUmlResult
    marks: dict[str, float]
    journal: list[tuple[float, str, str]]
    wall_s: float

    @property
    def dir(self) -> Path:
        return self.result.results_dir


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    reason = systemd_available()
    if reason is not None:
        pytest.fail(f"systemd-in-UML harness unavailable: {reason}", pytrace=False)
    if not (Path(sys.prefix) / "bin" / "estimator-svc").is_file():
        pytest.fail(f"run this from the project's venv: no estimator-svc in {sys.prefix}/bin")
    results = tmp_path_factory.mktemp("systemd-service")
    # The ECU's plant trajectory, integrated on the host (much faster than in the guest).
    old = os.environ.get("FRICTION_CACHE_DIR")
    os.environ["FRICTION_CACHE_DIR"] = str(results / "cache")
    try:
        cached_truth(get_scenario(SCENARIO))
    finally:
        if old is None:
            del os.environ["FRICTION_CACHE_DIR"]
        else:
            os.environ["FRICTION_CACHE_DIR"] = old
    env = {
        **default_guest_env(),
        "FRICTION_CACHE_DIR": f"{GUEST_RESULTS_DIR}/cache",
        "HIL_REPO": str(REPO),
        "HIL_VENV": sys.prefix,
        "HIL_SCENARIO": SCENARIO,
        "HIL_CYCLE_MS": str(CYCLE_MS),
        "HIL_NO_RESTART_WAIT": str(NO_RESTART_WAIT_S),
        "LOGS": LOG_DIR,
    }
    extra = drop_in()
    t0 = time.monotonic()
    result = run_systemd_in_uml(
        TEST_SCRIPT,
        results_dir=results,
        units={f"{UNIT_NAME}.d/hil-test.conf": extra} if extra else {},
        # Copied over the installed configuration by the script, after install.sh.
        files={GUEST_CONFIG_PATH: guest_config(), BROKEN_CONFIG_PATH: broken_config()},
        writable_dirs=["/opt"],
        env=env,
        cwd=REPO,
        timeout_s=TIMEOUT_S,
    )
    wall = time.monotonic() - t0
    marks = {}
    marks_file = results / "marks.txt"
    if marks_file.exists():
        for line in marks_file.read_text().splitlines():
            name, value = line.split()
            marks[name] = float(value)
    r = Run(result, marks, journal(result), wall)
    print(f"\nsystemd-in-UML service run: boot {result.boot_s:.2f} s, whole call {wall:.2f} s")
    return r


# --- the checks ------------------------------------------------------------------------------


def test_run_completed_with_host_root_read_only(run: Run) -> None:
    res = run.result
    assert res.root_opts.split(",")[0] == "ro", res.describe()
    assert res.returncode == 0, res.describe()
    assert res.service_result == "success exited 0", res.describe()
    assert (run.dir / "system_state.txt").read_text().strip() == "running", res.describe()
    install = (run.dir / "install.txt").read_text()
    assert "install.sh: done" in install, install
    assert f"installed {CONFIG_PATH}" in install, install
    assert (run.dir / "config_owner.txt").read_text().split() == ["root:estimator", "640"]
    unit = (run.dir / "unit_cat.txt").read_text()
    assert UNIT.read_text().strip() in unit, "the installed unit is not deploy/'s"


def test_active_only_after_ready(run: Run) -> None:
    start = snaps(run.dir / "start.txt")
    started = snaps(run.dir / "started.txt")[-1]
    activating = [s for s in start if s["ActiveState"] == "activating"]
    # The whole start-up was seen as activating (start), with the process running and no
    # status text yet (the service's first STATUS= comes with READY=1).
    assert len(activating) >= 3, start
    for s in activating:
        assert s["SubState"] == "start" and s["StatusText"] == "", s
    with_process = [s for s in activating if s["MainPID"] != "0"]
    assert with_process, "never saw the process while activating"
    assert with_process[-1].t - with_process[0].t >= 0.5, with_process
    # Then active (running), with the status READY=1 came with.
    end = start[-1]
    assert (end["ActiveState"], end["SubState"]) == ("active", "running"), end
    assert end["StatusText"], end
    assert end["MainPID"] == with_process[0]["MainPID"], (with_process[0], end)

    exec_start = mono_s(started, "ExecMainStartTimestampMonotonic")
    active = mono_s(started, "ActiveEnterTimestampMonotonic")
    # systemd entered "active" after the last activating snapshot, i.e. not at the exec.
    assert active > with_process[-1].t >= exec_start, (exec_start, with_process[-1], active)
    # ... and after the service logged "running on" (its last line before READY=1): the
    # journal stamps lines when journald reads them, so allow the two processes 0.5 s of
    # scheduling order between the log line and the notification.
    pid = end["MainPID"]
    running_on = [
        t
        for t, ident, msg in run.journal
        if ident == f"estimator-svc[{pid}]" and "running on" in msg
    ]
    assert running_on, f"no 'running on' line from estimator-svc[{pid}]"
    assert exec_start < running_on[0] <= active + 0.5, (exec_start, running_on[0], active)
    started_line = first(run.journal, f"Started {UNIT_NAME}", exec_start)
    assert started_line >= active - 0.01, (started_line, active)
    # What READY=1 stands for is up: Zenoh listens on 127.0.0.1:7447, the MCAP file exists.
    assert (run.dir / "ready_listen.txt").read_text().strip(), "Zenoh not listening at READY"
    assert any(n.endswith(".mcap") for n in (run.dir / "ready_logs.txt").read_text().split()), (
        "no MCAP file at READY"
    )
    print(
        f"\ntime to READY (exec to active): {active - exec_start:.2f} s; 'running on' "
        f"{running_on[0] - exec_start:.2f} s after the exec, {active - running_on[0]:+.3f} s "
        f"before active; {len(activating)} activating snapshots over "
        f"{activating[-1].t - activating[0].t:.2f} s"
    )


def test_status_shows_the_status_text(run: Run) -> None:
    status = (run.dir / "status.txt").read_text()
    assert "Active: active (running)" in status, status
    m = re.search(r'Status: "([^"]*)"', status)
    assert m, status
    text = m[1]
    state = text.split(";")[0]
    assert state in ("starting", "running", "degraded", "inputs_invalid"), text
    frames = re.search(r"(\d+) frames", text)
    assert frames and int(frames[1]) > 0, f"no frames counted (is the ECU sending?): {text}"
    print(f"\nsystemctl status: Status: {text!r}")


def test_a_wall_clock_jump_misses_no_watchdog_ping(run: Run) -> None:
    before = snaps(run.dir / "jump_before.txt")[-1]
    after = snaps(run.dir / "jump_after.txt")[-1]
    # 3 s after each jump (longer than WatchdogSec): the same process, never restarted, and
    # systemd saw no watchdog timeout (its watchdog and our pings both run on the monotonic
    # clock, which the jumps do not move; the journal's times are monotonic too).
    assert after["MainPID"] == before["MainPID"] and after["NRestarts"] == before["NRestarts"]
    assert (after["ActiveState"], after["SubState"]) == ("active", "running"), after
    assert count(run.journal, "Watchdog timeout", run.marks["jump"]) == count(
        run.journal, "Watchdog timeout", run.marks["wd_stop"]
    )
    assert after["StatusText"].split(";")[0] in ("running", "degraded", "inputs_invalid")


def test_watchdog_restarts_a_stopped_process(run: Run) -> None:
    started = snaps(run.dir / "started.txt")[-1]
    after = snaps(run.dir / "wd_after.txt")[-1]
    watchdog = seconds(unit_setting("WatchdogSec"))
    restart = seconds(unit_setting("RestartSec"))
    assert started["WatchdogUSec"] == unit_setting("WatchdogSec"), started
    old_pid = (run.dir / "wd_pid.txt").read_text().strip()
    assert started["MainPID"] == old_pid and started["NRestarts"] == "0", started
    assert after["MainPID"] not in (old_pid, "0"), after
    assert after["NRestarts"] == "1", after
    assert (after["ActiveState"], after["SubState"]) == ("active", "running"), after

    t_stop = run.marks["wd_stop"]
    t_timeout = first(run.journal, f"{UNIT_NAME}: Watchdog timeout", t_stop)
    t_exec = mono_s(after, "ExecMainStartTimestampMonotonic")
    t_active = mono_s(after, "ActiveEnterTimestampMonotonic")
    # The timeout comes WatchdogSec after the last ping systemd processed, which is at most
    # a ping period (WatchdogSec/4) before the STOP while the loop is healthy (the lower
    # bound allows a UML stall of another quarter), and no earlier than the STOP itself
    # (a ping still queued then may be processed after it). Late by up to
    # `WATCHDOG_LATE_S`.
    assert watchdog / 2 <= t_timeout - t_stop <= watchdog + WATCHDOG_LATE_S, (t_stop, t_timeout)
    # What the watchdog and Restart= contribute: from the STOP to the new process.
    assert t_exec - t_stop <= watchdog + restart + RESTART_SLACK_S, (t_stop, t_exec)
    # From there to active again is an ordinary start-up (READY=1 of the new process), bounded
    # by the unit's TimeoutStartSec=, not by the watchdog: in UML it takes 5-40 s, depending on
    # the host's load (imports under ptrace, Numba loading its cached kernels); on a gateway
    # about a second.
    assert t_exec < t_active <= t_exec + seconds(unit_setting("TimeoutStartSec")), (
        t_exec,
        t_active,
    )
    restart_line = first(run.journal, "Scheduled restart job, restart counter is at 1", t_stop)
    print(
        f"\nwatchdog: STOP -> 'Watchdog timeout' {t_timeout - t_stop:.2f} s, -> restart job "
        f"{restart_line - t_stop:.2f} s, -> new process {t_exec - t_stop:.2f} s, -> active "
        f"again {t_active - t_stop:.2f} s (new start-up {t_active - t_exec:.2f} s); bound "
        f"WatchdogSec + RestartSec + {RESTART_SLACK_S:g} s = "
        f"{watchdog + restart + RESTART_SLACK_S:.1f} s to the new process"
    )
    # Killed by the watchdog's SIGABRT (with the Python tracebacks), not by anything else.
    t_exit = first(run.journal, f"{UNIT_NAME}: Main process exited", t_stop)
    exit_line = next(m for t, _, m in run.journal if t == t_exit and "Main process exited" in m)
    assert "code=killed, status=6/ABRT" in exit_line, exit_line
    assert first(run.journal, f"{UNIT_NAME}: Failed with result 'watchdog'", t_stop) < t_exec
    assert first(run.journal, "Fatal Python error: Aborted", t_stop) < t_exec
    print(f"journal: {exit_line!r}")


def test_stop_is_quick_and_finishes_the_mcap(run: Run) -> None:
    t0 = run.marks["stop"]
    begin = first(run.journal, f"Stopping {UNIT_NAME}", t0)
    end = first(run.journal, f"Stopped {UNIT_NAME}", t0)
    wall = run.marks["stopped"] - t0
    # systemd's view (from the SIGTERM to the unit's end) and the caller's (systemctl stop,
    # including the client's own start-up in UML): both within the limit.
    assert end - begin <= STOP_LIMIT_S, (begin, end)
    assert wall <= STOP_LIMIT_S, wall
    # A clean end: the service's last line (cli.py logs it on its way to exit status 0), and
    # systemd's success, between the two; not a SIGKILL after TimeoutStopSec=.
    pid = snaps(run.dir / "wd_after.txt")[-1]["MainPID"]
    last = [
        (t, msg)
        for t, ident, msg in run.journal
        if begin <= t <= end and ident == f"estimator-svc[{pid}]" and "stopped:" in msg
    ]
    assert last, f"no 'stopped:' line from estimator-svc[{pid}] while stopping"
    assert count(run.journal, f"{UNIT_NAME}: Deactivated successfully", t0) == 1
    assert count(run.journal, "SIGKILL", t0) == 0

    names = (run.dir / "mcap" / "newest_first.txt").read_text().split()
    assert len(names) == 2, names  # one per process: before and after the watchdog restart
    summaries: dict[str, Summary | Exception | None] = {}
    for name in names:
        with (run.dir / "mcap" / name).open("rb") as f:
            try:
                summaries[name] = make_reader(f).get_summary()
            except Exception as exc:  # noqa: BLE001 - the killed process's file may be cut
                summaries[name] = exc
    summary = summaries[names[0]]
    assert summary is not None and not isinstance(summary, Exception), (
        f"newest MCAP {names[0]} is not finished (no summary): {summary!r}"
    )
    assert summary.chunk_indexes, "MCAP without chunk indexes"
    topics = {ch.id: ch.topic for ch in summary.channels.values()}
    assert summary.statistics is not None
    per_topic = {topics[c]: n for c, n in summary.statistics.channel_message_counts.items()}
    assert per_topic.get("/estimate", 0) > 0, per_topic
    killed = summaries[names[1]]
    finished = killed is not None and not isinstance(killed, Exception)
    # The output worker ignores the watchdog's SIGABRT and finishes its file once the killed
    # service's end of the pipe closes: even that run's log is whole.
    assert finished, f"the watchdog-killed run's MCAP {names[1]} is not finished: {killed!r}"
    print(
        f"\nstop: systemd 'Stopping' -> 'Stopped' {end - begin:.3f} s, systemctl stop "
        f"{wall:.2f} s; last line {last[0][1]!r}\nnewest MCAP {names[0]}: {per_topic}\n"
        f"MCAP of the process the watchdog killed ({names[1]}): "
        f"{'finished' if finished else 'no summary'}"
    )


def test_config_error_fails_without_restart(run: Run) -> None:
    bad = snaps(run.dir / "bad.txt")[-1]
    later = snaps(run.dir / "bad_later.txt")[-1]
    before = snaps(run.dir / "bad_before.txt")[-1]
    assert unit_setting("RestartPreventExitStatus") == "2"
    assert (run.dir / "bad_start_rc.txt").read_text().strip() != "0"
    for s in (bad, later):
        assert (s["ActiveState"], s["SubState"], s["Result"]) == ("failed", "failed", "exit-code")
        assert (s["ExecMainCode"], s["ExecMainStatus"]) == ("1", "2"), s  # exited, status 2
        assert s["NRestarts"] == before["NRestarts"], (before, s)
    assert later["ExecMainPID"] == bad["ExecMainPID"], (bad, later)  # no new process
    t0 = run.marks["bad_start"]
    errors = [
        msg for t, ident, msg in run.journal if t >= t0 and "estimator-svc: config error:" in msg
    ]
    assert len(errors) == 1, errors
    assert BAD_KEY in errors[0] and "unknown key" in errors[0], errors
    assert count(run.journal, f"Starting {UNIT_NAME}", t0) == 1
    assert count(run.journal, "Scheduled restart job", t0) == 0
    assert count(run.journal, "Failed with result 'exit-code'", t0) == 1
    # Filtered on priority (the service prefixes its lines with <3> .. <7> under the journal):
    # the error is there, the service's info lines ("running on ...") are not.
    err_only = (run.dir / "journal_err.txt").read_text()
    assert "estimator-svc: config error:" in err_only and BAD_KEY in err_only, err_only
    assert "running on" not in err_only, err_only
    print(f"\nconfig error: journal: {errors[0]!r}; {bad['ActiveState']} {bad['Result']}")


def test_timings(run: Run) -> None:
    """Boot and total time (printed with -s); the run must stay well inside its timeout."""
    res = run.result
    print(
        f"\nboot to test unit {res.boot_s:.2f} s, guest script "
        f"{run.marks.get('end', float('nan')) - run.marks.get('script', float('nan')):.2f} s, "
        f"install {run.marks['installed'] - run.marks['script']:.2f} s, whole call "
        f"{run.wall_s:.2f} s"
    )
    assert run.wall_s < TIMEOUT_S - 20, res.describe()
