"""Run a command inside a user-mode-linux (UML) guest that has real SocketCAN ``vcan`` devices.

The host kernel of the development/CI machine may lack CAN support entirely (``socket(AF_CAN)``
fails, ``ip link add type vcan`` fails).  The Debian/Ubuntu ``user-mode-linux`` package ships a
Linux kernel that runs as an ordinary host process (``linux.uml``) together with loadable CAN
modules, so a throw-away guest with ``vcan0`` boots in about two seconds.

Recipe
------
1. The host writes the job folder ``JOB_DIR`` (``_uml`` in the results directory): copies of
   ``uml_init.sh`` and ``uml_lib.sh``, ``config.sh``, ``keep.list`` and ``command.sh``.
2. ``linux.uml rootfstype=hostfs rootflags=/ ro init=/bin/sh ... -- JOB_DIR/uml_init.sh
   JOB_DIR`` boots a kernel whose root file system *is the host's* ``/``, mounted
   **read-only** via hostfs, so the host's Python, venv and tools are usable unchanged at their
   usual paths.  The kernel command line holds only paths of the results directory, never one
   of the checkout, which may contain spaces.
3. ``uml_init.sh`` (PID 1) mounts ``/proc``, ``/sys``, ``/dev`` (devtmpfs), tmpfs on
   ``/dev/shm`` (Zenoh needs POSIX shared memory), ``/run`` and ``/tmp``; mounts the host
   results directory read-write at ``/run/hil/results`` (``mount -t hostfs none MP -o DIR``);
   mounts the directories of ``keep.list`` back at their host paths, read-only (the checkout,
   the interpreter's directories and the command's working directory, where one of those
   tmpfs covers them, e.g. a checkout below ``/tmp``); mounts the results directory at its
   host path too; brings up ``lo``; ``insmod``s ``can``, ``can-raw``, ``can-dev``, ``vcan``
   (plus ``can-bcm`` and ``can-gw`` when present) from ``/usr/lib/uml/modules/$(uname -r)``;
   creates ``vcan0`` .. ``vcan{N-1}``; runs the command with its stdout/stderr redirected to
   files in the results directory; records the exit status there; syncs and halts.
4. The host waits for ``linux.uml`` to exit and reads those files.  The kernel console (the
   ``linux.uml`` stdout) is kept separately in :attr:`UmlResult.console`.

Where the checkout lies
-----------------------
Anywhere, with the venv inside it as ``.venv`` or elsewhere: below a private home
(``/root``, which the guest's root user may enter), below ``/tmp`` (mounted back on top of
the guest's ``/tmp``), at a path with spaces.  A venv's scripts and ``pyvenv.cfg`` hold
absolute paths, so the guest shows these directories at their host paths, not elsewhere.
Kept directories below a guest tmpfs must not contain commas, quotes, ``\\`` or control
characters: mount(8) would take their hostfs mount option apart.  The results directory
(``tmp_path`` in the tests) must not contain whitespace either: it is on the kernel command
line.

Safety rules
------------
* The host root stays **read-only**: the kernel gets ``ro`` and nothing ever remounts ``/``.
  All guest-side writes go to guest-private tmpfs mounts, except the one hostfs mount of the
  results directory; the kept directories are mounted ``ro``.
* systemd (``/sbin/init``) is **never** started by this module.  With a writable host root
  its tmpfiles cleanup would wipe the host's ``/tmp``.  ``init=/bin/sh`` is used and, should
  exec of the requested init fail, the kernel panics instead of falling back to
  ``/sbin/init``.  (:mod:`tests.hil.systemd_uml` boots systemd through the ``init_script``
  hook, only after covering every place it writes to with tmpfs.)
* Every boot gets its own ``umid`` and a private ``uml_dir`` on the host so parallel boots do
  not collide; the directory is removed afterwards.
* ``linux.uml`` runs in its own session/process group.  On timeout (or any error/Ctrl-C) it
  gets SIGTERM, then the whole group is SIGKILLed, so no host processes are left behind.  It
  is started through ``setpriv --pdeathsig TERM`` so that it also dies with the caller.

Host quirk handled here
-----------------------
On hosts whose CPU has AMX (large XSAVE area), UML 6.1 passes a too small buffer to
``PTRACE_SETREGSET(NT_X86_XSTATE)``; the host kernel answers EFAULT and the guest's first
process dies ("userspace - ptrace set fp regs failed, errno = 14").  The tiny ``LD_PRELOAD``
shim ``uml_xstate_shim.c`` (built once with the host C compiler and cached) retries such calls
with a zero-padded full-size buffer.

Timing inside UML is not real time (every guest syscall is a ptrace round trip), so use the
guest for functional tests, not for latency measurements.

Command line::

    python -m tests.hil.uml [--vcan N] [--results DIR] [--timeout S] [--cwd DIR]
                            [--env KEY=VALUE ...] -- CMD ARGS...
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

__all__ = [
    "CHECKOUT",
    "GUEST_RESULTS_DIR",
    "UmlResult",
    "UmlUnavailableError",
    "default_guest_env",
    "guest_dirs",
    "interpreter_dirs",
    "run_in_uml",
    "uml_available",
]

HERE = Path(__file__).resolve().parent
CHECKOUT = HERE.parents[1]
"""The checkout this harness belongs to; every guest shows it at its host path."""
INIT_SCRIPT = HERE / "uml_init.sh"
LIB_SCRIPT = HERE / "uml_lib.sh"
SHIM_SOURCE = HERE / "uml_xstate_shim.c"

UML_KERNEL_CANDIDATES = ("/usr/bin/linux.uml", "/usr/bin/linux")
UML_MODULES_ROOT = Path("/usr/lib/uml/modules")
REQUIRED_MODULES = (
    "net/can/can",
    "net/can/can-raw",
    "drivers/net/can/dev/can-dev",
    "drivers/net/can/vcan",
)
MODULE_SUFFIXES = (".ko", ".ko.xz", ".ko.zst", ".ko.gz")
GUEST_TOOLS = ("insmod", "ip", "mount")
SYSTEM_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"

UML_PERIOD_MS = 10
"""The service's loop period in the guest (a gateway's is 1 ms): every guest system call is a
ptrace round trip through the host (see tests/hil/inside/conftest.py)."""
UML_CYCLE_MS = 20
"""sim-ecu's input cycle in the guest; the service holds each input between its frames. With the
inputs every 10 ms too, on a loaded host (~265 us a guest system call), the loop
lagged for seconds at a time, and under systemd its watchdog fired twice before the test's STOP."""

#: Where the results directory appears inside the guest (also exported as ``HIL_RESULTS``).
GUEST_RESULTS_DIR = "/run/hil/results"
GUEST_HOME = "/run/hil/home"
GUEST_TMPDIR = "/run/hil/tmp"
#: Sub-folder of the results directory used by the harness itself.
HARNESS_SUBDIR = "_uml"
START_MARKER = "hil-uml: command start"
#: Mount points ``uml_init.sh`` covers with an empty tmpfs.
GUEST_TMPFS = ("/dev/shm", "/run", "/tmp")

# Characters that would break the kernel command line or the hostfs mount option.
_UNSAFE_PATH = re.compile(r"[\s,\"'\\]")
# Characters mount(8) would take apart in a hostfs mount option (the host path); spaces pass.
_UNSAFE_HOSTFS = re.compile(r"[\x00-\x1f,\"'\\]")


class UmlUnavailableError(RuntimeError):
    """Raised by :func:`run_in_uml` when the UML guest cannot be started on this host."""


@dataclass
class UmlResult:
    """Outcome of one :func:`run_in_uml` call.

    Attributes
    ----------
    returncode : int or None
        Exit status of the command inside the guest; ``None`` if the guest never reported one
        (timeout, boot failure, guest panic).
    stdout, stderr : str
        The command's output, captured to files inside the results directory.
    console : str
        Kernel console and ``linux.uml`` messages (boot log, ``hil-uml:`` init messages).
    results_dir : Path
        Host directory that was mounted read-write in the guest at ``HIL_RESULTS``.
    boot_s : float
        Seconds from launching ``linux.uml`` until the command started (``nan`` if it never did).
    wall_s : float
        Total seconds of the call.
    """

    returncode: int | None
    stdout: str
    stderr: str
    console: str
    results_dir: Path
    boot_s: float
    wall_s: float

    @property
    def ok(self) -> bool:
        """Whether the command ran and exited with status 0."""
        return self.returncode == 0

    def describe(self, console_lines: int = 40) -> str:
        """Return a human-readable summary, useful as an assertion message.

        Parameters
        ----------
        console_lines : int
            How many trailing console lines to include.
        """
        tail = "\n".join(self.console.splitlines()[-console_lines:])
        return (
            f"returncode={self.returncode} boot_s={self.boot_s:.2f} wall_s={self.wall_s:.2f}\n"
            f"--- stdout ---\n{self.stdout}\n--- stderr ---\n{self.stderr}\n"
            f"--- console (tail) ---\n{tail}"
        )


# --------------------------------------------------------------------------------------------
# Host checks
# --------------------------------------------------------------------------------------------


def _find_kernel() -> str | None:
    for candidate in UML_KERNEL_CANDIDATES:
        if os.access(candidate, os.X_OK):
            return candidate
    return None


def _kernel_version(kernel: str) -> str | None:
    try:
        proc = subprocess.run(
            [kernel, "--version"],
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    version = proc.stdout.strip().splitlines()
    return version[0].strip() if proc.returncode == 0 and version else None


def _module_file(kernel_dir: Path, module: str) -> Path | None:
    for suffix in MODULE_SUFFIXES:
        path = kernel_dir / f"{module}{suffix}"
        if path.is_file():
            return path
    return None


def _which(tool: str) -> str | None:
    return shutil.which(tool, path=SYSTEM_PATH)


def _cpu_has_amx() -> bool:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return "amx_tile" in line.split()
    except OSError:
        pass
    return False


def _c_compiler() -> str | None:
    for name in (os.environ.get("CC", ""), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    return None


def uml_available() -> str | None:
    """Check whether :func:`run_in_uml` can work on this host.

    Returns
    -------
    str or None
        ``None`` if everything needed is present, else a human-readable reason
        (missing ``linux.uml``, CAN modules, ``insmod``, ``ip``, ...).
    """
    if not sys.platform.startswith("linux"):
        return f"user-mode-linux needs a Linux host (this is {sys.platform})"
    kernel = _find_kernel()
    if kernel is None:
        return "linux.uml not found (apt-get install user-mode-linux)"
    version = _kernel_version(kernel)
    if version is None:
        return f"{kernel} --version failed"
    kernel_dir = UML_MODULES_ROOT / version / "kernel"
    if not kernel_dir.is_dir():
        return f"UML module directory {kernel_dir} missing (user-mode-linux package incomplete)"
    missing = [m for m in REQUIRED_MODULES if _module_file(kernel_dir, m) is None]
    if missing:
        return f"UML CAN modules missing under {kernel_dir}: {', '.join(missing)}"
    tools = [t for t in GUEST_TOOLS if _which(t) is None]
    if tools:
        return f"tools needed inside the guest are missing: {', '.join(tools)} (kmod, iproute2)"
    for mount_point in ("/bin/sh", "/proc", "/sys", "/dev", "/run", "/tmp"):
        if not os.path.exists(mount_point):
            return f"{mount_point} missing on the host root (needed inside the guest)"
    for script in (INIT_SCRIPT, LIB_SCRIPT):
        if not script.is_file():
            return f"init script {script} missing"
    if _cpu_has_amx() and _c_compiler() is None:
        return "CPU has AMX: a C compiler is needed to build the UML xstate ptrace shim"
    return None


# --------------------------------------------------------------------------------------------
# xstate shim
# --------------------------------------------------------------------------------------------


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "hil-uml"


def _build_shim() -> Path | None:
    """Build (once, cached by source hash) the LD_PRELOAD xstate shim.

    Returns
    -------
    Path or None
        The shared object, or ``None`` if no compiler is available.

    Raises
    ------
    UmlUnavailableError
        If the compiler fails.
    """
    compiler = _c_compiler()
    if compiler is None:
        return None
    source = SHIM_SOURCE.read_bytes()
    digest = hashlib.sha256(source).hexdigest()[:16]
    for cache in (_cache_dir(), Path(tempfile.gettempdir()) / f"hil-uml-{os.getuid()}"):
        target = cache / f"uml_xstate_shim-{digest}.so"
        if target.is_file():
            return target
        try:
            cache.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        partial = cache / f".{target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
        cmd = [compiler, "-O2", "-shared", "-fPIC", "-o", str(partial), str(SHIM_SOURCE), "-ldl"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            partial.unlink(missing_ok=True)
            raise UmlUnavailableError(f"building {SHIM_SOURCE.name} failed:\n{proc.stderr}")
        os.replace(partial, target)  # atomic: concurrent builders produce identical files
        return target
    return None


# --------------------------------------------------------------------------------------------
# Job files
# --------------------------------------------------------------------------------------------


def default_guest_env() -> dict[str, str]:
    """Environment given to the guest command when the caller passes no ``env``.

    ``PATH`` starts with the ``bin`` directory of the running interpreter's environment (so a
    venv's ``python`` and console scripts are found), ``HOME`` and ``TMPDIR`` live on the
    guest's ``/run`` tmpfs.  ``HIL_RESULTS`` is always added by :func:`run_in_uml`.

    Returns
    -------
    dict of str to str
        A fresh dictionary that callers may extend.
    """
    bin_dir = str(Path(sys.prefix) / "bin")
    path = SYSTEM_PATH if bin_dir in SYSTEM_PATH.split(":") else f"{bin_dir}:{SYSTEM_PATH}"
    return {
        "PATH": path,
        "HOME": GUEST_HOME,
        "TMPDIR": GUEST_TMPDIR,
        "LANG": "C.UTF-8",
        "PYTHONDONTWRITEBYTECODE": "1",
        "PYTHONUNBUFFERED": "1",
    }


def interpreter_dirs() -> list[str]:
    """Directories the running Python needs: its environment, its base installation and the
    package directories on its path.

    The package directories (``site-packages``, ``dist-packages``) are those of the
    environment and any a ``.pth`` file adds from elsewhere.

    Returns
    -------
    list of str
        Resolved absolute paths, sorted.
    """
    dirs = {sys.prefix, sys.base_prefix, str(Path(sys.executable).resolve().parent.parent)}
    dirs.update(
        entry
        for entry in sys.path
        if Path(entry).name in ("site-packages", "dist-packages") and Path(entry).is_dir()
    )
    return sorted(str(Path(d).resolve()) for d in dirs)


def guest_dirs() -> list[str]:
    """Host directories every guest shows at their own paths, read-only.

    The checkout (:data:`CHECKOUT`, which usually holds the venv as ``.venv``) and
    :func:`interpreter_dirs`.  Through hostfs the guest's root is the host's, so they are
    there anyway, unless they lie below a mount point the guest covers with a tmpfs (a
    checkout below ``/tmp``); :func:`run_in_uml` mounts those back on top.

    Returns
    -------
    list of str
        Resolved absolute paths, sorted, none inside another.
    """
    outermost: list[Path] = []
    for d in sorted({CHECKOUT, *map(Path, interpreter_dirs())}):
        if not any(d.is_relative_to(o) for o in outermost):
            outermost.append(d)
    return [str(d) for d in outermost]


def _check_path(path: Path, what: str) -> None:
    if _UNSAFE_PATH.search(str(path)):
        raise ValueError(f"{what} {path} must not contain whitespace, quotes, commas or '\\'")


def _kept_dirs(
    dirs: Iterable[str | Path], results_dir: Path, tmpfs_dirs: Sequence[str]
) -> list[str]:
    """Those of ``dirs`` the guest's tmpfs mounts would hide, outermost first, one per tree.

    Directories in the results directory are left out: it is mounted at its host path anyway.
    """
    covered = [Path(t) for t in tmpfs_dirs]
    kept: list[Path] = []
    for d in sorted({Path(d).resolve() for d in dirs}):
        if not any(d.is_relative_to(t) and d != t for t in covered):
            continue  # visible through the root's hostfs (or a guest mount point itself)
        if d.is_relative_to(results_dir) or any(d.is_relative_to(k) for k in kept):
            continue
        if not d.is_dir():
            raise ValueError(f"{d} is not a directory")
        if _UNSAFE_HOSTFS.search(str(d)):
            raise ValueError(
                f"{d} lies below a guest tmpfs and must be mounted back with hostfs, whose "
                "mount option cannot hold control characters, commas, quotes or '\\'"
            )
        kept.append(d)
    return [str(d) for d in kept]


def _write_job(
    harness: Path,
    results_dir: Path,
    argv: Sequence[str],
    cwd: Path,
    env: Mapping[str, str],
    vcan: int,
    ipv6: bool,
    kept: Sequence[str],
) -> None:
    wanted = {GUEST_HOME, GUEST_TMPDIR, env.get("HOME", ""), env.get("TMPDIR", "")}
    rundirs = sorted(
        d for d in wanted if d.startswith(("/run/", "/tmp/")) and not _UNSAFE_PATH.search(d)
    )
    config = {
        "HIL_RESULTS_HOST": str(results_dir),
        "HIL_RESULTS": GUEST_RESULTS_DIR,
        "HIL_HARNESS": f"{GUEST_RESULTS_DIR}/{HARNESS_SUBDIR}",
        "HIL_VCAN": str(vcan),
        "HIL_IPV6": "1" if ipv6 else "0",
        "HIL_RUNDIRS": " ".join(rundirs),
    }
    (harness / "config.sh").write_text(
        "".join(f"{key}={shlex.quote(value)}\n" for key, value in config.items())
    )
    # One path a line (they may contain spaces): the init script reads them with read -r.
    (harness / "keep.list").write_text("".join(f"{d}\n" for d in kept))
    assignments = " ".join(shlex.quote(f"{key}={value}") for key, value in env.items())
    command = " ".join(shlex.quote(arg) for arg in argv)
    cd_error = f"hil-uml: cannot cd to {cwd} in the guest"
    (harness / "command.sh").write_text(
        "# generated by tests/hil/uml.py\n"
        f"cd {shlex.quote(str(cwd))} || {{ echo {shlex.quote(cd_error)} >&2; exit 125; }}\n"
        f"exec env -i {assignments} {command}\n"
    )


# --------------------------------------------------------------------------------------------
# Process handling
# --------------------------------------------------------------------------------------------


def _pids_in_group(pgid: int) -> list[int]:
    """Live (non-zombie) processes of process group ``pgid``, found via ``/proc``."""
    pids: list[int] = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="utf-8", errors="replace") as fh:
                stat = fh.read()
        except OSError:
            continue
        # Fields after the parenthesised comm: state ppid pgrp ...  Zombies are already dead;
        # their new parent (host init) reaps them.
        fields = stat.rsplit(")", 1)[-1].split()
        if len(fields) > 2 and int(fields[2]) == pgid and fields[0] not in ("Z", "X"):
            pids.append(int(entry))
    return pids


def _pdeathsig_prefix() -> list[str]:
    """``setpriv`` prefix that SIGTERMs ``linux.uml`` if this Python process dies.

    Without it a SIGKILLed test runner would leave the guest running until its command ends.
    SIGTERM (not SIGKILL) lets the UML kernel take its helper processes down with it.
    """
    setpriv = _which("setpriv")
    return [setpriv, "--pdeathsig", "TERM", "--"] if setpriv else []


def _kill_group(
    proc: subprocess.Popen[bytes], grace_s: float = 2.0, deadline_s: float = 10.0
) -> None:
    """Stop ``linux.uml`` and every process of its group; return when none is left alive.

    SIGTERM makes the UML kernel kill and reap its own helper processes; whatever is still
    alive after ``grace_s`` (or survives the leader) is SIGKILLed via the process group.
    """
    pgid = proc.pid  # start_new_session=True makes the child a group leader
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=grace_s)
    end = time.monotonic() + deadline_s
    # After a normal exit this loop body usually never runs (no live member left).
    while proc.poll() is None or _pids_in_group(pgid):
        if time.monotonic() > end:
            raise RuntimeError(f"UML processes {_pids_in_group(pgid)} survived SIGKILL")
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pgid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=0.1)
        time.sleep(0.02)


class _ConsoleReader(threading.Thread):
    """Drain ``linux.uml`` stdout and timestamp the command-start marker."""

    def __init__(self, stream: IO[bytes], t0: float) -> None:
        super().__init__(daemon=True)
        self._stream = stream
        self._t0 = t0
        self.lines: list[str] = []
        self.start_s = float("nan")

    def run(self) -> None:
        for raw in iter(self._stream.readline, b""):
            line = raw.decode("utf-8", errors="replace").rstrip("\r\n")
            if START_MARKER in line and math.isnan(self.start_s):
                self.start_s = time.monotonic() - self._t0
            self.lines.append(line)


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        return ""


# --------------------------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------------------------


def run_in_uml(
    argv: list[str],
    *,
    results_dir: Path,
    cwd: Path | None = None,
    env: dict[str, str] | None = None,
    vcan: int = 1,
    timeout_s: float = 600.0,
    mem: str = "1G",
    ipv6: bool = False,
    keep_dirs: Iterable[str | Path] = (),
    init_script: Path | None = None,
    tmpfs_dirs: Sequence[str] = GUEST_TMPFS,
) -> UmlResult:
    """Boot a UML guest with SocketCAN, run ``argv`` in it and return its outcome.

    Parameters
    ----------
    argv : list of str
        Command and arguments, executed directly (no shell) inside the guest.
    results_dir : Path
        Host directory (created if missing) mounted read-write in the guest; its guest path is
        exported to the command as ``HIL_RESULTS``.  The harness keeps its own files (generated
        scripts, ``stdout.txt``, ``stderr.txt``, ``rc``, ``console.txt``) in the ``_uml``
        sub-folder.  Use a distinct directory per concurrent call.
    cwd : Path, optional
        Working directory of the command (default: the host's current directory).  The guest
        shows it read-only at the same path, like the host directories of ``keep_dirs``.
    env : dict of str to str, optional
        The command's complete environment (default: :func:`default_guest_env`).
        ``HIL_RESULTS`` is always set.
    vcan : int
        Number of ``vcan`` interfaces to create (``vcan0`` .. ``vcan{N-1}``), all UP.
    timeout_s : float
        Wall-clock limit for the whole boot; on expiry the UML process group is killed and
        ``returncode`` is ``None``.
    mem : str
        Guest memory (kernel ``mem=`` syntax).
    ipv6 : bool
        Load the guest's ``ipv6`` module (``::1`` on ``lo``).  Without it only IPv4 exists, so
        e.g. Zenoh peers need explicit ``tcp/127.0.0.1:PORT`` listen endpoints.
    keep_dirs : iterable of str or Path
        Host directories the command needs at their host paths besides ``cwd`` and
        :func:`guest_dirs` (the checkout and the interpreter's), which are always kept.  The
        guest's root is the host's, read-only, so they are there already, unless a guest tmpfs
        covers them (below ``/tmp``, ``/run``, ``/dev/shm``): those are mounted back on top of
        it, read-only, with hostfs (their paths must not contain commas, quotes, ``\\`` or
        control characters; spaces are fine).
    init_script : Path, optional
        PID-1 shell script to boot instead of ``uml_init.sh`` (hook for other harnesses such
        as :mod:`tests.hil.systemd_uml`).  It is copied into ``JOB_DIR`` (the ``_uml``
        folder) with ``uml_lib.sh``, which it may source from its own folder, and run as
        ``/bin/sh JOB_DIR/NAME JOB_DIR``; so the kernel command line holds no path of the
        checkout, which may contain spaces.  It gets the same ``config.sh``, ``command.sh``
        and ``keep.list`` (the directories to mount back, one a line) and must leave
        ``stdout.txt``, ``stderr.txt`` and ``rc`` in ``JOB_DIR`` and print
        :data:`START_MARKER` on the console when the command starts.
    tmpfs_dirs : sequence of str
        Mount points the init script covers with tmpfs (for ``init_script``): the kept
        directories below them go to ``keep.list``.

    Returns
    -------
    UmlResult
        Exit status, captured output, console log and timings.

    Raises
    ------
    UmlUnavailableError
        If :func:`uml_available` reports a problem.
    ValueError
        For arguments that cannot be passed to the guest safely.
    """
    t0 = time.monotonic()
    reason = uml_available()
    if reason is not None:
        raise UmlUnavailableError(reason)
    if not argv:
        raise ValueError("argv must not be empty")
    if "=" in argv[0]:
        raise ValueError("argv[0] must not contain '=' (it would be taken for an env assignment)")
    if vcan < 0:
        raise ValueError("vcan must be >= 0")
    if not re.fullmatch(r"\d+[KkMmGg]?", mem):
        raise ValueError(f"bad mem value {mem!r}")
    init = INIT_SCRIPT if init_script is None else Path(init_script).resolve()
    if not init.is_file():
        raise ValueError(f"init_script {init} is not a file")

    results_dir = Path(results_dir).resolve()
    cwd = Path(cwd).resolve() if cwd is not None else Path.cwd()
    _check_path(results_dir, "results_dir")
    results_dir.mkdir(parents=True, exist_ok=True)
    harness = results_dir / HARNESS_SUBDIR
    if harness.exists():
        shutil.rmtree(harness)
    harness.mkdir()
    # The guest boots the copies: the job folder's path is safe on the kernel command line.
    for script in (init, LIB_SCRIPT):
        shutil.copyfile(script, harness / script.name)
    kept = _kept_dirs([*guest_dirs(), cwd, *keep_dirs], results_dir, tmpfs_dirs)

    guest_env = dict(default_guest_env() if env is None else env)
    guest_env["HIL_RESULTS"] = GUEST_RESULTS_DIR
    for key in guest_env:
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
            raise ValueError(f"bad environment variable name {key!r}")
    _write_job(harness, results_dir, argv, cwd, guest_env, vcan, ipv6, kept)

    kernel = _find_kernel()
    assert kernel is not None  # checked by uml_available()
    host_env = dict(os.environ)
    shim = _build_shim()
    if shim is not None:
        host_env["LD_PRELOAD"] = f"{shim} {host_env.get('LD_PRELOAD', '')}".strip()

    uml_dir = Path(tempfile.mkdtemp(prefix="hil-uml-"))
    cmdline = [
        *_pdeathsig_prefix(),
        kernel,
        f"umid=hil-{os.getpid()}-{uuid.uuid4().hex[:12]}",
        f"uml_dir={uml_dir}",  # private pid/mconsole dir: parallel boots cannot collide
        f"mem={mem}",
        "rootfstype=hostfs",
        "rootflags=/",
        "ro",  # SAFETY: the host root must stay read-only
        "noreboot",
        "quiet",
        "con=null",
        "ssl=null",
        "con0=fd:0,fd:1",
        "init=/bin/sh",  # SAFETY: never systemd; a failing init= panics, it does not fall back
        "--",
        str(harness / init.name),
        str(harness),
    ]
    timed_out = False
    try:
        t_launch = time.monotonic()
        proc = subprocess.Popen(
            cmdline,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=host_env,
            cwd=uml_dir,
            start_new_session=True,
        )
        assert proc.stdout is not None
        reader = _ConsoleReader(proc.stdout, t_launch)
        reader.start()
        try:
            proc.wait(timeout=max(0.0, timeout_s - (time.monotonic() - t0)))
        except subprocess.TimeoutExpired:
            timed_out = True
        finally:
            # Runs on timeout, on errors and on Ctrl-C; after a normal exit it only verifies
            # that no helper process outlived the kernel process.
            _kill_group(proc)
            reader.join(timeout=5)
            proc.stdout.close()
    finally:
        shutil.rmtree(uml_dir, ignore_errors=True)

    console = "\n".join(reader.lines)
    if timed_out:
        console += f"\nhil-uml(host): timeout after {timeout_s:.1f} s, UML process group killed"
    (harness / "console.txt").write_text(console + "\n")
    rc_text = _read_text(harness / "rc").strip()
    returncode = int(rc_text) if not timed_out and rc_text.isdigit() else None
    return UmlResult(
        returncode=returncode,
        stdout=_read_text(harness / "stdout.txt"),
        stderr=_read_text(harness / "stderr.txt"),
        console=console,
        results_dir=results_dir,
        boot_s=reader.start_s,
        wall_s=time.monotonic() - t0,
    )


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def _parse_args(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m tests.hil.uml",
        description="Run a command inside a user-mode-linux guest with SocketCAN vcan devices.",
    )
    parser.add_argument("--vcan", type=int, default=1, help="number of vcan devices (1)")
    parser.add_argument("--results", type=Path, help="host results dir (default: new temp dir)")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds (600)")
    parser.add_argument("--mem", default="1G", help="guest memory (1G)")
    parser.add_argument("--cwd", type=Path, help="working directory (default: current)")
    parser.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra environment variable for the command (repeatable)",
    )
    parser.add_argument("--ipv6", action="store_true", help="load the guest ipv6 module")
    parser.add_argument("--console", action="store_true", help="print the kernel console too")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- CMD ARGS...")
    args = parser.parse_args(argv)
    if args.command and args.command[0] == "--":
        args.command = args.command[1:]
    if not args.command:
        parser.error("no command given (use: -- CMD ARGS...)")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the guest command's exit code (124 if none)."""
    args = _parse_args(sys.argv[1:] if argv is None else argv)
    reason = uml_available()
    if reason is not None:
        print(f"hil-uml: unavailable: {reason}", file=sys.stderr)
        return 2
    results = args.results or Path(tempfile.mkdtemp(prefix="hil-uml-results-"))
    env = default_guest_env()
    for item in args.env:
        key, sep, value = item.partition("=")
        if not sep:
            print(f"hil-uml: --env needs KEY=VALUE, got {item!r}", file=sys.stderr)
            return 2
        env[key] = value
    result = run_in_uml(
        args.command,
        results_dir=results,
        cwd=args.cwd,
        env=env,
        vcan=args.vcan,
        timeout_s=args.timeout,
        mem=args.mem,
        ipv6=args.ipv6,
    )
    if args.console:
        print(result.console, file=sys.stderr)
    sys.stdout.write(result.stdout)
    sys.stdout.flush()
    sys.stderr.write(result.stderr)
    print(
        f"hil-uml: exit={result.returncode} boot={result.boot_s:.2f}s "
        f"wall={result.wall_s:.2f}s results={result.results_dir}",
        file=sys.stderr,
    )
    if result.returncode is None:
        tail = "\n".join(result.console.splitlines()[-30:])
        print(f"hil-uml: no exit status from the guest; console tail:\n{tail}", file=sys.stderr)
        return 124
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
