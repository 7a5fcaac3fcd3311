#!/bin/sh
# Debian packages the test suite needs beyond Python:
#   user-mode-linux  the kernel the HIL suite boots to get SocketCAN vcan links
#   can-utils        candump, the HIL suite's independent listener
#   kmod             insmod, to load the CAN modules inside that kernel
#   gcc              builds the small ptrace shim the UML kernel needs on AMX CPUs
# Installs only what is missing; does nothing when all are there.
set -eu
need=""
for pkg in user-mode-linux can-utils kmod gcc; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" \
        || need="$need $pkg"
done
[ -z "$need" ] && exit 0
sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
echo "installing:$need" >&2
$sudo apt-get update -q >&2
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -q $need >&2
