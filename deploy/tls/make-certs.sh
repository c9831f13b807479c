#!/bin/sh
# make-certs.sh: a site CA and one certificate per node for Zenoh TLS / mutual TLS (openssl only).
#
#   deploy/tls/make-certs.sh [-d DIR] [-days N] NODE[=SAN,...] ...
#
#   -d DIR    where the files go (default /etc/coop/tls); the CA is made there once and reused
#   -days N   validity of the node certificates (default 825)
#   NODE      the node's name: its certificate's common name, which is its identity in the ACL
#             (router-acl.json5). SAN is the subjectAltName list, default DNS:NODE; a router's must hold
#             every name or address clients dial, e.g. router-a=DNS:router-a.coop.lan,IP:10.0.0.2
#
# Writes DIR/ca.crt and DIR/ca.key (if absent), then DIR/NODE.key (EC P-256, PKCS#8) and DIR/NODE.crt
# (signed by the CA, usable as TLS server and client). Keys are created mode 0600: give them to the
# service user with `chown root:coop DIR/*.key; chmod 0640 DIR/*.key`, and keep ca.key off the nodes.
set -eu

dir=/etc/coop/tls
days=825
usage() { sed -n '2,15p' "$0" >&2; exit 2; }

while [ $# -gt 0 ]; do
    case "$1" in
        -d) [ $# -ge 2 ] || usage; dir=$2; shift 2 ;;
        -days) [ $# -ge 2 ] || usage; days=$2; shift 2 ;;
        -h|--help) usage ;;
        -*) echo "make-certs.sh: unknown option $1" >&2; usage ;;
        *) break ;;
    esac
done
[ $# -ge 1 ] || usage
command -v openssl >/dev/null || { echo "make-certs.sh: openssl not found" >&2; exit 1; }

umask 077
mkdir -p "$dir"

if [ ! -f "$dir/ca.key" ] || [ ! -f "$dir/ca.crt" ]; then
    openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
        -keyout "$dir/ca.key" -out "$dir/ca.crt" -days 3650 -subj "/CN=coop site CA" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
    chmod 0644 "$dir/ca.crt"
    echo "CA: $dir/ca.crt"
fi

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
    openssl x509 -req -in "$csr" -CA "$dir/ca.crt" -CAkey "$dir/ca.key" -CAcreateserial \
        -out "$dir/$name.crt" -days "$days" -extfile "$ext" 2>/dev/null
    rm -f "$ext" "$csr"
    chmod 0644 "$dir/$name.crt"
    echo "$name: $dir/$name.crt ($san)"
done
