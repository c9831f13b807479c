#!/bin/sh
# install.sh: put coop on this node: the package in a venv, configs, systemd units.
#
#   sudo deploy/install.sh [--destdir DIR] [--python PY] [--system-site-packages] [--offline]
#                          [--pip-args "ARGS"] [--no-systemctl]
#
#   --destdir DIR           stage everything under DIR instead of / (DESTDIR=DIR works too): no user is
#                           created, nothing is chowned, systemctl is not called. The staged venv runs in
#                           place (its scripts name DIR/opt/coop/venv); venvs are not relocatable.
#   --python PY             the interpreter for the venv (default python3; must be 3.11 or newer)
#   --system-site-packages  let the venv see PY's packages (e.g. a vendor build of torch on the node)
#   --offline               no package index: build the wheel with PY's own setuptools and install
#                           it without dependencies (they must be visible: --system-site-packages)
#   --pip-args "ARGS"       more arguments for the pip install of the package (e.g. an --index-url)
#   --no-systemctl          do not run `systemctl daemon-reload`
#
# Installs (under DIR when staging):
#   /opt/coop/venv                       the package and its console scripts (coop, coop-agent, coop-ego)
#   /opt/coop/share/doc/coop/README.md   operations guide (deploy/README.md)
#   /opt/coop/share/coop/make-certs.sh   site CA and node certificates for TLS / mTLS
#   /etc/coop/                           ego.yaml, agent-<camera>.yaml, demo_scenario.yaml (root:coop 0640)
#   /etc/coop/zenoh/                     the Zenoh JSON5 configs of deploy/zenoh
#   /etc/coop/tls/                       empty, for the node's certificates (root:coop 0750)
#   /etc/systemd/system/                 coop-agent@.service, coop-ego.service, coop-router.service
# An existing config that differs from the shipped one is kept; the new one goes beside it as
# <name>.dist. Units are always replaced: local changes belong in drop-ins (systemctl edit <unit>).
# /var/lib/coop (pose registry, recordings) is made by systemd (StateDirectory=) at first start.
set -eu

src=$(cd "$(dirname "$0")/.." && pwd)
destdir=${DESTDIR:-}
python=python3
site_packages=
offline=
pip_args=
systemctl=yes

usage() { sed -n '2,17p' "$0" >&2; exit 2; }
while [ $# -gt 0 ]; do
    case "$1" in
        --destdir) [ $# -ge 2 ] || usage; destdir=$2; shift 2 ;;
        --python) [ $# -ge 2 ] || usage; python=$2; shift 2 ;;
        --system-site-packages) site_packages=--system-site-packages; shift ;;
        --offline) offline=yes; shift ;;
        --pip-args) [ $# -ge 2 ] || usage; pip_args=$2; shift 2 ;;
        --no-systemctl) systemctl=; shift ;;
        -h|--help) usage ;;
        *) echo "install.sh: unknown argument $1" >&2; usage ;;
    esac
done

if [ -n "$destdir" ]; then
    mkdir -p "$destdir"
    destdir=$(cd "$destdir" && pwd)
    systemctl=
elif [ "$(id -u)" -ne 0 ]; then
    echo "install.sh: run as root (or stage with --destdir DIR)" >&2
    exit 1
fi
"$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || {
    echo "install.sh: $python is older than Python 3.11" >&2; exit 1; }

opt=$destdir/opt/coop
etc=$destdir/etc/coop
units=$destdir/etc/systemd/system
say() { echo "install.sh: $*"; }

# 1. The service user: no login, no home of its own beyond the state directory.
if [ -z "$destdir" ]; then
    if ! getent passwd coop >/dev/null; then
        useradd --system --user-group --home-dir /var/lib/coop --no-create-home \
            --shell /usr/sbin/nologin --comment "coop daemons" coop
        say "created system user coop"
    fi
else
    say "staging under $destdir: no user, no chown, no systemctl"
fi

# 2. The package, built from a copy so the checkout gets no build/ or egg-info (and no root-owned files).
build=$(mktemp -d)
trap 'rm -rf "$build"' EXIT
(cd "$src" && tar -cf - --exclude=__pycache__ --exclude='*.egg-info' --exclude=build \
    pyproject.toml README.md agent ego shared configs) | (mkdir -p "$build/src" && cd "$build/src" && tar -xf -)
if [ ! -x "$opt/venv/bin/python" ]; then
    # shellcheck disable=SC2086  # $site_packages is empty or one flag
    "$python" -m venv $site_packages "$opt/venv"
fi
if [ -n "$offline" ]; then
    "$python" -m pip wheel --quiet --no-deps --no-build-isolation --no-index -w "$build/wheel" "$build/src"
    # shellcheck disable=SC2086  # word splitting of the user's pip arguments is wanted
    "$opt/venv/bin/python" -m pip install --quiet --force-reinstall --no-deps --no-index $pip_args "$build"/wheel/*.whl
else
    "$opt/venv/bin/python" -m pip wheel --quiet --no-deps -w "$build/wheel" "$build/src"
    # shellcheck disable=SC2086
    "$opt/venv/bin/python" -m pip install --quiet $pip_args "$build"/wheel/*.whl
    # Same version number, new code: replace the package itself without touching its dependencies.
    "$opt/venv/bin/python" -m pip install --quiet --force-reinstall --no-deps "$build"/wheel/*.whl
fi
say "package installed in $opt/venv"

install -d -m 0755 "$opt/share/doc/coop" "$opt/share/coop"
install -m 0644 "$src/deploy/README.md" "$opt/share/doc/coop/README.md"
install -m 0755 "$src/deploy/tls/make-certs.sh" "$opt/share/coop/make-certs.sh"

# 3. Configs: readable by the coop group, never overwritten.
install -d -m 0750 "$etc" "$etc/zenoh" "$etc/tls"
put_config() {  # put_config SRC DEST
    if [ -e "$2" ] && ! cmp -s "$1" "$2"; then
        install -m 0640 "$1" "$2.dist"
        say "kept $2 (yours differs); shipped version in $2.dist"
    else
        install -m 0640 "$1" "$2"
    fi
}
for f in "$src"/deploy/config/*.yaml; do put_config "$f" "$etc/$(basename "$f")"; done
put_config "$src/configs/demo_scenario.yaml" "$etc/demo_scenario.yaml"
for f in "$src"/deploy/zenoh/*.json5; do put_config "$f" "$etc/zenoh/$(basename "$f")"; done
if [ -z "$destdir" ]; then
    chown -R root:coop "$etc"
fi
say "configs in $etc"

# 4. Units.
install -d -m 0755 "$units"
for f in "$src"/deploy/systemd/*.service; do install -m 0644 "$f" "$units/$(basename "$f")"; done
say "units in $units"
if [ -n "$systemctl" ] && [ -d /run/systemd/system ]; then
    systemctl daemon-reload
    say "systemd reloaded; start with: systemctl enable --now coop-ego coop-agent@cam1 coop-agent@cam2"
elif [ -n "$systemctl" ]; then
    say "systemd is not running here: skipped daemon-reload"
fi
