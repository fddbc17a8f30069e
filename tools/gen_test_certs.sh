#!/usr/bin/env bash
# Generate TEST certificates for the secure Zenoh profile (docs/protocol.md, "Security").
#   tools/gen_test_certs.sh DIR
# Writes into DIR: ca.pem/ca-key.pem, and for each identity (router, bridge, operator,
# operator2, observer) <name>.pem + <name>-key.pem (CN=<name>; the router's cert also names localhost and
# 127.0.0.1), plus credentials.txt (user:password lines for the router's usrpwd dictionary).
# Test material only: keys are unencrypted and passwords are fixed. Real deployments use their
# own CA and secrets.
set -euo pipefail
dir=${1:?usage: gen_test_certs.sh DIR}
mkdir -p "$dir"
cd "$dir"
days=30
openssl req -x509 -newkey rsa:2048 -nodes -keyout ca-key.pem -out ca.pem -days "$days" \
  -subj "/CN=wheelie-test-ca" -addext "basicConstraints=critical,CA:TRUE" \
  -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
for name in router bridge operator operator2 observer; do
  openssl req -newkey rsa:2048 -nodes -keyout "$name-key.pem" -out "$name.csr" \
    -subj "/CN=$name" 2>/dev/null
  {
    echo "basicConstraints=CA:FALSE"
    echo "keyUsage=critical,digitalSignature,keyEncipherment"
    echo "extendedKeyUsage=serverAuth,clientAuth"
    echo "subjectAltName=DNS:$name,DNS:localhost,IP:127.0.0.1"
  } > "$name.ext"
  openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial \
    -out "$name.pem" -days "$days" -extfile "$name.ext" 2>/dev/null
  rm -f "$name.csr" "$name.ext"
done
cat > credentials.txt <<CREDS
bridge:bridge-test-password
operator:operator-test-password
operator2:operator2-test-password
observer:observer-test-password
CREDS
rm -f ca.srl
echo "test certificates in $(pwd)"
