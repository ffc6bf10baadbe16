#!/bin/sh
# A self-signed development CA and the certificates the compose stack mounts (docs/deploy.md,
# "Development certificates"):
#   ca.crt, ca.key                 the CA (ca.key signs; it is mounted nowhere)
#   nginx.crt, nginx.key           the load balancer's HTTPS certificate (serverAuth)
#   zenohd.crt, zenohd.key         the Zenoh router's (serverAuth and clientAuth: routers dial
#                                  routers)
#   edge-<drone>.crt, .key         each drone's edge process (clientAuth; CN edge-<drone>)
#   drone-<drone>.crt, .key        each drone's own side: the simulator, or the camera and
#                                  MAVLink drivers (clientAuth; CN drone-<drone>)
# The router's access control (deploy/zenoh/router-tls.json5) names its subjects by these
# common names. Development only: production certificates come from the site's own CA.
#
# Usage: deploy/tls/make-dev-certs.sh [--out DIR] [--drone ID]... [--host NAME]...
#   --out DIR    where to write (default: deploy/tls/dev beside this script; git ignores it)
#   --drone ID   a drone to issue edge-ID and drone-ID for (repeatable; default: d1 d2)
#   --host NAME  another DNS name of the load balancer (repeatable; localhost, nginx and
#                127.0.0.1 are always in it)
#   --days N     validity of the leaf certificates in days (default 90; the CA gets 10 years)
# The CA is made once and kept; every run issues the leaf certificates again. Keys are ECDSA
# P-256. The folder is made 0700, so nothing else on the host can read the keys; the keys
# themselves are 0644 because the containers that mount them run as other users (the server,
# edge and sim images as uid 10001) with every capability dropped.
set -eu
# Word splitting of the id and host lists, and no globbing of them.
set -f

out="$(cd "$(dirname "$0")" && pwd)/dev"
drones=""
hosts=""
days=90
while [ $# -gt 0 ]; do
    case "$1" in
        --out) out="$2"; shift 2 ;;
        --drone)
            # The Zenoh contract's drone id (docs/protocol.md): one key chunk.
            case "$2" in
                ""|*/*|*[*\$?#[:space:]]*) echo "make-dev-certs.sh: bad drone id '$2'" >&2; exit 2 ;;
            esac
            drones="$drones $2"; shift 2 ;;
        --host) hosts="$hosts $2"; shift 2 ;;
        --days) days="$2"; shift 2 ;;
        -h|--help) sed -n '2,/^set -eu/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
        *) echo "make-dev-certs.sh: unknown argument $1 (try --help)" >&2; exit 2 ;;
    esac
done
[ -n "$drones" ] || drones="d1 d2"

umask 077
mkdir -p "$out"
chmod 0700 "$out"

if [ ! -f "$out/ca.key" ] || [ ! -f "$out/ca.crt" ]; then
    openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \
        -keyout "$out/ca.key" -out "$out/ca.crt" -days 3650 -subj "/CN=activeface development CA" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign"
    echo "made the CA: $out/ca.crt"
fi
chmod 0644 "$out/ca.crt"

# issue NAME EXTENDED_KEY_USAGE [SUBJECT_ALT_NAMES]: NAME.key and NAME.crt, CN=NAME, signed by
# the CA.
issue() {
    name="$1" usage="$2" alt="${3:-}"
    extensions="$out/$name.ext"
    {
        echo "basicConstraints=critical,CA:FALSE"
        echo "keyUsage=critical,digitalSignature"
        echo "extendedKeyUsage=$usage"
        echo "subjectKeyIdentifier=hash"
        echo "authorityKeyIdentifier=keyid"
        [ -z "$alt" ] || echo "subjectAltName=$alt"
    } >"$extensions"
    openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes \
        -keyout "$out/$name.key" -out "$out/$name.csr" -subj "/CN=$name" 2>/dev/null
    openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.crt" -CAkey "$out/ca.key" \
        -CAcreateserial -days "$days" -sha256 -extfile "$extensions" -out "$out/$name.crt" \
        2>/dev/null
    rm -f "$out/$name.csr" "$extensions"
    chmod 0644 "$out/$name.crt" "$out/$name.key"
    echo "issued $name: $out/$name.crt"
}

nginx_alt="DNS:localhost,DNS:nginx,IP:127.0.0.1"
for host in $hosts; do
    nginx_alt="$nginx_alt,DNS:$host"
done
issue nginx serverAuth "$nginx_alt"
issue zenohd serverAuth,clientAuth "DNS:zenohd,DNS:localhost,IP:127.0.0.1"
for drone in $drones; do
    issue "edge-$drone" clientAuth
    issue "drone-$drone" clientAuth
done
rm -f "$out/ca.srl"
