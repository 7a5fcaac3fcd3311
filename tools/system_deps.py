"""Install the Debian packages the test suite needs beyond Python, if any are missing.

    python3 tools/system_deps.py

user-mode-linux  the kernel the HIL suite boots to get SocketCAN vcan links
can-utils        candump, the HIL suite's independent listener
kmod             insmod, to load the CAN modules inside that kernel
gcc              builds the small ptrace shim the UML kernel needs on AMX CPUs
systemd          systemd-analyze, which checks the deploy/ unit's syntax and sandbox, and
                 /lib/systemd/systemd, which the systemd tests boot inside that kernel
shellcheck       lints deploy/install.sh

Does nothing when all are installed; uses sudo when not run as root.
"""

from __future__ import annotations

import os
import subprocess
import sys

PACKAGES = ("user-mode-linux", "can-utils", "kmod", "gcc", "systemd", "shellcheck")


def installed(pkg: str) -> bool:
    res = subprocess.run(["dpkg-query", "-W", "-f=${Status}", pkg], capture_output=True, text=True)
    return res.returncode == 0 and "install ok installed" in res.stdout


def main() -> int:
    missing = [p for p in PACKAGES if not installed(p)]
    if not missing:
        return 0
    sudo = [] if os.geteuid() == 0 else ["sudo"]
    print(f"installing: {' '.join(missing)}", file=sys.stderr)
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    subprocess.run([*sudo, "apt-get", "update", "-q"], check=True, env=env, stdout=sys.stderr)
    subprocess.run(
        [*sudo, "apt-get", "install", "-y", "-q", *missing], check=True, env=env, stdout=sys.stderr
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
