"""Smoke tests of the user-mode-linux SocketCAN harness (:mod:`tests.hil.uml`).

These tests deliberately do **not** skip when UML is missing: CI installs ``user-mode-linux``,
``can-utils`` and ``kmod``, so a missing piece is a broken environment and must fail loudly with
the reason reported by :func:`tests.hil.uml.uml_available`.
"""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest

from tests.hil.uml import GUEST_RESULTS_DIR, run_in_uml, uml_available

CAN_ROUNDTRIP = textwrap.dedent(
    """
    import can

    tx = can.Bus(interface="socketcan", channel="vcan0", receive_own_messages=False)
    rx = can.Bus(interface="socketcan", channel="vcan0", receive_own_messages=False)
    try:
        tx.send(can.Message(arbitration_id=0x123, data=b"\\xde\\xad\\xbe\\xef",
                            is_extended_id=False))
        msg = rx.recv(timeout=5.0)
        assert msg is not None, "no frame received"
        assert msg.arbitration_id == 0x123 and bytes(msg.data) == b"\\xde\\xad\\xbe\\xef", msg
        tx.send(can.Message(arbitration_id=0x80, is_error_frame=True, dlc=8, data=bytes(8),
                            is_extended_id=False))
        err = rx.recv(timeout=5.0)
        assert err is not None and err.is_error_frame, err
        assert tx.recv(timeout=0.1) is None, "own frame echoed despite receive_own_messages"
    finally:
        tx.shutdown()
        rx.shutdown()
    print("roundtrip ok")
    """
)


@pytest.fixture(scope="module", autouse=True)
def _require_uml() -> None:
    reason = uml_available()
    if reason is not None:
        pytest.fail(f"user-mode-linux SocketCAN harness unavailable: {reason}", pytrace=False)


def test_vcan_links_are_up_and_results_dir_is_shared(tmp_path: Path) -> None:
    script = 'ip -o link show vcan0; ip -o link show vcan1; echo hello > "$HIL_RESULTS/out.txt"'
    result = run_in_uml(["sh", "-c", script], results_dir=tmp_path, vcan=2, timeout_s=60)

    assert result.returncode == 0, result.describe()
    for dev in ("vcan0", "vcan1"):
        line = next(ln for ln in result.stdout.splitlines() if f" {dev}: " in ln)
        assert "UP" in line and "link/can" in line, result.describe()
    assert (tmp_path / "out.txt").read_text() == "hello\n"
    assert GUEST_RESULTS_DIR in (tmp_path / "_uml" / "command.sh").read_text()


def test_python_can_socketcan_roundtrip(tmp_path: Path) -> None:
    # The results dir is also mounted at its host path, so the script can be run from there.
    script = tmp_path / "roundtrip.py"
    script.write_text(CAN_ROUNDTRIP)
    result = run_in_uml([sys.executable, str(script)], results_dir=tmp_path, timeout_s=60)

    assert result.returncode == 0, result.describe()
    assert "roundtrip ok" in result.stdout
