#!/usr/bin/env bash
# Make a THROW-AWAY certificate authority and a server certificate for testing Flower over TLS.
#
#   scripts/make_test_certs.sh DIR [HOST ...]
#
# Writes into DIR (created if needed):
#   ca.key  ca.crt           the test CA (give ca.crt to every SuperNode: --root-certificates DIR/ca.crt)
#   server.key  server.pem   the SuperLink's key and CA-signed certificate
#                            (flower-superlink --ssl-ca-certfile DIR/ca.crt --ssl-certfile DIR/server.pem
#                                              --ssl-keyfile DIR/server.key)
# The server certificate's subjectAltName lists 127.0.0.1, ::1 and localhost, plus every extra HOST
# given (an IP address or a DNS name), so the same files work for a SuperLink on another machine.
# Keys are unencrypted and valid for 2 days: for tests and local trials only, never for production.
set -euo pipefail

if [ $# -lt 1 ] || [ "$1" = "-h" ] || [ "$1" = "--help" ]; then
  sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'
  [ $# -ge 1 ] && exit 0 || exit 2
fi
command -v openssl >/dev/null || { echo "error: openssl is not installed; install it (e.g. apt-get install openssl)" >&2; exit 1; }

dir=$1
shift
mkdir -p "$dir"
umask 077

san="IP:127.0.0.1,IP:::1,DNS:localhost"
for host in "$@"; do
  if [[ $host =~ ^[0-9.]+$ || $host == *:* ]]; then san="$san,IP:$host"; else san="$san,DNS:$host"; fi
done

tmp=$(mktemp -d "$dir/.certs.XXXXXX")
trap 'rm -rf "$tmp"' EXIT

openssl req -x509 -newkey rsa:2048 -nodes -sha256 -days 2 \
  -subj "/CN=fdrl throw-away test CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -keyout "$tmp/ca.key" -out "$tmp/ca.crt" 2>/dev/null

openssl req -newkey rsa:2048 -nodes -sha256 -subj "/CN=localhost" \
  -keyout "$tmp/server.key" -out "$tmp/server.csr" 2>/dev/null

printf '%s\n' "basicConstraints=CA:FALSE" "keyUsage=critical,digitalSignature,keyEncipherment" \
  "extendedKeyUsage=serverAuth" "subjectAltName=$san" > "$tmp/server.ext"
openssl x509 -req -sha256 -days 2 -in "$tmp/server.csr" -CA "$tmp/ca.crt" -CAkey "$tmp/ca.key" \
  -CAcreateserial -extfile "$tmp/server.ext" -out "$tmp/server.pem" 2>/dev/null

openssl verify -CAfile "$tmp/ca.crt" "$tmp/server.pem" >/dev/null
chmod 644 "$tmp/ca.crt" "$tmp/server.pem"
for f in ca.key ca.crt server.key server.pem; do mv -f "$tmp/$f" "$dir/$f"; done
echo "wrote $dir/ca.crt, $dir/ca.key, $dir/server.pem, $dir/server.key (SAN $san)"
