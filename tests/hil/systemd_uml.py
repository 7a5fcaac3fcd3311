"""Boot real systemd inside a user-mode-linux guest and run a test script as one of its units.

:mod:`tests.hil.uml` boots a UML kernel whose root file system is the host's ``/`` (hostfs,
read-only) with a shell script as PID 1.  This module boots the same way -- it calls
``run_in_uml`` with ``init_script=systemd_init.sh``, so kernel command line, xstate shim,
process-group handling, timeout and the checkout's place in the guest are shared -- but its
PID 1 prepares the guest for systemd and then replaces itself by ``/lib/systemd/systemd``.  A
test can then ``systemctl start`` a service and look at it with ``systemctl show``/``status``
and ``journalctl`` as on a target.

How a boot goes
---------------
1. Host: :func:`run_systemd_in_uml` writes the ``_systemd`` folder of the results directory:
   ``units/`` (the caller's unit files and drop-ins, the harness's ``hil.target`` and
   ``hil-test.service``, a ``/dev/null`` symlink per masked unit), ``test.sh``, ``files/``
   (files for the guest's ``/etc``, e.g. ``/etc/passwd`` with a service user),
   ``expose_tops.list``, ``expose_dirs.list`` and ``systemd.sh`` (a fresh machine id, systemd
   options).  The guest command given to ``run_in_uml`` is ``/bin/sh test.sh``; ``run_in_uml``
   copies ``systemd_init.sh`` into the ``_uml`` folder, and the kernel and the test unit run
   that copy.
2. Guest PID 1 (``systemd_init.sh``) mounts ``/proc``, ``/sys``, ``/dev``; powers off unless
   ``/`` is mounted ``ro``; mounts tmpfs on ``/dev/shm`` (Zenoh), ``/run``, ``/tmp``,
   ``/var/tmp``, ``/var/lib``, ``/var/log`` and ``/var/cache``; mounts the results directory
   read-write (hostfs) at ``/run/hil/results``; mounts the checkout and the interpreter's
   directories back at their host paths where those tmpfs cover them (read-only hostfs
   mounts, e.g. of a checkout below ``/tmp``); mounts the results directory at its host path
   too; loads the ``overlay`` and CAN modules; puts an overlay on ``/etc`` (and
   ``writable_dirs``) whose upper layer is on the ``/run`` tmpfs and starts with ``files/``
   and an empty ``fstab`` -- the guest's ``/etc`` is writable, the host's is never written;
   mounts a tmpfs on ``/etc/systemd/system`` (hides the host's enabled units) and copies
   ``units/`` there; makes ``expose_dirs`` reachable; brings up ``lo`` and ``vcan0``...; then
   runs ``exec /lib/systemd/systemd --unit=hil.target --machine-id=ID`` with
   ``SYSTEMD_GENERATOR_PATH`` set to an empty directory (no generator runs: nothing is derived
   from the host's fstab, crypttab or init scripts) and ``container=`` set empty (else a
   ``/.dockerenv`` on the host root makes systemd believe it runs in docker; it detects
   ``uml`` instead).
3. systemd: ``hil.target`` wants ``basic.target``, ``hil-test.service`` and ``boot_units``.
   Units that would change the host were its root writable, or that manage disks, are always
   masked (:data:`SAFETY_MASKED_UNITS`); units that only cost boot time or fail for lack of
   kernel features are masked by default (:data:`DEFAULT_MASKED_UNITS`).  journald runs
   (volatile journal in ``/run/log/journal``).
4. ``hil-test.service`` (``Type=exec``, after ``basic.target``) prints the start marker on the
   console and runs the test script with :func:`tests.hil.uml.default_guest_env`
   (``HIL_RESULTS`` ...); stdout/stderr go to the results folder.  ``ExecStopPost=`` records
   the exit status, the mount options of ``/`` and ``journalctl -b -o short-monotonic``, then
   ``systemctl poweroff --force --force`` ends the VM.  ``RuntimeMaxSec=`` (timeout - 15 s)
   stops a hanging script early enough for that; ``JobTimeoutSec=`` on ``hil.target`` powers
   off a boot that never gets to the test unit.
5. Host: the files come back as a :class:`SystemdUmlResult`.

Safety
------
The host root stays read-only: the kernel gets ``ro``, nothing remounts ``/``, PID 1 refuses
to exec systemd otherwise, remount-fs is masked and the guest's fstab is empty.  systemd
starts only after the tmpfs and overlay mounts exist.  :attr:`SystemdUmlResult.root_opts`
reports the options of ``/`` at the end of the boot so tests can assert ``ro``.  Never boot
systemd with a writable host root: its tmpfiles clean-up would empty the host's ``/tmp``.

The guest
---------
* Users: ``useradd`` works in the test script; ``files=with_system_user(NAME)`` has the user
  before systemd starts (for ``boot_units``); ``DynamicUser=yes`` works too.
* The checkout may lie anywhere, its path may contain spaces: a checkout (with its ``.venv``)
  or a pyenv Python below ``/root`` (0700) is shown, by the default ``expose_dirs``, in an
  otherwise empty ``/root`` that every user may search; one below ``/tmp`` is mounted back on
  top of the guest's ``/tmp``.  A unit with ``ProtectHome=yes`` or ``PrivateTmp=yes`` still
  cannot reach them; a drop-in with ``ProtectHome=tmpfs`` and ``BindReadOnlyPaths=`` of those
  directories can (:func:`unit_path` quotes a path for it).
* No udev: ``.device`` units of network links never appear (do not ``BindsTo=`` them).
* Networking: ``lo`` (IPv4 only unless ``ipv6=True``) and the vcan links.
* Sandboxing works as on a target (namespaces, seccomp ``SystemCallFilter=``,
  ``IPAddressDeny=``, ``RestrictAddressFamilies=``, ``CPUSchedulingPolicy=fifo``), but
  timing does not: every guest system call is a ptrace round trip.
* ``systemd-detect-virt`` run by a service says ``container-other`` (it reads the empty
  ``container=`` of PID 1); PID 1 itself detects ``uml``.

Command line (prints the test script's output and a summary)::

    python -m tests.hil.systemd_uml [--unit FILE ...] [--timeout S] [--journal] SCRIPT
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import stat
import sys
import tempfile
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path, PurePosixPath

from tests.hil.uml import (
    GUEST_RESULTS_DIR,
    GUEST_TMPFS,
    HARNESS_SUBDIR,
    UML_MODULES_ROOT,
    UmlResult,
    UmlUnavailableError,
    _find_kernel,
    _kernel_version,
    _module_file,
    guest_dirs,
    interpreter_dirs,
    run_in_uml,
    uml_available,
)

__all__ = [
    "DEFAULT_MASKED_UNITS",
    "SAFETY_MASKED_UNITS",
    "SystemdUmlResult",
    "UmlUnavailableError",
    "interpreter_dirs",
    "run_systemd_in_uml",
    "systemd_available",
    "unit_path",
    "with_system_user",
]

HERE = Path(__file__).resolve().parent
SYSTEMD_INIT = HERE / "systemd_init.sh"
SYSTEMD_BINARY = Path("/lib/systemd/systemd")
SYSTEMD_SUBDIR = "_systemd"
GUEST_JOB_DIR = f"{GUEST_RESULTS_DIR}/{HARNESS_SUBDIR}"
GUEST_SYSTEMD_DIR = f"{GUEST_RESULTS_DIR}/{SYSTEMD_SUBDIR}"
#: Mount points ``systemd_init.sh`` covers with an empty tmpfs.
SYSTEMD_TMPFS = (
    *GUEST_TMPFS,
    "/var/tmp",
    "/var/lib",
    "/var/log",
    "/var/cache",
    "/etc/systemd/system",
)

#: Units always masked, for safety: with a writable root they would change the host (remount it
#: read-write, clean /tmp, add users, commit the machine id, run first-boot setup) or they
#: manage disks.  ``systemd-tmpfiles --create FILE`` can still be run by a test script.
SAFETY_MASKED_UNITS: tuple[str, ...] = (
    "systemd-remount-fs.service",
    "systemd-fsck-root.service",
    "systemd-growfs-root.service",
    "systemd-tmpfiles-setup.service",
    "systemd-tmpfiles-setup-dev.service",
    "systemd-tmpfiles-clean.service",
    "systemd-tmpfiles-clean.timer",
    "systemd-sysusers.service",
    "systemd-firstboot.service",
    "systemd-repart.service",
    "systemd-machine-id-commit.service",
    "systemd-binfmt.service",
    "systemd-update-done.service",
    "systemd-hwdb-update.service",
    "systemd-journal-catalog-update.service",
)

#: Units masked by default besides :data:`SAFETY_MASKED_UNITS`: each process start costs time
#: in UML, and several fail anyway for lack of kernel features (autofs, hugepages, debugfs).
DEFAULT_MASKED_UNITS: tuple[str, ...] = (
    "proc-sys-fs-binfmt_misc.automount",
    "proc-sys-fs-binfmt_misc.mount",
    "systemd-modules-load.service",
    "systemd-sysctl.service",
    "systemd-random-seed.service",
    "systemd-update-utmp.service",
    "systemd-journal-flush.service",
    "systemd-pcrphase.service",
    "systemd-pcrphase-sysinit.service",
    "systemd-ask-password-console.path",
    "systemd-ask-password-wall.path",
    "kmod-static-nodes.service",
    "dev-hugepages.mount",
    "dev-mqueue.mount",
    "sys-fs-fuse-connections.mount",
    "sys-kernel-config.mount",
    "sys-kernel-debug.mount",
    "sys-kernel-tracing.mount",
)

_UNIT_NAME = re.compile(
    r"[A-Za-z0-9:_.\\@-]+\.(service|socket|target|timer|path|mount|automount|swap|slice|scope|device)"
)
_UNSAFE = re.compile(r"[\s\"'\\]")
# Characters that would break a line of expose_dirs.list or expose_tops.list.
_UNSAFE_LINE = re.compile(r"[\x00-\x1f]")
# Characters with a meaning inside a double-quoted word of a unit file (unit_path).
_UNSAFE_UNIT = re.compile(r"[\x00-\x1f\"\\%$]")
# Never replaced by a tmpfs for expose_dirs (the guest needs them as they are).
_PROTECTED_TOPS = ("/usr", "/etc", "/bin", "/sbin", "/lib", "/lib64", "/var", "/run", "/dev")
# Not allowed in writable_dirs, nor their ancestors: guest tmpfs/API mounts, and /etc (always an
# overlay).
_NOT_WRITABLE = (
    "/proc",
    "/sys",
    "/dev",
    "/run",
    "/tmp",
    "/var/tmp",
    "/var/lib",
    "/var/log",
    "/var/cache",
    "/etc",
)
_SYSTEMD_ARG = re.compile(r"--[a-z-]+(=[A-Za-z0-9_.:/-]*)?")


@dataclass
class SystemdUmlResult(UmlResult):
    """Outcome of one :func:`run_systemd_in_uml` call (see :class:`tests.hil.uml.UmlResult`).

    ``returncode``, ``stdout`` and ``stderr`` are the test script's; ``boot_s`` is the time
    from launching the kernel until systemd started the test unit.

    Attributes
    ----------
    journal : str
        ``journalctl -b --no-pager -o short-monotonic`` taken after the script ended.
    service_result : str
        ``SERVICE_RESULT EXIT_CODE EXIT_STATUS`` of the test unit (e.g. ``success exited 0``,
        ``timeout killed TERM``); empty if it never stopped.
    root_opts : str
        Mount options of ``/`` at the end of the boot (must start with ``ro``).
    """

    journal: str = ""
    service_result: str = ""
    root_opts: str = ""

    def describe(self, console_lines: int = 40, journal_lines: int = 80) -> str:
        """Summary for assertion messages: output, console tail and journal tail."""
        journal = "\n".join(self.journal.splitlines()[-journal_lines:])
        return (
            f"{super().describe(console_lines)}\n"
            f"--- test unit: {self.service_result or '(did not stop)'}; / mounted "
            f"{self.root_opts or '?'} ---\n--- journal (tail) ---\n{journal}"
        )


def systemd_available() -> str | None:
    """Why :func:`run_systemd_in_uml` cannot work here, or ``None`` if it can."""
    reason = uml_available()
    if reason is not None:
        return reason
    if not os.access(SYSTEMD_BINARY, os.X_OK):
        return f"{SYSTEMD_BINARY} missing (apt-get install systemd)"
    for tool in ("systemctl", "journalctl"):
        if shutil.which(tool, path="/usr/bin:/bin") is None:
            return f"{tool} missing"
    for path in ("/var/tmp", "/var/lib", "/var/log", "/var/cache", "/etc/systemd/system"):
        if not os.path.isdir(path):
            return f"{path} missing on the host root (a tmpfs is mounted there in the guest)"
    if not SYSTEMD_INIT.is_file():
        return f"init script {SYSTEMD_INIT} missing"
    version = _kernel_version(_find_kernel() or "")
    kernel_dir = UML_MODULES_ROOT / str(version) / "kernel"
    if _module_file(kernel_dir, "fs/overlayfs/overlay") is None:
        return f"UML overlay module missing under {kernel_dir} (needed for a writable /etc)"
    return None


def with_system_user(
    name: str, uid: int | None = None, home: str = "/nonexistent"
) -> dict[str, str]:
    """Guest ``/etc/passwd`` and ``/etc/group`` with a system user added, for ``files=``.

    The user then exists before systemd starts, so units with ``User=NAME`` can be started at
    boot (``boot_units``).  A test script may instead run ``useradd --system NAME`` (the
    guest's ``/etc`` is a writable overlay), as an install script would.  Enough for
    ``User=``/``Group=``; ``PAMName=`` would need ``/etc/shadow`` too.

    Parameters
    ----------
    name : str
        User and group name (e.g. ``"estimator"``); must not exist on the host.
    uid : int, optional
        User and group id; default: the highest id below 1000 that is free in both files.
    home : str
        Home directory field.

    Returns
    -------
    dict of str to str
        ``{"/etc/passwd": ..., "/etc/group": ...}``.
    """
    texts = {path: Path(path).read_text() for path in ("/etc/passwd", "/etc/group")}
    names, ids = set(), set()
    for text in texts.values():
        for line in text.splitlines():
            parts = line.split(":")
            names.add(parts[0])
            if len(parts) > 2 and parts[2].isdigit():
                ids.add(int(parts[2]))
    if name in names or not re.fullmatch(r"[a-z_][a-z0-9_-]*", name):
        raise ValueError(f"{name!r} is not a new user name (exists on the host or invalid)")
    if uid is None:
        uid = next((i for i in range(999, 99, -1) if i not in ids), None)
        if uid is None:
            raise ValueError("no free system uid below 1000")
    elif uid in ids:
        raise ValueError(f"uid/gid {uid} is already used on the host")
    lines = {
        "/etc/passwd": f"{name}:x:{uid}:{uid}::{home}:/usr/sbin/nologin",
        "/etc/group": f"{name}:x:{uid}:",
    }
    return {
        path: text + ("" if not text or text.endswith("\n") else "\n") + lines[path] + "\n"
        for path, text in texts.items()
    }


def unit_path(path: str | Path) -> str:
    """``path`` as one double-quoted word of a unit file setting.

    Fit for ``ExecStart=`` arguments and path lists such as ``BindReadOnlyPaths=``, also when
    the path contains spaces or colons.

    Parameters
    ----------
    path : str or Path
        An absolute path.

    Returns
    -------
    str
        The path in double quotes.

    Raises
    ------
    ValueError
        For a path with quotes, backslashes, ``%`` (specifiers), ``$`` (variables in
        ``ExecStart=``) or control characters.
    """
    text = str(path)
    if not text.startswith("/") or _UNSAFE_UNIT.search(text):
        raise ValueError(f"{text!r} cannot be written into a unit file as a path")
    return f'"{text}"'


def _expose_entries(dirs: Iterable[str]) -> list[tuple[str, str]]:
    """``(top, dir)`` pairs: ``top`` is the first ancestor of ``dir`` others cannot search.

    Directories below a guest tmpfs are left out: the guest mounts them back at their host
    paths (``keep.list``) in directories it creates, which everybody may search.
    """
    wanted: list[Path] = []
    for d in sorted({Path(d).resolve() for d in dirs}):
        if not d.is_dir():
            raise ValueError(f"expose_dirs: {d} is not a directory")
        if _UNSAFE_LINE.search(str(d)):
            raise ValueError(f"expose_dirs: {d} contains control characters")
        if any(d.is_relative_to(t) and str(d) != t for t in SYSTEMD_TMPFS):
            continue
        if not any(d.is_relative_to(w) for w in wanted):  # nested ones come with their parent
            wanted.append(d)
    entries = []
    for d in wanted:
        for top in [*reversed(d.parents), d][1:]:  # from the top level down, "/" excluded
            if not os.stat(top).st_mode & stat.S_IXOTH:
                if top == d:
                    raise ValueError(f"expose_dirs: {d} itself is not searchable by others")
                if any(str(top) == p for p in _PROTECTED_TOPS):
                    raise ValueError(f"expose_dirs: would hide {top} in the guest")
                entries.append((str(top), str(d)))
                break
    return entries


def _writable_dirs(dirs: Iterable[str]) -> list[str]:
    """``/etc`` plus the validated ``writable_dirs``."""
    result = ["/etc"]
    for d in dirs:
        path = Path(d)
        if (
            not path.is_absolute()
            or str(path) != d
            or _UNSAFE.search(d)
            or not path.is_dir()
            or path.is_symlink()
            # Neither on nor above a guest tmpfs/API mount (the overlay would hide it).
            or any(path.is_relative_to(p) or Path(p).is_relative_to(path) for p in _NOT_WRITABLE)
        ):
            raise ValueError(f"writable_dirs: {d!r} cannot be overlaid")
        if d not in result:
            result.append(d)
    return result


def _test_unit(timeout_s: float) -> str:
    job = GUEST_JOB_DIR
    # run_in_uml's copy in the job folder: the checkout may not be where the test unit can
    # reach it (e.g. below /root, which expose_dirs replaces by a tmpfs).
    init = f"{job}/{SYSTEMD_INIT.name}"
    return (
        "# generated by tests/hil/systemd_uml.py\n"
        "[Unit]\n"
        "Description=HIL test script\n"
        # The usual position of a service (after basic.target), but with Wants= instead of
        # Requires=: a failing boot unit must not keep the script (and the journal dump and
        # the power-off) from running.
        "DefaultDependencies=no\n"
        "Wants=sysinit.target basic.target\n"
        "After=sysinit.target basic.target\n"
        "[Service]\n"
        "Type=exec\n"
        f"ExecStart=/bin/sh {init} --start {job}\n"
        f"ExecStopPost=/bin/sh {init} --finish {job}\n"
        "StandardInput=null\n"
        # append: (not truncate:) since ExecStopPost= reopens them; run_in_uml starts with
        # an empty job folder.
        f"StandardOutput=append:{job}/stdout.txt\n"
        f"StandardError=append:{job}/stderr.txt\n"
        # A hanging script is stopped in time for ExecStopPost= to dump the journal.
        f"RuntimeMaxSec={max(5, int(timeout_s) - 15)}\n"
        "TimeoutStopSec=5\n"
        "KillMode=mixed\n"
    )


def _target(boot_units: Sequence[str], timeout_s: float) -> str:
    wants = " ".join(["basic.target", "hil-test.service", *boot_units])
    return (
        "# generated by tests/hil/systemd_uml.py\n"
        "[Unit]\n"
        "Description=HIL test boot\n"
        f"Wants={wants}\n"
        "After=basic.target\n"
        "AllowIsolate=yes\n"
        # A boot stuck before the test unit starts ends the VM, too (no journal dump then;
        # the console shows systemd's "A start job is running for ..." lines).
        f"JobTimeoutSec={max(5, int(timeout_s) - 10)}\n"
        "JobTimeoutAction=poweroff-force\n"
    )


def _write_systemd_job(
    job: Path,
    units: Mapping[str, str],
    test_script: str,
    files: Mapping[str, str],
    mask: Iterable[str],
    boot_units: Sequence[str],
    expose: Sequence[tuple[str, str]],
    writable: Sequence[str],
    systemd_args: Sequence[str],
    timeout_s: float,
) -> None:
    if job.exists():
        shutil.rmtree(job)
    unit_dir = job / "units"
    unit_dir.mkdir(parents=True)
    for name in mask:
        if not _UNIT_NAME.fullmatch(name):
            raise ValueError(f"bad unit name {name!r} in mask")
        (unit_dir / name).symlink_to("/dev/null")
    own = {
        "hil.target": _target(boot_units, timeout_s),
        "hil-test.service": _test_unit(timeout_s),
    }
    for name, text in {**units, **own}.items():
        # Drop-ins ("foo.service.d/override.conf") are allowed, too.
        parts = name.split("/")
        if not (
            (len(parts) == 1 and _UNIT_NAME.fullmatch(name))
            or (
                len(parts) == 2
                and _UNIT_NAME.fullmatch(parts[0].removesuffix(".d"))
                and parts[0].endswith(".d")
                and re.fullmatch(r"[A-Za-z0-9_.@-]+\.conf", parts[1])
            )
        ):
            raise ValueError(f"bad unit file name {name!r}")
        if name in own and name in units:
            raise ValueError(f"unit name {name!r} is reserved by the harness")
        if parts[0].removesuffix(".d") in SAFETY_MASKED_UNITS:
            raise ValueError(f"{name!r}: {parts[0]} stays masked (SAFETY_MASKED_UNITS)")
        path = unit_dir / name
        path.parent.mkdir(exist_ok=True)
        path.write_text(text)
    for name in boot_units:
        if not _UNIT_NAME.fullmatch(name):
            raise ValueError(f"bad unit name {name!r} in boot_units")

    files_dir = job / "files"
    files_dir.mkdir()
    for guest_path, text in files.items():
        path = PurePosixPath(guest_path)
        if not any(path.is_relative_to(d) and path != PurePosixPath(d) for d in writable):
            raise ValueError(f"file {guest_path!r} is not below /etc or a writable_dirs entry")
        if ".." in path.parts or _UNSAFE.search(guest_path) or guest_path == "/etc/fstab":
            raise ValueError(f"file {guest_path!r} cannot be given")
        target = files_dir / guest_path.lstrip("/")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(text)
        # A replaced host file keeps its mode (e.g. /etc/shadow 0640); new files get 0644.
        target.chmod(os.stat(guest_path).st_mode & 0o7777 if os.path.isfile(guest_path) else 0o644)
    # One path a line (they may contain spaces), in the order the guest mounts them.
    tops = sorted({top for top, _ in expose})
    (job / "expose_tops.list").write_text("".join(f"{top}\n" for top in tops))
    (job / "expose_dirs.list").write_text("".join(f"{d}\n" for _, d in expose))

    for arg in systemd_args:
        if not _SYSTEMD_ARG.fullmatch(arg):
            raise ValueError(f"bad systemd argument {arg!r}")
    (job / "test.sh").write_text(test_script)
    (job / "systemd.sh").write_text(
        "# generated by tests/hil/systemd_uml.py\n"
        f"HIL_MACHINE_ID={uuid.uuid4().hex}\n"
        f"HIL_SYSTEMD_ARGS='{' '.join(systemd_args)}'\n"
        f"HIL_WRITABLE='{' '.join(d for d in writable if d != '/etc')}'\n"
    )


def _read(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return ""


def run_systemd_in_uml(
    test_script: str,
    *,
    results_dir: Path,
    units: Mapping[str, str] | None = None,
    files: Mapping[str, str] | None = None,
    mask: Iterable[str] = DEFAULT_MASKED_UNITS,
    boot_units: Sequence[str] = (),
    expose_dirs: Iterable[str] | None = None,
    writable_dirs: Iterable[str] = (),
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
    vcan: int = 1,
    timeout_s: float = 120.0,
    mem: str = "1G",
    ipv6: bool = False,
    systemd_args: Sequence[str] = ("--log-level=info",),
) -> SystemdUmlResult:
    """Boot systemd in a UML guest, run ``test_script`` in its test unit, return the outcome.

    Parameters
    ----------
    test_script : str
        Shell script (``/bin/sh``) run by ``hil-test.service`` once the boot reached
        ``basic.target``; it drives ``systemctl``/``journalctl`` and may write to
        ``$HIL_RESULTS``.  Its exit status becomes ``returncode``.
    results_dir : Path
        Host directory shared read-write with the guest (see :func:`tests.hil.uml.run_in_uml`);
        the harness uses its ``_uml`` and ``_systemd`` sub-folders.
    units : mapping of str to str, optional
        Extra unit files (name -> text) installed in the guest's ``/etc/systemd/system``;
        drop-ins as ``"NAME.service.d/FILE.conf"``.  A unit named here is not masked.
    files : mapping of str to str, optional
        Files (guest path -> text) placed below ``/etc`` or a ``writable_dirs`` entry before
        systemd starts: new ones (``/etc/estimator-svc/estimator.toml``) or replacements of
        the host's (``/etc/passwd`` from :func:`with_system_user`).  Only the guest sees them.
    mask : iterable of str
        Units masked in the guest besides :data:`SAFETY_MASKED_UNITS` (which always are);
        default :data:`DEFAULT_MASKED_UNITS`.
    boot_units : sequence of str
        Units ``hil.target`` also wants, i.e. started during boot, before or in parallel with
        the test unit.
    expose_dirs : iterable of str, optional
        Host directories every guest user must reach although an ancestor is private (mode
        without ``o+x``, e.g. ``/root``): that ancestor becomes an empty tmpfs in the guest
        with just these directories bind-mounted (read-only) inside.  Those a guest tmpfs
        covers are mounted back on top of it (``keep_dirs`` of
        :func:`tests.hil.uml.run_in_uml`).  Default: :func:`tests.hil.uml.guest_dirs`, the
        checkout and the interpreter's directories; pass ``()`` to keep the host's tree
        unchanged but for those, which every guest keeps.
    writable_dirs : iterable of str
        Host directories made writable in the guest like ``/etc`` always is: an overlay whose
        upper layer is a tmpfs, so the host's directory is never written (e.g. ``/opt`` to
        put a symlink ``/opt/estimator-svc/venv`` there).
    env : dict of str to str, optional
        Environment of the test script (default :func:`tests.hil.uml.default_guest_env`).
    cwd : Path, optional
        Working directory of the test script (default: the current directory).
    vcan : int
        Number of ``vcan`` links created before systemd starts.
    timeout_s : float
        Host-side limit for the whole boot; the test unit gets ``RuntimeMaxSec`` 15 s less.
    mem : str
        Guest memory.
    ipv6 : bool
        Load the guest's IPv6 module.
    systemd_args : sequence of str
        Extra options for ``/lib/systemd/systemd`` (e.g. ``--log-level=debug``).

    Returns
    -------
    SystemdUmlResult

    Raises
    ------
    UmlUnavailableError
        If :func:`systemd_available` reports a problem.
    ValueError
        For unit names, file paths or options that cannot be passed to the guest.
    """
    reason = systemd_available()
    if reason is not None:
        raise UmlUnavailableError(reason)
    results_dir = Path(results_dir).resolve()
    results_dir.mkdir(parents=True, exist_ok=True)
    job = results_dir / SYSTEMD_SUBDIR
    writable = _writable_dirs(writable_dirs)
    for d in writable:
        if results_dir.is_relative_to(d):
            raise ValueError(f"writable_dirs: {d} holds the results directory {results_dir}")
    wanted = guest_dirs() if expose_dirs is None else list(expose_dirs)
    expose = _expose_entries(wanted)
    # A results directory below a hidden top must stay visible at its host path, too.
    expose += [
        (top, str(results_dir)) for top in {t for t, _ in expose} if results_dir.is_relative_to(top)
    ]
    _write_systemd_job(
        job,
        dict(units or {}),
        test_script,
        dict(files or {}),
        sorted({*SAFETY_MASKED_UNITS, *(m for m in mask if m not in (units or {}))}),
        boot_units,
        expose,
        writable,
        systemd_args,
        timeout_s,
    )
    base = run_in_uml(
        ["/bin/sh", f"{GUEST_SYSTEMD_DIR}/test.sh"],
        results_dir=results_dir,
        cwd=cwd,
        env=env,
        vcan=vcan,
        timeout_s=timeout_s,
        mem=mem,
        ipv6=ipv6,
        keep_dirs=wanted,
        init_script=SYSTEMD_INIT,
        tmpfs_dirs=SYSTEMD_TMPFS,
    )
    harness = results_dir / HARNESS_SUBDIR
    return SystemdUmlResult(
        **{f.name: getattr(base, f.name) for f in fields(UmlResult)},
        journal=_read(harness / "journal.txt"),
        service_result=_read(harness / "service_result").strip(),
        root_opts=_read(harness / "root_opts").strip(),
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the script's exit code (124 if none)."""
    parser = argparse.ArgumentParser(
        prog="python -m tests.hil.systemd_uml",
        description="Run a shell script as a systemd unit inside a user-mode-linux guest.",
    )
    parser.add_argument("script", type=Path, help="shell script run by the test unit")
    parser.add_argument("--unit", action="append", type=Path, default=[], help="unit file")
    parser.add_argument("--results", type=Path, help="host results dir (default: temp dir)")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds (120)")
    parser.add_argument("--vcan", type=int, default=1, help="number of vcan links (1)")
    parser.add_argument("--journal", action="store_true", help="print the journal too")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    reason = systemd_available()
    if reason is not None:
        print(f"hil-systemd: unavailable: {reason}", file=sys.stderr)
        return 2
    results = args.results or Path(tempfile.mkdtemp(prefix="hil-systemd-results-"))
    result = run_systemd_in_uml(
        args.script.read_text(),
        results_dir=results,
        units={u.name: u.read_text() for u in args.unit},
        vcan=args.vcan,
        timeout_s=args.timeout,
    )
    if args.journal:
        print(result.journal, file=sys.stderr)
    sys.stdout.write(result.stdout)
    sys.stdout.flush()
    sys.stderr.write(result.stderr)
    print(
        f"hil-systemd: exit={result.returncode} boot={result.boot_s:.2f}s "
        f"wall={result.wall_s:.2f}s root={result.root_opts or '?'} results={results}",
        file=sys.stderr,
    )
    if result.returncode is None:
        print(result.describe(), file=sys.stderr)
        return 124
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
