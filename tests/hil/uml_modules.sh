# shellcheck shell=sh
# Sourced by the UML guests' PID-1 scripts (uml_init.sh, systemd_init.sh) before they mount
# anything (the checkout may lie below /tmp, which the guest then covers with a tmpfs):
# functions that load the kernel modules the guest needs from the user-mode-linux package's
# module tree. They need die() and a mounted /proc.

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
