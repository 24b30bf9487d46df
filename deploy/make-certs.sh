#!/usr/bin/env bash
# Test certificates for the rig's Zenoh TLS / mTLS deployment (deploy/zenoh/*.json5).
#
#   deploy/make-certs.sh OUTDIR [--san IP_OR_DNS]... [NAME]...
#
# Makes a CA (OUTDIR/ca.pem, ca.key), a router certificate (router.pem, router.key) valid for
# localhost, 127.0.0.1 and every --san, and one client certificate per NAME (NAME.pem, NAME.key,
# common name NAME: the subject the router's access control matches, see deploy/zenoh/router.json5).
# Default names: vehicle controller ground foreign. Keys are EC P-256; certificates last 30 days.
# For test rigs only: a real deployment keeps the CA key offline.
set -euo pipefail
if [ $# -lt 1 ] || [ "$1" = "-h" ] || [ "$1" = "--help" ]; then
  sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; exit 2
fi
out=$1; shift
sans=("DNS:localhost" "IP:127.0.0.1")
names=()
while [ $# -gt 0 ]; do
  case "$1" in
    --san) shift; case "$1" in *[!0-9.]*) sans+=("DNS:$1");; *) sans+=("IP:$1");; esac ;;
    *) names+=("$1") ;;
  esac
  shift
done
[ ${#names[@]} -gt 0 ] || names=(vehicle controller ground foreign)
command -v openssl >/dev/null || { echo "make-certs.sh: openssl not found" >&2; exit 1; }
mkdir -p "$out"
cd "$out"
umask 077
key() { openssl ecparam -name prime256v1 -genkey -noout 2>/dev/null | openssl pkcs8 -topk8 -nocrypt -out "$1"; }

key ca.key
openssl req -x509 -new -key ca.key -sha256 -days 30 -subj "/CN=flowdeck-rig test CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" -out ca.pem

sign() {  # NAME EXT_FILE
  key "$1.key"
  openssl req -new -key "$1.key" -subj "/CN=$1" -out "$1.csr"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days 30 -sha256 \
    -extfile "$2" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr"
}
san=$(IFS=,; echo "${sans[*]}")
printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=%s\n' \
  "$san" > router.ext
sign router router.ext
for n in "${names[@]}"; do
  printf 'basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=clientAuth\nsubjectAltName=DNS:%s\n' \
    "$n" > "$n.ext"
  sign "$n" "$n.ext"
done
rm -f ./*.ext ca.srl
chmod 644 ./*.pem
echo "certificates in $out: ca.pem router.pem ${names[*]/%/.pem}"
