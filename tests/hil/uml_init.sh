#!/bin/sh
# PID 1 inside the user-mode-linux guest started by tests/hil/uml.py.
#
# Invoked by the kernel as `/bin/sh JOB_DIR/uml_init.sh JOB_DIR`.  JOB_DIR is the harness folder
# inside the host results directory, seen here read-only through the hostfs root; it holds a
# copy of this script and of uml_lib.sh, config.sh (shell variable assignments), keep.list
# (host directories to mount back on top of the tmpfs mounts) and command.sh (cd + exec of the
# caller's command).
#
# SAFETY: the host root is mounted read-only (`ro` on the kernel command line) and must stay so.
# Never remount / read-write and never exec systemd or /sbin/init from here.  Every writable
# location is a guest-private tmpfs, except the single hostfs mount of the results directory;
# the host directories of keep.list are mounted read-only.
#
# Every exec costs ~0.1 s under UML (each guest syscall is a ptrace round trip), so shell
# built-ins are preferred and the ip(8) calls are batched.

PATH=/usr/sbin:/usr/bin:/sbin:/bin
export PATH
# Read now: the job folder may lie below /tmp, which a tmpfs covers further down.
# shellcheck source=uml_lib.sh
. "${0%/*}/uml_lib.sh"

say() {
    echo "hil-uml: $*"
}

power_off() {
    # sysrq 'o' powers the machine off from the kernel side; halt -f is the fallback.
    echo o >/proc/sysrq-trigger 2>/dev/null
    sleep 2
    halt -f
    exit "${1:-1}"
}

die() {
    say "FATAL: $*"
    sync
    power_off 1
}

JOB_DIR="$1"
[ -n "$JOB_DIR" ] && [ -r "$JOB_DIR/config.sh" ] || die "no job config in '$JOB_DIR'"
# config.sh defines HIL_RESULTS_HOST, HIL_RESULTS, HIL_HARNESS, HIL_VCAN, HIL_IPV6 and
# HIL_RUNDIRS.
. "$JOB_DIR/config.sh"

# --- pseudo file systems (all guest-private) -------------------------------------------------
mount -t proc proc /proc || die "mount /proc"
mount -t sysfs sysfs /sys || die "mount /sys"
# CONFIG_DEVTMPFS_MOUNT normally mounted /dev already.
[ -c /dev/null ] || mount -t devtmpfs devtmpfs /dev || die "mount /dev"
mkdir -p /dev/shm /dev/pts || die "mkdir /dev/shm /dev/pts"
# The tmpfs mounts on /dev/shm, /run and /tmp are tests/hil/uml.py's GUEST_TMPFS.
mount -t tmpfs -o mode=1777 tmpfs /dev/shm || die "mount /dev/shm"
mount -t devpts -o newinstance,ptmxmode=0666 devpts /dev/pts || say "devpts not mounted"
mount -t tmpfs -o mode=0755 tmpfs /run || die "mount /run"
mount -t tmpfs -o mode=1777 tmpfs /tmp || die "mount /tmp"

# --- the one writable host folder ------------------------------------------------------------
# shellcheck disable=SC2086  # HIL_RUNDIRS is a space separated list of safe paths
mkdir -p "$HIL_RESULTS" $HIL_RUNDIRS || die "mkdir $HIL_RESULTS $HIL_RUNDIRS"
mount -t hostfs none "$HIL_RESULTS" -o "$HIL_RESULTS_HOST" || die "hostfs mount of results"
[ -r "$HIL_HARNESS/command.sh" ] || die "harness dir $HIL_HARNESS not visible"

# --- the checkout and the interpreter's directories, where a tmpfs covers them ---------------
mount_kept_dirs "$HIL_HARNESS/keep.list"
# The results directory also goes to its host path, writable (it may lie below the guest's
# fresh /tmp tmpfs, or inside a kept directory, hence after those), so that absolute paths into
# it mean the same inside and outside.
mkdir -p "$HIL_RESULTS_HOST" && mount --bind "$HIL_RESULTS" "$HIL_RESULTS_HOST" \
    || die "bind mount of results at $HIL_RESULTS_HOST"

# --- CAN modules -----------------------------------------------------------------------------
load_can_modules

# --- networking: loopback (127.0.0.1 is assigned when lo goes up) plus vcan ------------------
IP_BATCH="$HIL_HARNESS/ip.batch"
{
    echo "link set lo up"
    i=0
    while [ "$i" -lt "$HIL_VCAN" ]; do
        echo "link add dev vcan$i type vcan"
        echo "link set vcan$i up"
        i=$((i + 1))
    done
} >"$IP_BATCH"
ip -batch "$IP_BATCH" || die "network setup ($(cat "$IP_BATCH"))"

# --- the command -----------------------------------------------------------------------------
say "command start"
/bin/sh "$HIL_HARNESS/command.sh" </dev/null >"$HIL_HARNESS/stdout.txt" \
    2>"$HIL_HARNESS/stderr.txt"
rc=$?
# hostfs writes through to the host file, so the status is on the host once echo returns.
echo "$rc" >"$HIL_HARNESS/rc"
say "command exit $rc"
sync
power_off "$rc"
