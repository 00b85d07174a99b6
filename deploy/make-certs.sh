#!/bin/sh
# A private CA and TLS certificates for memscal over Zenoh TLS / mTLS (deploy/README.md).
#   deploy/make-certs.sh OUT_DIR HOSTNAME [CLIENT_CN ...]
# writes OUT_DIR/ca.pem (+ ca-key.pem, keep it offline), OUT_DIR/server.pem + server-key.pem
# for the router host HOSTNAME (also valid for localhost and 127.0.0.1), OUT_DIR/service.pem +
# service-key.pem, the service role (CN=memscal-service, for HOSTNAME too: a service peer
# listens with it), and OUT_DIR/<CN>.pem + <CN>-key.pem for each client common name (laptop:
# submits; onboard: reads): Zenoh access control matches these names (cert_common_names)
# and denies everything to any other name. Keys are PKCS#8 RSA 2048.
set -eu
[ $# -ge 2 ] || { echo "usage: $0 OUT_DIR HOSTNAME [CLIENT_CN ...]" >&2; exit 2; }
out=$1; host=$2; shift 2
mkdir -p "$out"
cd "$out"
days=825
openssl req -x509 -newkey rsa:2048 -nodes -keyout ca-key.pem -out ca.pem -days "$days" \
    -subj "/CN=memscal private CA" -addext "basicConstraints=critical,CA:TRUE" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
sign() {  # name cn extensions
    openssl req -newkey rsa:2048 -nodes -keyout "$1-key.pem" -out "$1.csr" -subj "/CN=$2" \
        2>/dev/null
    printf '%s\n' "$3" > "$1.ext"
    openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial \
        -out "$1.pem" -days "$days" -extfile "$1.ext" 2>/dev/null
    rm -f "$1.csr" "$1.ext"
}
sign server "$host" "subjectAltName=DNS:$host,DNS:localhost,IP:127.0.0.1
extendedKeyUsage=serverAuth,clientAuth"
sign service memscal-service "subjectAltName=DNS:$host,DNS:localhost,IP:127.0.0.1
extendedKeyUsage=serverAuth,clientAuth"
for cn in "$@"; do
    sign "$cn" "$cn" "subjectAltName=DNS:$cn
extendedKeyUsage=clientAuth"
done
rm -f ca.srl
chmod 600 ./*-key.pem
echo "wrote $(pwd): ca.pem server.pem service.pem (+ keys)${*:+ and client certificates for: $*}"
