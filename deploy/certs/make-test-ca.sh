#!/usr/bin/env bash
# make-test-ca.sh: a TEST certificate authority and one certificate per m2r role, for mutual TLS.
#
#   deploy/certs/make-test-ca.sh [-s STATIONS] [-r ROUTER_HOST]... [-d DAYS] OUT_DIR
#   deploy/certs/make-test-ca.sh -n NAME [-n NAME]... [-d DAYS] OUT_DIR
#
# The first form writes into OUT_DIR (created; it must not already hold a ca.pem):
#   ca.pem, ca-key.pem                  the test CA (keep ca-key.pem off every fleet machine)
#   <name>.pem, <name>-key.pem          for router, ingest, trainer, robot-1, dashboard, station-1..STATIONS
# The second issues only the named certificates (e.g. -n station-3) with the CA already in OUT_DIR.
#
# Every certificate's subject common name (CN) is <name>: the router's access-control list
# (deploy/zenoh/router.json5, `cert_common_names`) gives each CN its role, so the CN *is* the identity.
# Every certificate carries subjectAltName DNS:localhost, IP:127.0.0.1 and DNS:<name>; the router's also
# every -r ROUTER_HOST (a DNS name or an IPv4/IPv6 address), which clients verify on connect.
# Keys are ECDSA P-256 in PKCS#8 PEM, mode 0600. Certificates are valid for DAYS days (default 365).
#
# This is a test CA for trying a deployment and for the tests. Production uses its own CA (the lab's
# PKI or an offline CA), issues the same common names, and never ships a CA key to a fleet machine.
set -euo pipefail

usage() {
    sed -n '4,5p' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
}

stations=2
days=365
router_hosts=()
names=()
while getopts "s:r:d:n:h" opt; do
    case "$opt" in
        s) stations=$OPTARG ;;
        n) names+=("$OPTARG") ;;
        r) router_hosts+=("$OPTARG") ;;
        d) days=$OPTARG ;;
        *) usage ;;
    esac
done
shift $((OPTIND - 1))
[ $# -eq 1 ] || usage
out=$1
case "$stations" in '' | *[!0-9]*) echo "make-test-ca.sh: -s wants a number, got '$stations'" >&2; exit 2 ;; esac
case "$days" in '' | *[!0-9]*) echo "make-test-ca.sh: -d wants a number, got '$days'" >&2; exit 2 ;; esac
command -v openssl >/dev/null || { echo "make-test-ca.sh: openssl is not installed" >&2; exit 1; }
for name in "${names[@]}"; do
    [[ $name =~ ^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$ ]] || {
        echo "make-test-ca.sh: '$name' is not a valid name (letters, digits, _ . -)" >&2
        exit 2
    }
    if [ -e "$out/$name.pem" ]; then
        echo "make-test-ca.sh: $out/$name.pem exists; refusing to replace it" >&2
        exit 1
    fi
done
if [ ${#names[@]} -gt 0 ]; then
    [ -e "$out/ca.pem" ] && [ -e "$out/ca-key.pem" ] || {
        echo "make-test-ca.sh: -n needs the CA in $out (ca.pem and ca-key.pem)" >&2
        exit 1
    }
elif [ -e "$out/ca.pem" ]; then
    echo "make-test-ca.sh: $out/ca.pem exists; refusing to replace a CA (use a new directory, or -n NAME)" >&2
    exit 1
fi

umask 077
mkdir -p "$out"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

new_key() {  # new_key FILE: an ECDSA P-256 private key, PKCS#8 PEM
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

san_entry() {  # san_entry HOST: "IP:..." for an address, "DNS:..." for a name
    if [[ $1 =~ ^[0-9.]+$ || $1 == *:* ]]; then echo "IP:$1"; else echo "DNS:$1"; fi
}

new_ca() {  # the CA: self-signed, may sign leaf certificates only (pathlen 0)
    new_key "$out/ca-key.pem"
    openssl req -new -x509 -key "$out/ca-key.pem" -sha256 -days "$days" -subj "/O=m2r/CN=m2r test CA" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -addext "subjectKeyIdentifier=hash" \
    -out "$out/ca.pem"
}

issue() {  # issue NAME [EXTRA_HOST...]: NAME.pem signed by the CA, CN=NAME, for TLS server and client use
    local name=$1
    shift
    local san="DNS:localhost,IP:127.0.0.1,DNS:$name" host
    for host in "$@"; do san="$san,$(san_entry "$host")"; done
    new_key "$out/$name-key.pem"
    openssl req -new -key "$out/$name-key.pem" -subj "/O=m2r/CN=$name" -out "$work/$name.csr"
    cat >"$work/$name.ext" <<EOF
basicConstraints = critical,CA:FALSE
keyUsage = critical,digitalSignature
extendedKeyUsage = serverAuth,clientAuth
subjectAltName = $san
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
EOF
    openssl x509 -req -in "$work/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" -CAcreateserial \
        -CAserial "$work/ca.srl" -sha256 -days "$days" -extfile "$work/$name.ext" -out "$out/$name.pem" \
        2>/dev/null
    echo "$out/$name.pem  CN=$name  $san"
}

if [ ${#names[@]} -gt 0 ]; then
    for name in "${names[@]}"; do issue "$name" "${router_hosts[@]}"; done
else
    new_ca
    issue router "${router_hosts[@]}"
    for name in ingest trainer robot-1 dashboard; do issue "$name"; done
    for i in $(seq 1 "$stations"); do issue "station-$i"; done
fi
chmod 0644 "$out"/*.pem
chmod 0600 "$out"/*-key.pem
echo "test CA in $out/ca.pem (its key $out/ca-key.pem stays on this machine)"
