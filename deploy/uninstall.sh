#!/bin/sh
# uninstall.sh: remove what install.sh put in place.
#
#   sudo deploy/uninstall.sh [--destdir DIR] [--purge] [--no-systemctl]
#
#   --destdir DIR   act on a staged install under DIR (DESTDIR=DIR works too); no systemctl, no userdel
#   --purge         also delete /etc/coop (configs, certificates), /var/lib/coop (pose registry and
#                   recordings) and the coop user
#   --no-systemctl  do not stop/disable units or reload systemd
#
# Without --purge the configs, certificates, pose registry and recordings stay where they are.
set -eu

destdir=${DESTDIR:-}
purge=
systemctl=yes
usage() { sed -n '2,11p' "$0" >&2; exit 2; }
while [ $# -gt 0 ]; do
    case "$1" in
        --destdir) [ $# -ge 2 ] || usage; destdir=$2; shift 2 ;;
        --purge) purge=yes; shift ;;
        --no-systemctl) systemctl=; shift ;;
        -h|--help) usage ;;
        *) echo "uninstall.sh: unknown argument $1" >&2; usage ;;
    esac
done
if [ -n "$destdir" ]; then
    destdir=$(cd "$destdir" && pwd)
    systemctl=
elif [ "$(id -u)" -ne 0 ]; then
    echo "uninstall.sh: run as root (or --destdir DIR)" >&2
    exit 1
fi
if [ -n "$systemctl" ] && [ ! -d /run/systemd/system ]; then
    systemctl=
fi
say() { echo "uninstall.sh: $*"; }
units=$destdir/etc/systemd/system

# 1. Stop every coop unit, template instances included, then drop the units and their enablement links.
if [ -n "$systemctl" ]; then
    systemctl stop 'coop-agent@*.service' coop-ego.service coop-router.service || true
    systemctl disable coop-ego.service coop-router.service >/dev/null 2>&1 || true
fi
for link in "$units"/*.wants/coop-agent@*.service "$units"/*.wants/coop-ego.service \
            "$units"/*.wants/coop-router.service; do
    if [ -L "$link" ]; then rm -f "$link"; fi
done
for unit in coop-agent@.service coop-ego.service coop-router.service; do
    rm -f "$units/$unit"
    # Drop-ins (systemctl edit) belong to the units they change.
    rm -rf "$units/$unit.d"
done
if [ -n "$systemctl" ]; then
    systemctl daemon-reload
    systemctl reset-failed 'coop-*' >/dev/null 2>&1 || true
fi
say "units removed"

# 2. The package.
rm -rf "$destdir/opt/coop"
say "removed $destdir/opt/coop"

# 3. Data, only when asked.
if [ -n "$purge" ]; then
    rm -rf "$destdir/etc/coop" "$destdir/var/lib/coop"
    if [ -z "$destdir" ] && getent passwd coop >/dev/null; then
        userdel coop
    fi
    say "purged $destdir/etc/coop, $destdir/var/lib/coop and the coop user"
else
    say "kept $destdir/etc/coop and $destdir/var/lib/coop (use --purge to delete them)"
fi
