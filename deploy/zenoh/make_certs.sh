#!/bin/sh
# deploy/zenoh/make_certs.sh DIR HOST [IP...]
#
# Certificates for zenoh's mutual TLS between the hosts of a navrl fleet (deploy/README.md).
# The first call makes the fleet's CA (DIR/ca.pem, DIR/ca.key: keep ca.key off the hosts);
# each call makes HOST's key and certificate (DIR/HOST.key, DIR/HOST.pem), signed by the CA,
# valid for the names HOST and localhost and the addresses 127.0.0.1 and each IP given, for
# both ends of a link (serverAuth and clientAuth). EC P-256 keys, X.509 v3, 825 days.
set -eu
if [ $# -lt 2 ]; then
    echo "usage: $0 DIR HOST [IP...]" >&2
    exit 2
fi
dir=$1
host=$2
shift 2
mkdir -p "$dir"
umask 077
if [ ! -f "$dir/ca.pem" ]; then
    openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 3650 \
        -subj "/CN=navrl fleet CA" -keyout "$dir/ca.key" -out "$dir/ca.pem" 2>/dev/null
fi
san="DNS:$host,DNS:localhost,IP:127.0.0.1"
for ip in "$@"; do
    san="$san,IP:$ip"
done
ext=$(mktemp)
trap 'rm -f "$ext" "$dir/$host.csr"' EXIT
printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature\n' \
    "$san" >"$ext"
openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$host" \
    -keyout "$dir/$host.key" -out "$dir/$host.csr" 2>/dev/null
openssl x509 -req -in "$dir/$host.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
    -CAcreateserial -days 825 -sha256 -extfile "$ext" -out "$dir/$host.pem" 2>/dev/null
chmod 644 "$dir/ca.pem" "$dir/$host.pem"
echo "$dir/$host.pem ($san), $dir/$host.key, signed by $dir/ca.pem"
