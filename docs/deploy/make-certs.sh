#!/usr/bin/env bash
# A private CA and one certificate per process, for gammapilot over Zenoh TLS with mutual
# authentication (docs/service.md, "Deployment: TLS, mTLS and access control").
#   docs/deploy/make-certs.sh OUT_DIR [NAME ...]   (default names: service harness metrics router)
# writes OUT_DIR/ca.pem (give it to every process), OUT_DIR/ca.key (keep it offline), and
# OUT_DIR/NAME.pem + NAME.key per name: P-256 keys (PKCS#8), CN=NAME (the name the access
# control matches), valid for server and client use. The subjectAltNames are NAME, localhost
# and 127.0.0.1; add your hosts' names or addresses with SAN="DNS:host.example,IP:10.0.0.5".
set -euo pipefail
out=${1:?usage: make-certs.sh OUT_DIR [NAME ...]}
shift
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(service harness metrics router)
days=${DAYS:-365}
mkdir -p "$out"
if [ ! -f "$out/ca.pem" ]; then
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/ca.key" 2>/dev/null
  openssl req -x509 -new -key "$out/ca.key" -days "$days" -subj "/CN=${CA_NAME:-gammapilot CA}" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem"
fi
for name in "${names[@]}"; do
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/$name.key" 2>/dev/null
  openssl req -new -key "$out/$name.key" -subj "/CN=$name" -out "$out/$name.csr"
  ext=$(mktemp)
  printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" \
    "extendedKeyUsage=serverAuth,clientAuth" \
    "subjectAltName=DNS:$name,DNS:localhost,IP:127.0.0.1${SAN:+,$SAN}" > "$ext"
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" \
    -CAcreateserial -days "$days" -extfile "$ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$ext" "$out/$name.csr"
  chmod 600 "$out/$name.key"
  echo "$out/$name.pem $out/$name.key (CN=$name)"
done
