#!/bin/sh
# Make the secrets of the default (secure) docker/compose.yaml in docker/secrets/:
# a fleet CA, the router's TLS certificate and key, a random password per identity
# (the router's user:password dictionary and one Zenoh client config per identity),
# and the replica key of mu-service.  docker/secrets/ is never committed (.gitignore)
# and never copied into an image; compose mounts each file as a Docker secret.
#
#   sh docker/make-secrets.sh [OUT_DIR] [IDENTITY ...]
#
# Default identities: planner mapper robot-1 robot-2 (add robots here and to the ACL's
# "robots" subject in docker/zenoh/router-secure.json5).  An existing OUT_DIR is left
# alone: delete it first to make new secrets.  Needs openssl.
set -eu
here=$(cd "$(dirname "$0")" && pwd)
out=${1:-$here/secrets}
[ $# -gt 0 ] && shift
ids=${*:-planner mapper robot-1 robot-2}
if [ -e "$out/fleet-ca.pem" ]; then
  echo "make-secrets: $out already has secrets; delete it to make new ones" >&2
  exit 1
fi
mkdir -p "$out"
chmod 700 "$out"  # only you on the host; the files themselves are readable by the
cd "$out"         # containers' users (mu-service runs as uid 10001), through the bind mounts
openssl req -x509 -newkey rsa:3072 -nodes -days 825 -subj "/CN=mu-planner fleet CA" \
  -keyout fleet-ca-key.pem -out fleet-ca.pem 2>/dev/null
openssl req -newkey rsa:3072 -nodes -subj "/CN=router" -keyout router-key.pem -out router.csr 2>/dev/null
printf 'subjectAltName=DNS:router,DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth\n' > router.ext
openssl x509 -req -in router.csr -CA fleet-ca.pem -CAkey fleet-ca-key.pem -CAcreateserial -days 825 \
  -extfile router.ext -out router.pem 2>/dev/null
rm -f router.csr router.ext fleet-ca.srl
: > users.txt
for id in $ids; do
  pw=$(openssl rand -hex 24)
  printf '%s:%s\n' "$id" "$pw" >> users.txt
  sed -e "s/\"IDENTITY\"/\"$id\"/" -e "s/\"PASSWORD\"/\"$pw\"/" "$here/zenoh/client-secure.json5" > "$id.json5"
  # the same identity from the Docker host itself (mu-plan, mu-update on this machine)
  sed -e "s#tls/router:7447#tls/localhost:7447#" -e "s#/run/secrets/fleet-ca#$(pwd)/fleet-ca.pem#" \
    "$id.json5" > "$id.host.json5"
done
openssl rand -hex 32 > replica.key
echo "make-secrets: wrote $(ls | tr '\n' ' ')to $out"
