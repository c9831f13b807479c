#!/bin/sh
# make-certs.sh: a site CA and one certificate per node for Zenoh TLS / mutual TLS (openssl only).
#
#   deploy/tls/make-certs.sh [-d DIR] [-ca CADIR] [-days N] NODE[=SAN,...] ...
#
#   -d DIR    where the node files go (default /etc/coop/tls)
#   -ca CADIR where the site CA is made once and reused (default DIR/ca, mode 0700): its key signs every
#             certificate of the site, so it stays in a directory of its own that no daemon can read,
#             ideally on an offline machine; only ca.crt is copied to DIR
#   -days N   validity of the node certificates (default 825)
#   NODE      the node's name: its certificate's common name, which is its identity in the ACL
#             (router-acl.json5). SAN is the subjectAltName list, default DNS:NODE; a router's must hold
#             every name or address clients dial, e.g. router-a=DNS:router-a.coop.lan,IP:10.0.0.2
#
# Writes CADIR/ca.crt and CADIR/ca.key (if absent) and copies ca.crt to DIR, then DIR/NODE.key (EC P-256,
# PKCS#8) and DIR/NODE.crt (signed by the CA, usable as TLS server and client). Keys are created mode
# 0600. On each node install only its own key and certificate and ca.crt, e.g.
# `install -o root -g coop -m 0640 cam1.key cam1.crt ca.crt /etc/coop/tls/`; never ca.key.
set -eu

dir=/etc/coop/tls
cadir=
days=825
usage() { sed -n '2,18p' "$0" >&2; exit 2; }

while [ $# -gt 0 ]; do
    case "$1" in
        -d) [ $# -ge 2 ] || usage; dir=$2; shift 2 ;;
        -ca) [ $# -ge 2 ] || usage; cadir=$2; shift 2 ;;
        -days) [ $# -ge 2 ] || usage; days=$2; shift 2 ;;
        -h|--help) usage ;;
        -*) echo "make-certs.sh: unknown option $1" >&2; usage ;;
        *) break ;;
    esac
done
[ $# -ge 1 ] || usage
command -v openssl >/dev/null || { echo "make-certs.sh: openssl not found" >&2; exit 1; }

umask 077
[ -n "$cadir" ] || cadir=$dir/ca
mkdir -p "$dir" "$cadir"
chmod 0700 "$cadir"

if [ ! -f "$cadir/ca.key" ] || [ ! -f "$cadir/ca.crt" ]; then
    openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
        -keyout "$cadir/ca.key" -out "$cadir/ca.crt" -days 3650 -subj "/CN=coop site CA" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
    echo "CA: $cadir/ca.crt (its key $cadir/ca.key: keep it there)"
fi
cp "$cadir/ca.crt" "$dir/ca.crt"
chmod 0644 "$dir/ca.crt"

for spec in "$@"; do
    name=${spec%%=*}
    if [ "$name" = "$spec" ]; then san="DNS:$name"; else san=${spec#*=}; fi
    case "$name" in
        ''|*[!A-Za-z0-9_.-]*) echo "make-certs.sh: node name '$name' must be [A-Za-z0-9_.-]+" >&2; exit 2 ;;
    esac
    ext=$(mktemp)
    csr=$(mktemp)
    printf '%s\n' \
        "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature" \
        "extendedKeyUsage=serverAuth,clientAuth" \
        "subjectAltName=$san" > "$ext"
    openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
        -keyout "$dir/$name.key" -out "$csr" -subj "/CN=$name" 2>/dev/null
    openssl x509 -req -in "$csr" -CA "$cadir/ca.crt" -CAkey "$cadir/ca.key" -CAcreateserial \
        -out "$dir/$name.crt" -days "$days" -extfile "$ext" 2>/dev/null
    rm -f "$ext" "$csr"
    chmod 0644 "$dir/$name.crt"
    echo "$name: $dir/$name.crt ($san)"
done
