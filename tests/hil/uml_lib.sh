# shellcheck shell=sh
# Sourced by the UML guests' PID-1 scripts (uml_init.sh, systemd_init.sh) before they mount
# anything (the job folder, where tests/hil/uml.py puts copies of all three, may lie below
# /tmp, which the guest then covers with a tmpfs): functions that load the kernel modules the
# guest needs from the user-mode-linux package's module tree, and that mount host directories
# back on top of the guest's tmpfs mounts. They need die() and a mounted /proc.

load_module() {
    # $1: path below $MODDIR without suffix, $2: "required" or "optional"
    if [ -z "$MODDIR" ]; then
        read -r KERNEL_RELEASE </proc/sys/kernel/osrelease
        MODDIR="/usr/lib/uml/modules/$KERNEL_RELEASE/kernel"
        [ -d "$MODDIR" ] || die "no module directory $MODDIR"
    fi
    for ext in ko ko.xz ko.zst ko.gz; do
        if [ -e "$MODDIR/$1.$ext" ]; then
            insmod "$MODDIR/$1.$ext" && return 0
            [ "$2" = optional ] && return 0
            die "insmod $1.$ext failed"
        fi
    done
    [ "$2" = optional ] && return 0
    die "module $1 not found under $MODDIR"
}

load_can_modules() {
    # SocketCAN with vcan (bcm and gw when the kernel has them), and IPv6 if HIL_IPV6=1.
    load_module net/can/can required
    load_module net/can/can-raw required
    load_module drivers/net/can/dev/can-dev required
    load_module drivers/net/can/vcan required
    load_module net/can/can-bcm optional
    load_module net/can/can-gw optional
    if [ "$HIL_IPV6" = 1 ]; then
        load_module lib/crc-ccitt required
        load_module net/ipv6/ipv6 required
    fi
}

mount_kept_dirs() {
    # $1: keep.list, the host directories (the checkout, the interpreter's, the command's
    # working directory) that lie below a mount point the guest has just covered with a
    # tmpfs, one a line, outermost first. Each is mounted back at its host path, read-only,
    # straight from the host with hostfs, so that the paths the checkout's venv has written
    # into its scripts and pyvenv.cfg hold in the guest. Paths may contain spaces.
    while IFS= read -r dir; do
        [ -n "$dir" ] || continue
        mkdir -p "$dir" && mount -t hostfs -o ro none "$dir" -o "$dir" \
            || die "hostfs mount of $dir"
    done <"$1"
}
