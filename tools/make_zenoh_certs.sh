#!/usr/bin/env bash
# Throwaway certificates for the service's TLS Zenoh endpoint (config/zenoh-secure.toml).
#
#     tools/make_zenoh_certs.sh DIR [CLIENT_CN ...]
#
# Writes into DIR (created if needed, files replaced):
#   ca.pem, ca.key                    a new certificate authority (CN "estimator-svc test CA")
#   service.pem, service.key          the service: CN "estimator-svc", SAN IP:127.0.0.1 and
#                                     DNS:localhost, serverAuth + clientAuth
#   <cn>.pem, <cn>.key                one client certificate per CLIENT_CN (default: one,
#                                     "estimator-reader"), clientAuth; the CN is what the
#                                     ACL's `cert_common_names` matches
#
# Keys are ECDSA P-256 in PKCS#8 PEM, mode 0600; certificates are valid for DAYS days
# (environment, default 30). For tests and trials only: a real deployment issues its
# certificates from its own PKI and keeps the CA key off the vehicle.
set -euo pipefail

usage() { sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; }
if [[ $# -lt 1 ]]; then usage >&2; exit 2; fi
if [[ "$1" == -h || "$1" == --help ]]; then usage; exit 0; fi
dir=$1
shift
clients=("$@")
[[ ${#clients[@]} -gt 0 ]] || clients=(estimator-reader)
days=${DAYS:-30}
command -v openssl >/dev/null || { echo "make_zenoh_certs: openssl not found" >&2; exit 1; }

mkdir -p "$dir"
umask 077
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }

# CA
key "$dir/ca.key"
openssl req -x509 -new -key "$dir/ca.key" -sha256 -days "$days" -subj "/CN=estimator-svc test CA" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -addext "subjectKeyIdentifier=hash" \
    -out "$dir/ca.pem"

# leaf NAME CN EXTENSIONS: a certificate signed by the CA
leaf() {
    local name=$1 cn=$2 ext=$3
    key "$dir/$name.key"
    openssl req -new -key "$dir/$name.key" -subj "/CN=$cn" -out "$tmp/$name.csr"
    printf '%b' "$ext" >"$tmp/$name.ext"
    openssl x509 -req -in "$tmp/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
        -CAcreateserial -CAserial "$tmp/ca.srl" -sha256 -days "$days" \
        -extfile "$tmp/$name.ext" -out "$dir/$name.pem" 2>/dev/null
}

common='basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n'
common+='authorityKeyIdentifier=keyid\nsubjectKeyIdentifier=hash\n'
leaf service estimator-svc \
    "${common}extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n"
for cn in "${clients[@]}"; do
    [[ $cn =~ ^[A-Za-z0-9._-]+$ && $cn != ca && $cn != service ]] ||
        { echo "make_zenoh_certs: bad client CN '$cn'" >&2; exit 2; }
    leaf "$cn" "$cn" "${common}extendedKeyUsage=clientAuth\nsubjectAltName=DNS:$cn\n"
done
chmod 0644 "$dir"/*.pem
for name in service "${clients[@]}"; do
    openssl verify -CAfile "$dir/ca.pem" "$dir/$name.pem" >/dev/null
done
echo "make_zenoh_certs: CA, service and ${clients[*]} in $dir (valid $days days)"
