"""The HIL harnesses from a checkout at an awkward place: below ``/tmp``, with a space in its path.

Both guests cover ``/tmp`` with a tmpfs, the kernel command line cannot carry a path with
spaces, and the systemd guest runs services as users that may not enter a private directory;
the harnesses show the checkout and its interpreter's directories to the guest at their host
paths all the same (:mod:`tests.hil.uml`, "Where the checkout lies").  To prove it, the
fixture copies the checkout's code to ``/tmp/hil-any-XXXX/checkout with space`` (the
``hil-any-XXXX`` folder is private, mode 0700) and gives the copy a venv of its own, ``.venv``:
the base interpreter of the venv running these tests, its packages through a ``.pth`` file, and
the copy itself in place of this checkout's editable install.  Then, with the copy's venv
Python and the copy's harness code (``python -m tests.hil.uml`` and ``python -m
tests.hil.systemd_uml``, run in the copy):

* in the plain guest, as root, the copy's venv imports the copy's ``estimator_svc`` and
  harness, reads the copy's ``tests/hil/systemd_init.sh``, sends a frame on ``vcan0`` with
  python-can and receives it, and cannot write to the copy (read-only, like the host root);
* under systemd, as user ``nobody`` in a unit started with ``systemd-run``, the same.

Like the other UML tests this does not skip when UML is missing: it fails with the reason.
"""

from __future__ import annotations

import hashlib
import os
import pwd
import re
import shutil
import subprocess
import sys
import tempfile
import textwrap
import venv
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.hil.systemd_uml import systemd_available
from tests.hil.uml import CHECKOUT, HARNESS_SUBDIR

#: What the copy needs of the checkout: the package the probe imports, and the harness.
COPIED = ("estimator_svc", "tests")
COPY_NAME = "checkout with space"
PROBE = "any_checkout_probe.py"
TIMEOUT_S = 120.0

PROBE_PY = textwrap.dedent(
    """\
    import errno
    import hashlib
    import os
    import sys
    from pathlib import Path

    import can

    import estimator_svc
    import tests.hil.uml

    checkout = Path(__file__).resolve().parent
    for name, path in [
        ("interpreter", sys.prefix),
        ("estimator_svc", estimator_svc.__file__),
        ("harness", tests.hil.uml.__file__),
    ]:
        assert Path(path).is_relative_to(checkout), f"{name} from {path}, not from {checkout}"
    init = (checkout / "tests" / "hil" / "systemd_init.sh").read_bytes()
    try:
        (checkout / "written-by-the-guest").touch()
    except OSError as exc:
        refused = errno.errorcode.get(exc.errno, str(exc.errno))
    else:
        refused = "nothing"
    tx = can.Bus(interface="socketcan", channel="vcan0")
    rx = can.Bus(interface="socketcan", channel="vcan0")
    try:
        tx.send(can.Message(arbitration_id=0x2A5, data=b"copy", is_extended_id=False))
        msg = rx.recv(timeout=10.0)
    finally:
        tx.shutdown()
        rx.shutdown()
    assert msg is not None and bytes(msg.data) == b"copy", msg
    print(f"probe user={os.getuid()} write={refused} init={hashlib.sha256(init).hexdigest()}")
    """
)

SYSTEMD_SCRIPT = textwrap.dedent(
    """\
    # The test unit's working directory is the copy (the CLI's default, the caller's).
    systemd-run --wait --pipe --quiet -p User=nobody -p WorkingDirectory="$PWD" \\
        "$PWD/.venv/bin/python" "$PWD/any_checkout_probe.py"
    """
)


def _site_dirs() -> list[str]:
    """The package directories of the running interpreter (its venv's, or the system's)."""
    return [p for p in sys.path if Path(p).name in ("site-packages", "dist-packages")]


@pytest.fixture(scope="module")
def copy() -> Iterator[Path]:
    """The copy with its ``.venv`` and the probe; removed afterwards."""
    base = Path(tempfile.mkdtemp(prefix="hil-any-", dir="/tmp"))
    root = base / COPY_NAME
    try:
        root.mkdir()
        ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis")
        for name in COPIED:
            shutil.copytree(CHECKOUT / name, root / name, ignore=ignore)
        (root / PROBE).write_text(PROBE_PY)
        # Without pip: the packages are this venv's, the copy stands for the editable install
        # (first, so that its estimator_svc and tests win).
        venv.EnvBuilder(symlinks=True, with_pip=False).create(root / ".venv")
        (site,) = (root / ".venv" / "lib").glob("python*/site-packages")
        (site / "hil_any_checkout.pth").write_text(
            "".join(f"{p}\n" for p in [str(root), *_site_dirs()])
        )
        yield root
    finally:
        shutil.rmtree(base, ignore_errors=True)


def _run_copy(copy: Path, argv: list[str]) -> subprocess.CompletedProcess[str]:
    """``argv`` run with the copy's venv Python, in the copy, without this checkout's path."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    return subprocess.run(
        [str(copy / ".venv" / "bin" / "python"), *argv],
        cwd=copy,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S + 30,
    )


def _probe_line(output: str) -> dict[str, str]:
    lines = [ln for ln in output.splitlines() if ln.startswith("probe ")]
    assert len(lines) == 1, output
    return dict(item.split("=", 1) for item in lines[0].split()[1:])


def _init_digest(copy: Path) -> str:
    return hashlib.sha256((copy / "tests" / "hil" / "systemd_init.sh").read_bytes()).hexdigest()


def test_plain_guest_runs_the_copy(copy: Path, tmp_path: Path) -> None:
    results = tmp_path / "uml"
    argv = ["-m", "tests.hil.uml", "--results", str(results), "--timeout", str(TIMEOUT_S)]
    python = str(copy / ".venv" / "bin" / "python")
    proc = _run_copy(copy, [*argv, "--", python, str(copy / PROBE)])
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output
    # The copy was out of the guest's sight and has been mounted back.
    keep = (results / HARNESS_SUBDIR / "keep.list").read_text().splitlines()
    assert str(copy) in keep, keep
    probe = _probe_line(proc.stdout)
    assert probe == {"user": "0", "write": "EROFS", "init": _init_digest(copy)}, output


def test_systemd_guest_runs_the_copy_as_another_user(copy: Path, tmp_path: Path) -> None:
    reason = systemd_available()
    if reason is not None:
        pytest.fail(f"systemd-in-UML harness unavailable: {reason}", pytrace=False)
    script = tmp_path / "test.sh"
    script.write_text(SYSTEMD_SCRIPT)
    results = tmp_path / "systemd"
    argv = ["-m", "tests.hil.systemd_uml", str(script), "--results", str(results)]
    proc = _run_copy(copy, [*argv, "--timeout", str(TIMEOUT_S), "--journal"])
    output = proc.stdout + proc.stderr
    assert proc.returncode == 0, output
    root = re.search(r"^hil-systemd: exit=0 .* root=(\S+)", proc.stderr, flags=re.M)
    assert root and root[1].split(",")[0] == "ro", output
    probe = _probe_line(proc.stdout)
    nobody = str(pwd.getpwnam("nobody").pw_uid)
    assert probe["user"] == nobody and probe["init"] == _init_digest(copy), output
    assert probe["write"] in ("EROFS", "EACCES"), output
