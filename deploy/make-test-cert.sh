#!/usr/bin/env bash
# A test CA and a server certificate signed by it, for trying TLS (`crl learner --tls-cert
# --tls-key`, clients `--tls-ca`). Not for production: the keys are unencrypted and the names
# are the local ones.
#
#   deploy/make-test-cert.sh DIR [NAME...]
#
# writes DIR/ca.pem (give it to clients), DIR/server.pem and DIR/server.key (give them to the
# server). The certificate is valid for localhost, 127.0.0.1, the compose service name
# `learner`, and every extra NAME given (DNS names, or IP addresses).
set -euo pipefail
dir=${1:?usage: make-test-cert.sh DIR [NAME...]}
shift || true
mkdir -p "$dir"
sans="DNS:localhost,DNS:learner,IP:127.0.0.1"
for n in "$@"; do
  if [[ $n =~ ^[0-9.]+$ || $n == *:* ]]; then sans="$sans,IP:$n"; else sans="$sans,DNS:$n"; fi
done
openssl req -x509 -newkey rsa:2048 -nodes -days 30 -subj "/CN=continuum-rl test CA" \
  -keyout "$dir/ca.key" -out "$dir/ca.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=localhost" \
  -keyout "$dir/server.key" -out "$dir/server.csr" 2>/dev/null
ext=$(mktemp)
trap 'rm -f "$ext"' EXIT
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n' "$sans" >"$ext"
openssl x509 -req -in "$dir/server.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" -CAcreateserial \
  -days 30 -extfile "$ext" -out "$dir/server.pem" 2>/dev/null
rm -f "$dir/server.csr" "$dir/ca.srl"
echo "$dir/ca.pem $dir/server.pem $dir/server.key"
