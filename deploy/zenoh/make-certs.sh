#!/usr/bin/env bash
# A certificate authority and one certificate per Zenoh identity for nldamp's router (mTLS).
#
#   deploy/zenoh/make-certs.sh DIR ROUTER_HOST NAME...
#
# DIR/ca.pem, DIR/ca.key: the CA every node trusts (keep ca.key off the robots).
# DIR/router.pem, DIR/router.key: the router's, valid for ROUTER_HOST, localhost and 127.0.0.1.
# DIR/NAME.pem, DIR/NAME.key: one per NAME, its common name = NAME: the subject that
# deploy/zenoh/router.json5's access control matches (robot.nldamp, sim.nldamp, monitor.nldamp,
# operator.nldamp; add your own there). ECDSA P-256, valid 825 days. Needs openssl.
set -euo pipefail
if [ $# -lt 3 ]; then
  echo "usage: $0 DIR ROUTER_HOST NAME..." >&2
  exit 2
fi
dir=$1 host=$2
shift 2
for name in "$@"; do
  case $name in
    ca | router | *[!A-Za-z0-9._-]*) echo "$0: $name is not a usable identity (ca and router are taken)" >&2; exit 2 ;;
  esac
done
mkdir -p "$dir"
umask 077
if [ ! -f "$dir/ca.pem" ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 825 \
    -subj "/CN=nldamp zenoh CA" -keyout "$dir/ca.key" -out "$dir/ca.pem" 2>/dev/null
fi
issue() {  # name, subjectAltName
  local name=$1 san=$2 ext
  ext=$(mktemp)
  printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\n' "$san" >"$ext"
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$name" \
    -keyout "$dir/$3.key" -out "$dir/$3.csr" 2>/dev/null
  openssl x509 -req -in "$dir/$3.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial -days 825 \
    -extfile "$ext" -out "$dir/$3.pem" 2>/dev/null
  rm -f "$dir/$3.csr" "$ext"
}
issue "$host" "DNS:$host,DNS:localhost,IP:127.0.0.1" router
for name in "$@"; do
  issue "$name" "DNS:$name" "$name"
done
chmod 644 "$dir"/*.pem
echo "certificates in $dir: ca.pem router.pem $(printf '%s.pem ' "$@")"
