#!/usr/bin/env bash
# The secrets and certificates of a docker-compose.yml deployment (docs/reliability.md
# "Least privilege"), drawn once into DIR (default deploy/secrets, git- and docker-ignored):
#
#   bash deploy/make-certs.sh [DIR]
#
# - ca.crt: a CA made for this deployment; its key signs the three server certificates and
#   is then deleted, so no one can make another certificate it vouches for.
# - learner.crt/key, discriminator.crt/key, redis.crt/key: server certificates whose subject
#   alternative names are the compose service name, localhost and 127.0.0.1 (the containers'
#   own health checks dial the loopback).
# - python -m services.wire.credentials write DIR: a bearer token per caller role (actor,
#   launcher, operator), a Redis password per role, the Redis ACL file (SHA-256 hashes only),
#   the Ray token and Grafana's admin password.
#
# Every file is its owner's only (umask 077). Existing secrets are never overwritten: remove
# DIR to draw new ones. $TEAMHOI_KEY_PREFIX (default teamhoi) is the key prefix the ACL rules name.
set -euo pipefail
cd "$(dirname "$0")/.."
DIR="${1:-deploy/secrets}"
DAYS="${TEAMHOI_CERT_DAYS:-365}"
command -v openssl >/dev/null || { echo "make-certs: openssl missing" >&2; exit 2; }
PY="${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}"
umask 077
mkdir -p "$DIR"
if [ -e "$DIR/ca.crt" ]; then
  echo "make-certs: $DIR already holds certificates (ca.crt); remove $DIR to make new ones" >&2
  exit 1
fi
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT

openssl req -x509 -newkey rsa:2048 -nodes -days "$DAYS" -subj "/CN=TeamHOI deployment CA" \
  -keyout "$WORK/ca.key" -out "$DIR/ca.crt" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
for name in learner discriminator redis; do
  openssl req -newkey rsa:2048 -nodes -subj "/CN=$name" -keyout "$DIR/$name.key" -out "$WORK/$name.csr" 2>/dev/null
  printf 'subjectAltName=DNS:%s,DNS:localhost,IP:127.0.0.1\nbasicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n' \
    "$name" > "$WORK/$name.ext"
  openssl x509 -req -in "$WORK/$name.csr" -CA "$DIR/ca.crt" -CAkey "$WORK/ca.key" -CAcreateserial \
    -CAserial "$WORK/ca.srl" -days "$DAYS" -extfile "$WORK/$name.ext" -out "$DIR/$name.crt" 2>/dev/null
done
PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" "$PY" -m services.wire.credentials write "$DIR" \
  --prefix "${TEAMHOI_KEY_PREFIX:-teamhoi}"
echo "make-certs: CA and server certificates for learner, discriminator, redis in $DIR"
