"""Bus faults on a real vcan link: the link set down and up, the interface deleted and
re-created, error and bus-off frames. The service keeps its loop, flags its inputs invalid,
re-opens the bus within 1 s of the link returning and rate-limits its warnings."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import can

from .conftest import CHANNEL, DBC, Processes
from .test_vcan import _start_service


def _estimate_message():  # type: ignore[no-untyped-def]
    import cantools

    return cantools.database.load_file(str(DBC), strict=True).get_message_by_name(
        "FrictionEstimate"
    )


def _ip(*args: str) -> None:
    subprocess.run([_tool("ip"), "link", *args], check=True)


def _tool(name: str) -> str:
    """A system tool, also where the guest's PATH may not look (insmod and tc live in sbin)."""
    found = shutil.which(name) or shutil.which(name, path="/usr/sbin:/sbin")
    assert found is not None, f"{name} not found"
    return found


def _plug_queue(seconds: float) -> None:
    """Block vcan0's transmit queue for ``seconds`` (sch_plug), then release it."""
    release = os.uname().release
    module = Path(f"/usr/lib/uml/modules/{release}/kernel/net/sched/sch_plug.ko")
    if module.exists() and not Path("/sys/module/sch_plug").exists():
        subprocess.run([_tool("insmod"), str(module)], check=True)
    tc = [_tool("tc"), "qdisc"]
    subprocess.run([*tc, "add", "dev", CHANNEL, "root", "plug", "limit", "4096"], check=True)
    subprocess.run([*tc, "change", "dev", CHANNEL, "root", "plug", "block"], check=True)
    time.sleep(seconds)
    subprocess.run([*tc, "del", "dev", CHANNEL, "root"], check=True)


class Watcher:
    """The service's estimate frames as another node sees them (re-opened after a delete)."""

    def __init__(self) -> None:
        self.msg = _estimate_message()
        self.frame_id = int(self.msg.frame_id)
        self.bus: can.BusABC | None = None

    def _open(self) -> can.BusABC | None:
        with contextlib.suppress(OSError, can.CanError):
            return can.Bus(
                interface="socketcan",
                channel=CHANNEL,
                can_filters=[{"can_id": self.frame_id, "can_mask": 0x7FF}],
                ignore_config=True,
            )
        return None

    def next_estimate(self, timeout: float) -> can.Message | None:
        """The next estimate frame within ``timeout`` seconds, or None."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.bus is None:
                self.bus = self._open()
                if self.bus is None:
                    time.sleep(0.02)
                    continue
            try:
                msg = self.bus.recv(0.05)
            except (OSError, can.CanError):
                self.bus.shutdown()
                self.bus = None
                continue
            if msg is not None and not msg.is_error_frame:
                return msg
        return None

    def valid_within(self, timeout: float) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            msg = self.next_estimate(t_end - time.monotonic())
            if msg is not None:
                fields = self.msg.decode(msg.data, decode_choices=False)
                if fields["FrictionValid"] == 1:
                    return True
        return False

    def close(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()


ECU_START_S = 60.0
"""Waits for a valid estimate after sim-ecu (re)starts: its start-up (imports, the plant's cached
truth) under ptrace, like the service's, which takes 14-22 s in UML on a loaded 2-core host
(tests/hil/test_systemd_service.py prints it); then ~0.6 s of settling on snow."""
SETTLE_S = 40.0
"""Waits for a valid estimate again after a fault, with the ECU running: the observer restarts
after an outage longer than max_catch_up and settles; the rest is the guest's slowness."""


def test_link_down_up_delete_recreate_and_error_frames(procs: Processes, workdir: Path) -> None:
    svc = _start_service(procs, workdir)
    ecu = procs.ecu("--scenario", "paper", "--duration", "600")
    watch = Watcher()
    try:
        assert watch.valid_within(ECU_START_S), svc.text()
        # 1. Down for 2 s, then up: estimates resume within 1 s, valid again after
        #    the observer restarted (the outage is longer than max_catch_up).
        _ip("set", "down", CHANNEL)
        time.sleep(2.0)
        _ip("set", "up", CHANNEL)
        t_up = time.monotonic()
        assert watch.next_estimate(1.0) is not None, svc.text()
        resumed_s = time.monotonic() - t_up
        assert watch.valid_within(SETTLE_S), svc.text()
        # 2. The interface deleted for 2 s and re-created: the service re-opens it with
        #    backoff; the ECU (another node) is restarted on the new link.
        _ip("delete", CHANNEL)
        time.sleep(2.0)
        _ip("add", "dev", CHANNEL, "type", "vcan")
        _ip("set", "up", CHANNEL)
        t_up = time.monotonic()
        assert watch.next_estimate(1.0) is not None, svc.text()
        reopened_s = time.monotonic() - t_up
        ecu.popen.kill()
        ecu.popen.wait(5)
        ecu = procs.ecu("--scenario", "paper", "--duration", "600")
        assert watch.valid_within(ECU_START_S), svc.text()
        # 3. Error frames and a bus-off frame from another node: counted, the loop goes on.
        with can.Bus(interface="socketcan", channel=CHANNEL, ignore_config=True) as node:
            for _ in range(20):
                node.send(can.Message(arbitration_id=0x004, is_error_frame=True, dlc=8))
            node.send(can.Message(arbitration_id=0x040, is_error_frame=True, dlc=8))
        assert watch.valid_within(SETTLE_S), svc.text()
        # 4. The transmit queue full: a plug qdisc holds vcan0's frames, so sends end in
        #    ENOBUFS once its 4 KiB are queued (what a CAN controller with a full queue
        #    answers). Counted as dropped frames; the bus is not taken as lost.
        _plug_queue(1.5)
        assert watch.valid_within(SETTLE_S), svc.text()
        assert svc.popen.poll() is None, svc.text()
    finally:
        watch.close()
    procs.stop(svc)
    assert svc.popen.returncode == 0, svc.text()
    stats = json.loads((workdir / "service-stats.json").read_text())
    text = svc.text()
    assert stats["bus"]["lost"] >= 2 and stats["bus"]["reopened"] >= 2, stats["bus"]
    assert stats["rx"]["error_frames"] >= 21 and stats["rx"]["bus_off"] >= 1, stats["rx"]
    assert stats["rx"]["timeouts"] >= 2  # the inputs were flagged invalid during each outage
    assert stats["tx"]["dropped_enobufs"] >= 1, stats["tx"]
    # Rate-limited: 4 s of outage give a few warnings, not one per period (10 ms here).
    warnings = re.findall(r"^WARNING .*(?:failed|not back yet).*$", text, re.M)
    assert 1 <= len(warnings) <= 12, warnings
    (workdir / "bus-faults.json").write_text(
        json.dumps({"resumed_after_up_s": resumed_s, "reopened_after_recreate_s": reopened_s})
    )
    # Back within 1 s of the link returning (the longest backoff is 0.5 s).
    assert resumed_s < 1.0 and reopened_s < 1.0, (resumed_s, reopened_s)
