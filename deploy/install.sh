#!/bin/sh
# Install, upgrade or remove the friction estimator service on a Debian-like gateway.
#
#   deploy/install.sh [OPTIONS] [SOURCE]     install or upgrade (run it again after a pull)
#   deploy/install.sh --uninstall [--purge] [OPTIONS]
#
# SOURCE is the repository checkout to install from (default: the folder above this script).
#
#   --root DIR      install below DIR instead of /, like DESTDIR (a staging tree, an image)
#   --no-systemctl  leave the host alone: no useradd/userdel, chgrp, systemctl or networkctl;
#                   print those commands instead (for tests, and to see what would happen)
#   --no-venv       do not create the virtual environment or pip-install the package
#   --python PY     interpreter that creates the venv (default python3; needs python3-venv)
#   --vcan          also install the vcan0 link for benches (estimator-svc-vcan0.*)
#   --enable        enable the service at boot, and systemd-networkd that sets up can0
#   --start         (re)start the service now (after an upgrade: on the new code)
#   --uninstall     remove the unit, the venv, the unmodified network files and the user;
#                   keep the configuration, the logs and the state
#   --purge         with --uninstall: remove those too
#
# Installed files (below DIR with --root):
#   /opt/estimator-svc/venv                         python3 -m venv, the package pip-installed
#   /etc/systemd/system/estimator-svc.service       replaced on every run: local changes go
#                                                   in drop-ins (systemctl edit estimator-svc)
#   /etc/systemd/network/estimator-svc-can0.network only when absent: its bit rate is the car's
#   /etc/estimator-svc/estimator.toml               only when absent: never overwritten
# The system user `estimator` is created when missing. /var/log/estimator-svc and
# /var/lib/estimator-svc are created by systemd when the service starts.
#
# pip needs PyPI, or a mirror or wheel folder set in pip.conf, for the dependencies.

set -eu
umask 022

PREFIX=/opt/estimator-svc
VENV=$PREFIX/venv
UNIT=estimator-svc.service
UNIT_DIR=/etc/systemd/system
NETWORK_DIR=/etc/systemd/network
CONFIG_DIR=/etc/estimator-svc
CONFIG=$CONFIG_DIR/estimator.toml
LOG_DIR=/var/log/estimator-svc
STATE_DIR=/var/lib/estimator-svc
CACHE_DIR=/var/cache/estimator-svc
SVC_USER=estimator
NOLOGIN=/usr/sbin/nologin
CAN_FILES="estimator-svc-can0.network"
VCAN_FILES="estimator-svc-vcan0.netdev estimator-svc-vcan0.network"

ROOT=
HOST=yes
VENV_WANTED=yes
PYTHON=python3
VCAN=no
ENABLE=no
START=no
ACTION=install
PURGE=no
SOURCE=
CHANGED=no
NETWORK_CHANGED=no

say() {
    printf 'install.sh: %s\n' "$*"
}

die() {
    printf 'install.sh: error: %s\n' "$*" >&2
    exit 1
}

usage() {
    sed -n '2,/^$/s/^# \{0,1\}//p' "$0"
}

# The arguments as one line a shell would read back (single quotes where needed).
quoted() {
    line=
    for arg in "$@"; do
        case "$arg" in
        *[!A-Za-z0-9_./=:@%+-]* | "") arg="'$(printf '%s' "$arg" | sed "s/'/'\\\\''/g")'" ;;
        *) ;;
        esac
        line="$line${line:+ }$arg"
    done
    printf '%s' "$line"
}

# Run a command that acts on the host (accounts, systemd), or only print it.
host() {
    if [ "$HOST" = yes ]; then
        say "running: $(quoted "$@")"
        "$@"
    else
        say "would run: $(quoted "$@")"
    fi
}

# put MODE SRC DEST: install SRC as DEST unless DEST already has that content and mode.
put() {
    if [ -f "$3" ] && cmp -s "$2" "$3"; then
        if [ "$(stat -c %a "$3")" = "${1#0}" ]; then
            say "unchanged $3"
        else
            chmod "$1" "$3"
            say "mode $1 $3"
        fi
        return 0
    fi
    install -D -m "$1" "$2" "$3"
    say "installed $3"
    CHANGED=yes
}

# put_new MODE SRC DEST: install SRC as DEST only if there is no DEST at all.
put_new() {
    if [ -e "$3" ] || [ -L "$3" ]; then
        if cmp -s "$2" "$3"; then
            say "unchanged $3"
        else
            say "kept $3 (yours; the shipped one is $2)"
        fi
        return 0
    fi
    install -D -m "$1" "$2" "$3"
    say "installed $3"
    CHANGED=yes
}

# Remove one path below ROOT, after checking it is one of ours.
remove() {
    case "$1" in
    "$ROOT$PREFIX" | "$ROOT$UNIT_DIR/$UNIT" | "$ROOT$UNIT_DIR/$UNIT.d" | \
        "$ROOT$NETWORK_DIR"/estimator-svc-* | "$ROOT$CONFIG_DIR" | "$ROOT$LOG_DIR" | \
        "$ROOT$STATE_DIR" | "$ROOT$CACHE_DIR") ;;
    *) die "refusing to remove $1" ;;
    esac
    if [ -e "$1" ] || [ -L "$1" ]; then
        rm -rf -- "$1"
        say "removed $1"
    fi
}

user_exists() {
    if [ -z "$ROOT" ]; then
        getent passwd "$SVC_USER" >/dev/null 2>&1
    else
        [ -f "$ROOT/etc/passwd" ] && grep -q "^$SVC_USER:" "$ROOT/etc/passwd"
    fi
}

# useradd/userdel/systemctl arguments that point them at ROOT.
root_opt() {
    if [ -n "$ROOT" ]; then
        printf '%s\n' "$1$ROOT"
    fi
}

parse_args() {
    while [ $# -gt 0 ]; do
        case "$1" in
        --root)
            [ $# -ge 2 ] || die "--root needs a directory"
            ROOT=$2
            shift
            ;;
        --root=*) ROOT=${1#--root=} ;;
        --no-systemctl) HOST=no ;;
        --no-venv) VENV_WANTED=no ;;
        --python)
            [ $# -ge 2 ] || die "--python needs an interpreter"
            PYTHON=$2
            shift
            ;;
        --vcan) VCAN=yes ;;
        --enable) ENABLE=yes ;;
        --start) START=yes ;;
        --uninstall) ACTION=uninstall ;;
        --purge) PURGE=yes ;;
        -h | --help)
            usage
            exit 0
            ;;
        -*) die "unknown option $1 (see --help)" ;;
        *)
            [ -z "$SOURCE" ] || die "more than one SOURCE: $SOURCE $1"
            SOURCE=$1
            ;;
        esac
        shift
    done
    if [ -n "$ROOT" ]; then
        mkdir -p "$ROOT"
        ROOT=$(cd "$ROOT" && pwd -P)
        [ "$ROOT" != / ] || ROOT=
    fi
    if [ -z "$SOURCE" ]; then
        SOURCE=$(dirname "$0")/..
    fi
    SOURCE=$(cd "$SOURCE" && pwd -P)
    if [ ! -f "$SOURCE/pyproject.toml" ] || [ ! -f "$SOURCE/deploy/$UNIT" ]; then
        die "$SOURCE is not a friction-estimator checkout"
    fi
    if [ "$PURGE" = yes ] && [ "$ACTION" != uninstall ]; then
        die "--purge goes with --uninstall"
    fi
    if [ "$HOST" = yes ] && [ "$(id -u)" -ne 0 ]; then
        die "run as root, or with --no-systemctl to leave the host alone"
    fi
    if [ -n "$ROOT" ] && { [ "$START" = yes ] || [ "$ACTION" = uninstall ]; }; then
        # systemctl --root edits unit links only; it cannot start or stop anything there.
        say "note: with --root the service is not started or stopped"
    fi
}

install_venv() {
    if [ "$VENV_WANTED" = no ]; then
        say "skipped the venv (--no-venv)"
        return 0
    fi
    if [ -n "$ROOT" ]; then
        say "note: the venv's scripts name $ROOT$VENV; it only runs from this path"
    fi
    if [ ! -x "$ROOT$VENV/bin/python" ]; then
        "$PYTHON" -m venv "$ROOT$VENV" ||
            die "$PYTHON -m venv failed (on Debian: apt-get install python3-venv)"
        say "created $ROOT$VENV"
    fi
    # Reinstalls from the checkout on every run: this is the upgrade path.
    "$ROOT$VENV/bin/pip" install --quiet --disable-pip-version-check --no-warn-script-location \
        "$SOURCE"
    say "installed friction-estimator from $SOURCE into $ROOT$VENV"
}

install_user() {
    if user_exists; then
        say "user $SVC_USER exists"
        return 0
    fi
    # shellcheck disable=SC2046 # root_opt prints nothing or one word
    host useradd $(root_opt --root=) --system --user-group --no-create-home \
        --home-dir /nonexistent --shell "$NOLOGIN" --comment "friction estimator" "$SVC_USER"
}

install_files() {
    d=$SOURCE/deploy
    put 0644 "$d/$UNIT" "$ROOT$UNIT_DIR/$UNIT"
    NETWORK_CHANGED=no
    CHANGED=no
    for f in $CAN_FILES; do
        put_new 0644 "$d/$f" "$ROOT$NETWORK_DIR/$f"
    done
    if [ "$VCAN" = yes ]; then
        for f in $VCAN_FILES; do
            put_new 0644 "$d/$f" "$ROOT$NETWORK_DIR/$f"
        done
    fi
    NETWORK_CHANGED=$CHANGED
    install -d -m 0755 "$ROOT$CONFIG_DIR"
    put_new 0640 "$d/estimator.toml" "$ROOT$CONFIG"
    # The service reads its configuration through group estimator, also after a reinstall
    # gave the user a new id.
    if [ -n "$ROOT" ] && [ "$HOST" = yes ]; then
        gid=$(awk -F: -v n="$SVC_USER" '$1 == n { print $3 }' "$ROOT/etc/group")
        [ -n "$gid" ] || die "no group $SVC_USER in $ROOT/etc/group"
        host chgrp "$gid" "$ROOT$CONFIG"
    else
        host chgrp "$SVC_USER" "$ROOT$CONFIG"
    fi
}

check_config() {
    if [ -x "$ROOT$VENV/bin/estimator-svc" ]; then
        svc=$ROOT$VENV/bin/estimator-svc
    elif svc=$(command -v estimator-svc); then
        say "no venv: checking with $svc"
    else
        say "warning: no estimator-svc to check $ROOT$CONFIG with"
        return 0
    fi
    # check-config builds the estimator, and with it compiles its kernels (the observer's period
    # and the joint filter's):
    # into the unit's cache directory (NUMBA_CACHE_DIR there too), so that the service's first
    # start loads them instead of compiling. systemd gives the directory to the service's
    # user when it starts (CacheDirectory=).
    install -d -m 0750 "$ROOT$CACHE_DIR"
    NUMBA_CACHE_DIR="$ROOT$CACHE_DIR" "$svc" check-config "$ROOT$CONFIG" ||
        die "$ROOT$CONFIG does not pass check-config: fix it before starting the service"
}

networkd_enabled() {
    [ "$HOST" = yes ] && [ -z "$ROOT" ] && systemctl -q is-enabled systemd-networkd.service 2>/dev/null
}

networkd_active() {
    [ "$HOST" = yes ] && [ -z "$ROOT" ] && systemctl -q is-active systemd-networkd.service 2>/dev/null
}

install_systemd() {
    if [ -z "$ROOT" ]; then
        host systemctl daemon-reload
    fi
    if [ "$NETWORK_CHANGED" = yes ] && networkd_active; then
        host networkctl reload
    fi
    if [ "$ENABLE" = yes ]; then
        if ! networkd_enabled; then
            # shellcheck disable=SC2046
            host systemctl $(root_opt --root=) enable systemd-networkd.service
            # networkd manages only the CAN links here, which never count as online: its
            # wait-online unit would hold network-online.target for two minutes at boot.
            # shellcheck disable=SC2046
            host systemctl $(root_opt --root=) disable systemd-networkd-wait-online.service
        fi
        # shellcheck disable=SC2046
        host systemctl $(root_opt --root=) enable "$UNIT"
    fi
    if [ "$START" = yes ] && [ -z "$ROOT" ]; then
        if ! networkd_active; then
            host systemctl start systemd-networkd.service
        fi
        host systemctl restart "$UNIT"
    elif [ "$HOST" = yes ] && [ -z "$ROOT" ] && systemctl -q is-active "$UNIT" 2>/dev/null; then
        say "note: $UNIT still runs the old code: systemctl restart $UNIT (or --start)"
    fi
    if [ "$HOST" = yes ] && [ -z "$ROOT" ] && ! networkd_enabled; then
        say "note: systemd-networkd is not enabled, so nothing brings can0 up (--enable does)"
    fi
}

do_install() {
    install_venv
    install_user
    install_files
    check_config
    install_systemd
    say "done"
}

do_uninstall() {
    d=$SOURCE/deploy
    if [ -z "$ROOT" ]; then
        host systemctl disable --now "$UNIT" || say "warning: could not stop and disable $UNIT"
    elif [ -e "$ROOT$UNIT_DIR/multi-user.target.wants/$UNIT" ]; then
        # shellcheck disable=SC2046
        host systemctl $(root_opt --root=) disable "$UNIT"
    fi
    remove "$ROOT$UNIT_DIR/$UNIT"
    for f in $CAN_FILES $VCAN_FILES; do
        dest=$ROOT$NETWORK_DIR/$f
        if [ ! -e "$dest" ]; then
            continue
        fi
        if [ "$PURGE" = yes ] || cmp -s "$d/$f" "$dest"; then
            remove "$dest"
        else
            say "kept $dest (changed; --purge removes it)"
        fi
    done
    remove "$ROOT$PREFIX"
    remove "$ROOT$CACHE_DIR"
    if user_exists; then
        # shellcheck disable=SC2046
        host userdel $(root_opt --root=) "$SVC_USER"
    fi
    if [ "$PURGE" = yes ]; then
        remove "$ROOT$UNIT_DIR/$UNIT.d"
        remove "$ROOT$CONFIG_DIR"
        remove "$ROOT$LOG_DIR"
        remove "$ROOT$STATE_DIR"
    else
        for kept in "$ROOT$CONFIG_DIR" "$ROOT$LOG_DIR" "$ROOT$STATE_DIR"; do
            if [ -e "$kept" ]; then
                say "kept $kept (--purge removes it)"
            fi
        done
    fi
    if [ -z "$ROOT" ]; then
        host systemctl daemon-reload
        if networkd_active; then
            host networkctl reload
        fi
    fi
    say "done"
}

parse_args "$@"
if [ "$ACTION" = install ]; then
    do_install
else
    do_uninstall
fi
