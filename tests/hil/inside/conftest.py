"""Fixtures of the HIL suite: processes on a real SocketCAN vcan link, and candump's view.

This suite runs where ``vcan0`` exists: inside user-mode-linux (see
``tests/hil/uml.py``) or on a host whose kernel has vcan. The host-side test
``tests/hil/test_hil_vcan.py`` starts it; plain ``pytest`` does not collect it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import cantools
import pytest

REPO = Path(__file__).resolve().parents[3]
DBC = REPO / "dbc" / "friction_estimator.dbc"
CHANNEL = os.environ.get("HIL_CHANNEL", "vcan0")
PERIOD_MS = float(os.environ.get("HIL_PERIOD_MS", "1"))
"""Loop period of the suite. 1 ms (the DBC's) on a real kernel; the UML runner sets 10 ms.
Every guest system call there is a ptrace round trip through the host, and its cost follows
the host's load (``python bench/uml_syscalls.py``: 40-80 us a call on an idle 2-core host, up to
265 us on a loaded one). Not slower than 10 ms: the service refuses a loop slower than
100 Hz, the lowest rate at which its band is checked."""
CYCLE_MS = float(os.environ.get("HIL_CYCLE_MS", str(PERIOD_MS)))
"""sim-ecu's cycle time for every input frame: the loop's period, or slower (the service holds
each input between its frames). The UML runner sets 20 ms, which halves the guest's receive and
send calls: ``python bench/soak.py --minutes 1 --period-ms 10 --unrelated 0`` missed 32 of 6402
periods with ``--cycle-ms 10`` and 3 of 6384 with ``--cycle-ms 20`` on an unloaded host; on a
loaded host the systemd test's 10 ms loop with 10 ms inputs lagged until its
watchdog fired (tests/hil/test_systemd_service.py)."""
TIMEOUT_MS = 10.0 * CYCLE_MS


def pytest_configure(config: pytest.Config) -> None:
    if not Path(f"/sys/class/net/{CHANNEL}").exists():
        raise pytest.UsageError(f"the HIL suite needs the CAN link {CHANNEL}; it is not there")


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    """A folder for this test's logs: under HIL_RESULTS when set (kept for the host)."""
    base = os.environ.get("HIL_RESULTS")
    if not base:
        return tmp_path
    d = Path(base) / os.environ.get("PYTEST_CURRENT_TEST", "test").split(" ")[0].replace(
        "/", "_"
    ).replace("::", "-")
    d.mkdir(parents=True, exist_ok=True)
    return d


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    log: Path

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


class Processes:
    """Starts the programs under test as separate processes and cleans them up."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.procs: list[Proc] = []

    def start(self, name: str, argv: list[str]) -> Proc:
        log = self.workdir / f"{name}.log"
        f = log.open("wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        p = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=REPO)
        f.close()
        proc = Proc(name, p, log)
        self.procs.append(proc)
        return proc

    def service(self, config: Path, *extra: str) -> Proc:
        return self.start(
            "service",
            [
                sys.executable,
                "-m",
                "estimator_svc",
                "run",
                "--config",
                str(config),
                "--stats-out",
                str(self.workdir / "service-stats.json"),
                *extra,
            ],
        )

    def ecu(self, *args: str) -> Proc:
        """sim-ecu with every plant frame at the suite's input cycle."""
        return self.start(
            "ecu",
            [
                sys.executable,
                "-m",
                "sim_ecu.cli",
                "run",
                "--interface",
                "socketcan",
                "--channel",
                CHANNEL,
                "--all-cycles-ms",
                str(CYCLE_MS),
                *args,
            ],
        )

    def candump(self) -> Proc:
        # -L: log format (timestamp, interface, ID#data) that python-can reads back.
        return self.start("candump", ["candump", "-L", f"{CHANNEL},0:0,#FFFFFFFF"])

    def stop(self, proc: Proc, timeout: float = 5.0) -> float:
        """SIGTERM a process; return how long it took to exit [s]."""
        t0 = time.monotonic()
        proc.popen.send_signal(signal.SIGTERM)
        proc.popen.wait(timeout)
        return time.monotonic() - t0

    def cleanup(self) -> None:
        for p in self.procs:
            if p.popen.poll() is None:
                p.popen.kill()
                p.popen.wait(5)


@pytest.fixture
def procs(workdir: Path) -> Iterator[Processes]:
    ps = Processes(workdir)
    yield ps
    ps.cleanup()


def service_config(workdir: Path, **bus: object) -> Path:
    """A service configuration on the HIL channel at the suite's period."""
    lines = ["[bus]", 'interface = "socketcan"', f'channel = "{CHANNEL}"']
    for key, value in bus.items():
        lines.append(f"{key} = {'true' if value is True else 'false' if value is False else value}")
    lines += ["[loop]", f"period_ms = {PERIOD_MS}"]
    for name in ("vehicle_speed", "wheel_speed", "brake"):
        lines += [f"[inputs.{name}]", f"timeout_ms = {TIMEOUT_MS}"]
    # Every HIL run logs to MCAP (in the test's folder), as the service does in the field.
    lines += ["[log]", "enabled = true", f'directory = "{workdir / "mcap"}"']
    path = workdir / "service.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@dataclass
class Dump:
    """candump's log, decoded with the DBC."""

    frames: list[can.Message]
    db: cantools.database.can.Database

    def of(self, name: str) -> list[tuple[can.Message, dict[str, float]]]:
        msg = self.db.get_message_by_name(name)
        out = []
        for m in self.frames:
            if (
                m.arbitration_id == msg.frame_id
                and not m.is_error_frame
                and len(m.data) == msg.length
            ):
                d = msg.decode(m.data, decode_choices=False)
                out.append((m, {k: float(v) for k, v in d.items()}))
        return out


def read_dump(path: Path) -> Dump:
    frames = list(can.CanutilsLogReader(str(path)))
    db = cantools.database.load_file(str(DBC), strict=True)
    return Dump(frames, db)


def wait_for(pred, timeout: float, what: str) -> None:  # type: ignore[no-untyped-def]
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
