"""Runs the HIL suite (``tests/hil/inside``) on a real SocketCAN vcan link.

Where the host kernel has ``vcan0`` the suite runs directly; otherwise (these
machines) it boots user-mode-linux with ``vcan0`` and runs it there, with the
host root read-only. It never skips: without either, it fails with the reason.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

from sim_ecu.ecu import cached_truth
from sim_ecu.scenarios import get_scenario

from .uml import GUEST_RESULTS_DIR, UML_CYCLE_MS, UML_PERIOD_MS, run_in_uml, uml_available

REPO = Path(__file__).resolve().parents[2]
INSIDE = "tests/hil/inside"
EXPECTED_TESTS = 5


def _host_has_vcan() -> bool:
    if not Path("/sys/class/net/vcan0").exists():
        return False
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError):
        return False
    return True


def _warm_cache(cache: Path) -> None:
    """Integrate the scenario's plant on the host, where the guest's ECU reads it back."""
    old = os.environ.get("FRICTION_CACHE_DIR")
    os.environ["FRICTION_CACHE_DIR"] = str(cache)
    try:
        cached_truth(get_scenario("paper"))
    finally:
        if old is None:
            del os.environ["FRICTION_CACHE_DIR"]
        else:
            os.environ["FRICTION_CACHE_DIR"] = old


def _warm_numba(cache: Path) -> None:
    """Compile the estimator's kernels on the host into ``cache``, where the guest's service
    loads them: the guest sees the checkout read-only, so without it every service started
    in the guest would compile them again (tens of seconds under user-mode-linux). The same
    step install.sh takes for the unit's cache directory."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    argv = [sys.executable, "-m", "estimator_svc", "check-config", "-q"]
    subprocess.run(
        [*argv, "--config", str(REPO / "config" / "vcan.toml")], env=env, check=True, timeout=600
    )


def test_hil_suite_on_vcan(tmp_path: Path) -> None:
    results = tmp_path / "hil"
    results.mkdir()
    _warm_cache(results / "cache")
    pytest_argv = [
        sys.executable,
        "-m",
        "pytest",
        INSIDE,
        "-p",
        "no:cacheprovider",
        "-q",
        "-o",
        "addopts=-ra",
    ]
    if _host_has_vcan():
        env = dict(
            os.environ,
            HIL_INSIDE="1",
            HIL_RESULTS=str(results),
            FRICTION_CACHE_DIR=str(results / "cache"),
        )
        argv = [*pytest_argv, "--junitxml", str(results / "junit.xml")]
        proc = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
        output, code = proc.stdout + proc.stderr, proc.returncode
    else:
        reason = uml_available()
        assert reason is None, f"no vcan on this host and no user-mode-linux: {reason}"
        _warm_numba(results / "numba")
        argv = [*pytest_argv, "--junitxml", f"{GUEST_RESULTS_DIR}/junit.xml"]
        res = run_in_uml(
            argv,
            results_dir=results,
            cwd=REPO,
            env={
                "HIL_INSIDE": "1",
                "HIL_PERIOD_MS": os.environ.get("HIL_PERIOD_MS", str(UML_PERIOD_MS)),
                "HIL_CYCLE_MS": os.environ.get("HIL_CYCLE_MS", str(UML_CYCLE_MS)),
                "FRICTION_CACHE_DIR": f"{GUEST_RESULTS_DIR}/cache",
                "NUMBA_CACHE_DIR": f"{GUEST_RESULTS_DIR}/numba",
                "PYTHONPATH": str(REPO),
            },
            timeout_s=900,
        )
        output, code = res.stdout + res.stderr, res.returncode
        assert code is not None, f"the guest never reported back:\n{res.console[-3000:]}"
    junit = results / "junit.xml"
    assert junit.exists(), output[-5000:]
    suite = ET.parse(junit).getroot()
    suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
    assert suite is not None
    counts = {k: int(suite.get(k, "0")) for k in ("tests", "failures", "errors", "skipped")}
    assert code == 0 and counts == {
        "tests": EXPECTED_TESTS,
        "failures": 0,
        "errors": 0,
        "skipped": 0,
    }, output[-8000:]
