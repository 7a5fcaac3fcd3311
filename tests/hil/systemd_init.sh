#!/bin/sh
# PID 1 of the user-mode-linux guest booted by tests/hil/systemd_uml.py, and the body of the
# guest's test unit (hil-test.service).
#
#   /bin/sh JOB_DIR/systemd_init.sh JOB_DIR          PID 1: prepare the guest, exec systemd
#   /bin/sh JOB_DIR/systemd_init.sh --start JOB_DIR  ExecStart= of hil-test.service: run
#                                                    command.sh
#   /bin/sh JOB_DIR/systemd_init.sh --finish JOB_DIR ExecStopPost= of hil-test.service: record
#                                                    the exit status, dump the journal, power
#                                                    off
#
# JOB_DIR is the `_uml` folder of the host results directory (on the kernel command line its
# host path, in the test unit its guest path): tests/hil/uml.py puts a copy of this script and
# of uml_lib.sh there, and config.sh, keep.list and command.sh (as for uml_init.sh); the
# `_systemd` folder next to it comes from systemd_uml.py (units/, files/, expose_tops.list,
# expose_dirs.list, systemd.sh).
#
# SAFETY: the host root is mounted read-only (`ro` on the kernel command line) and must stay
# so; nothing here remounts it.  systemd is exec'ed only after
#   * the check that / is mounted read-only,
#   * tmpfs mounts on /run, /tmp, /var/tmp, /var/lib, /var/log, /var/cache, /dev/shm and
#     /etc/systemd/system (which also hides the host's enabled units), and an overlay on /etc
#     whose upper layer is on the /run tmpfs: every place systemd and its helpers write to,
#   * an empty /etc/fstab in that overlay, so neither systemd-fstab-generator nor
#     systemd-remount-fs can find an entry that would remount / read-write (the remount-fs unit
#     is masked, too, and no generator runs at all: SYSTEMD_GENERATOR_PATH is an empty dir).
# The only writable host folder is the results directory (hostfs); the host directories of
# keep.list are mounted read-only.
# Nothing ever powers off or halts unless /proc/cpuinfo says this is the UML guest.

PATH=/usr/sbin:/usr/bin:/sbin:/bin
export PATH
# Read now: the job folder may lie below /tmp, which a tmpfs covers further down.
# shellcheck source=uml_lib.sh
. "${0%/*}/uml_lib.sh"

say() {
    echo "hil-uml: $*"
}

power_off() {
    echo o >/proc/sysrq-trigger 2>/dev/null
    sleep 2
    halt -f
    exit "${1:-1}"
}

die() {
    say "FATAL: $*"
    sync
    # Only ever power off the UML guest, never a machine this was started on by mistake.
    [ "$IN_GUEST" = 1 ] && power_off 1
    exit 1
}

# Whether this runs in the user-mode-linux guest (needs /proc).
in_uml_guest() {
    while read -r key _colon value; do
        [ "$key" = vendor_id ] && [ "$value" = "User Mode Linux" ] && return 0
    done </proc/cpuinfo 2>/dev/null
    return 1
}
IN_GUEST=0

MODE=init
case "$1" in
--start | --finish)
    MODE="${1#--}"
    shift
    ;;
esac

if [ "$MODE" = init ]; then
    [ "$$" = 1 ] || die "init mode must run as PID 1 of the UML guest"
    mount -t proc proc /proc || die "mount /proc"
fi
in_uml_guest || die "not in a user-mode-linux guest"
IN_GUEST=1

JOB_DIR="$1"
[ -n "$JOB_DIR" ] && [ -r "$JOB_DIR/config.sh" ] || die "no job config in '$JOB_DIR'"
# HIL_RESULTS_HOST, HIL_RESULTS, HIL_HARNESS, HIL_VCAN, HIL_IPV6, HIL_RUNDIRS
. "$JOB_DIR/config.sh"
SYSTEMD_JOB="$HIL_RESULTS/_systemd"

# --- test unit: start -------------------------------------------------------------------------
if [ "$MODE" = start ]; then
    # stdout/stderr are the unit's (StandardOutput=truncate:...); the marker goes to the
    # console, where tests/hil/uml.py times it.
    echo "hil-uml: command start" >/dev/console
    exec /bin/sh "$HIL_HARNESS/command.sh" </dev/null
fi

# --- test unit: finish ------------------------------------------------------------------------
if [ "$MODE" = finish ]; then
    exec >>"$HIL_HARNESS/finish.log" 2>&1
    # systemd passes the outcome of ExecStart= in SERVICE_RESULT, EXIT_CODE and EXIT_STATUS.
    echo "$SERVICE_RESULT $EXIT_CODE $EXIT_STATUS" >"$HIL_HARNESS/service_result"
    [ "$EXIT_CODE" = exited ] && echo "$EXIT_STATUS" >"$HIL_HARNESS/rc"
    # Evidence for the host that / stayed read-only for the whole boot.
    while read -r _dev mnt _fstype opts _rest; do
        [ "$mnt" = / ] && root_opts=$opts
    done </proc/mounts
    echo "$root_opts" >"$HIL_HARNESS/root_opts"
    journalctl -b --no-pager -o short-monotonic >"$HIL_HARNESS/journal.txt" 2>&1
    say "command exit ${EXIT_STATUS:-?} ($SERVICE_RESULT)" >/dev/console
    sync
    systemctl poweroff --force --force
    power_off 1
fi

# --- PID 1 ------------------------------------------------------------------------------------
mount -t sysfs sysfs /sys || die "mount /sys"
[ -c /dev/null ] || mount -t devtmpfs devtmpfs /dev || die "mount /dev"

# SAFETY: refuse to go on unless the host root is mounted read-only.
root_opts=
while read -r _dev mnt _fstype opts _rest; do
    [ "$mnt" = / ] && root_opts=$opts
done </proc/mounts
case "$root_opts" in
ro | ro,*) ;;
*) die "/ is not mounted read-only (options '$root_opts'): not starting systemd" ;;
esac

mkdir -p /dev/shm /dev/pts || die "mkdir /dev/shm /dev/pts"
# The tmpfs mounts from here to /etc/systemd/system are tests/hil/systemd_uml.py's
# SYSTEMD_TMPFS.
mount -t tmpfs -o mode=1777 tmpfs /dev/shm || die "mount /dev/shm"
mount -t devpts -o newinstance,ptmxmode=0666 devpts /dev/pts || say "devpts not mounted"
mount -t tmpfs -o mode=0755 tmpfs /run || die "mount /run"
mount -t tmpfs -o mode=1777 tmpfs /tmp || die "mount /tmp"
mount -t tmpfs -o mode=1777 tmpfs /var/tmp || die "mount /var/tmp"
for dir in /var/lib /var/log /var/cache; do
    mount -t tmpfs -o mode=0755 tmpfs "$dir" || die "mount tmpfs on $dir"
done

# --- the one writable host folder (as in uml_init.sh) -----------------------------------------
# shellcheck disable=SC2086  # HIL_RUNDIRS is a space separated list of safe paths
mkdir -p "$HIL_RESULTS" $HIL_RUNDIRS || die "mkdir $HIL_RESULTS $HIL_RUNDIRS"
mount -t hostfs none "$HIL_RESULTS" -o "$HIL_RESULTS_HOST" || die "hostfs mount of results"
[ -r "$SYSTEMD_JOB/systemd.sh" ] || die "systemd job dir $SYSTEMD_JOB not visible"
# The checkout and the interpreter's directories, where a tmpfs covers them (as in uml_init.sh).
mount_kept_dirs "$HIL_HARNESS/keep.list"
mkdir -p "$HIL_RESULTS_HOST" && mount --bind "$HIL_RESULTS" "$HIL_RESULTS_HOST" \
    || die "bind mount of results at $HIL_RESULTS_HOST"
# HIL_MACHINE_ID, HIL_SYSTEMD_ARGS, HIL_WRITABLE
. "$SYSTEMD_JOB/systemd.sh"

# --- kernel modules (as in uml_init.sh, plus overlay) -----------------------------------------
load_module fs/overlayfs/overlay required
load_can_modules

# --- /etc (and HIL_WRITABLE): writable overlays, the host's directory as read-only lower ------
# Every write lands in the upper layer on the /run tmpfs; the host directory is never written.
# The upper layer starts with the caller's files (files/<path>) and, for /etc, an empty fstab:
# neither systemd-fstab-generator nor systemd-remount-fs can find an entry that would remount
# / read-write.
n=0
# shellcheck disable=SC2086  # HIL_WRITABLE is a space separated list of safe paths
for dir in /etc $HIL_WRITABLE; do
    n=$((n + 1))
    layer="/run/hil/overlay/$n"
    mkdir -p "$layer/upper" "$layer/work" || die "mkdir $layer"
    if [ -d "$SYSTEMD_JOB/files$dir" ]; then
        cp -a "$SYSTEMD_JOB/files$dir/." "$layer/upper/" || die "copy files for $dir"
    fi
    [ "$dir" = /etc ] && : >"$layer/upper/fstab"
    mount -t overlay overlay -o "lowerdir=$dir,upperdir=$layer/upper,workdir=$layer/work" \
        "$dir" || die "overlay on $dir"
done
# A tmpfs on /etc/systemd/system hides the host's enabled units; ours are copied in: the
# harness's, the caller's and the masks (symlinks to /dev/null).
mount -t tmpfs -o mode=0755 tmpfs /etc/systemd/system || die "tmpfs on /etc/systemd/system"
cp -a "$SYSTEMD_JOB/units/." /etc/systemd/system/ || die "install units"

# --- host directories made reachable for every guest user ------------------------------------
# expose_tops.list holds host directories others may not search (e.g. /root, mode 0700, holding
# the checkout or a pyenv interpreter), expose_dirs.list the directories below them that
# services must reach, one a line (paths may contain spaces). Each top is replaced by a tmpfs
# (0755) holding just those directories, bind-mounted from the host.
if [ -s "$SYSTEMD_JOB/expose_tops.list" ]; then
    n=0
    while IFS= read -r dir; do
        n=$((n + 1))
        mkdir -p "/run/hil/expose/$n" && mount --bind "$dir" "/run/hil/expose/$n" \
            || die "bind $dir"
    done <"$SYSTEMD_JOB/expose_dirs.list"
    while IFS= read -r top; do
        mount -t tmpfs -o mode=0755 tmpfs "$top" || die "tmpfs on $top"
    done <"$SYSTEMD_JOB/expose_tops.list"
    n=0
    while IFS= read -r dir; do
        n=$((n + 1))
        mkdir -p "$dir" && mount --move "/run/hil/expose/$n" "$dir" || die "expose $dir"
    done <"$SYSTEMD_JOB/expose_dirs.list"
fi

# --- networking: loopback plus vcan (as in uml_init.sh) ---------------------------------------
IP_BATCH=/run/hil/ip.batch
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

# --- systemd ----------------------------------------------------------------------------------
# No generator runs (an empty search path): no units from /etc/fstab, /etc/init.d, crypttab ...
mkdir -p /run/hil/no-generators || die "mkdir /run/hil/no-generators"
SYSTEMD_GENERATOR_PATH=/run/hil/no-generators
SYSTEMD_ENVIRONMENT_GENERATOR_PATH=/run/hil/no-generators
# Without this the kernel drops most of what systemd logs to /dev/kmsg before journald runs
# (/dev/kmsg writes are rate limited to 10 lines per 5 s).
echo on >/proc/sys/kernel/printk_devkmsg || say "cannot switch off /dev/kmsg rate limiting"
# The host root may contain /.dockerenv, which would make systemd believe it runs in a docker
# container; an empty $container in PID 1's environment says "no container" authoritatively
# (systemd then detects the "uml" virtualization).
container=
# Plain status lines on the console (it ends up in console.txt).
SYSTEMD_COLORS=0
export SYSTEMD_GENERATOR_PATH SYSTEMD_ENVIRONMENT_GENERATOR_PATH container SYSTEMD_COLORS
say "exec systemd"
# shellcheck disable=SC2086  # HIL_SYSTEMD_ARGS is a list of options without spaces
exec /lib/systemd/systemd --unit=hil.target --machine-id="$HIL_MACHINE_ID" $HIL_SYSTEMD_ARGS
die "exec /lib/systemd/systemd failed"
