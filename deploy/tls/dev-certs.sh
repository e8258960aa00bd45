#!/usr/bin/env bash
# A development CA and the certificates a deployment mounts, made with openssl:
#   bash deploy/tls/dev-certs.sh [OUT_DIR] [extra DNS names...]
# writes OUT_DIR (default deploy/tls/dev) with ca.pem/ca.key, server.pem/server.key (for
# the learner, speaker-service and Navigator: DNS names learner, speaker,
# speaker-service, navigator, localhost and any given, IP 127.0.0.1), client.pem/client.key
# (actors and other clients under mutual TLS) and token (a random bearer token).
# For development only: a real deployment takes its certificates from its own CA.
set -euo pipefail
out="${1:-$(dirname "${BASH_SOURCE[0]}")/dev}"
shift || true
days="${ENVDROP_CERT_DAYS:-30}"
mkdir -p "$out"
cd "$out"
umask 077
names="DNS:learner,DNS:speaker,DNS:speaker-service,DNS:navigator,DNS:localhost,IP:127.0.0.1"
for n in "$@"; do names="$names,DNS:$n"; done
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days "$days" \
  -subj "/CN=envdrop development CA" -keyout ca.key -out ca.pem \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
issue() { # name, subject CN, extensions
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$2" \
    -keyout "$1.key" -out "$1.csr" 2>/dev/null
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$days" \
    -out "$1.pem" -extfile <(printf '%s\n' "$3") 2>/dev/null
  rm -f "$1.csr"
}
issue server "envdrop server" "subjectAltName=$names
basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=serverAuth"
issue client "envdrop actor" "subjectAltName=DNS:envdrop-client
basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature
extendedKeyUsage=clientAuth"
rm -f ca.srl
[ -s token ] || openssl rand -hex 32 >token
chmod 644 ca.pem server.pem client.pem
chmod 640 server.key client.key token
echo "dev-certs.sh: wrote $(pwd)/{ca,server,client}.{pem,key} and token (valid $days days)"
