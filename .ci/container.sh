#!/usr/bin/env bash
# Builds the service image and smoke-tests it for real: podman + buildah (vfs storage, runc, host network),
# a Debian bookworm base made locally with debootstrap (no registry is reachable here).
# Prints the image size; cleans its work folder under /tmp. Called by .ci/run.
set -euo pipefail
cd "$(dirname "$0")/.."
work=$(mktemp -d /tmp/mgcn-container.XXXXXX)
name=mgcn-ci-$$
port=${MGCN_CONTAINER_PORT:-18777}
cleanup() {
  podman rm -f "$name" >/dev/null 2>&1 || true
  podman rmi -f mgcn-service:ci debian:bookworm-slim >/dev/null 2>&1 || true
  rm -rf "$work"
}
trap cleanup EXIT

export DEBIAN_FRONTEND=noninteractive
missing=""
for tool in podman buildah debootstrap runc; do command -v "$tool" >/dev/null || missing="$missing $tool"; done
if [ -n "$missing" ]; then
  apt-get install -y -qq $missing >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq $missing >/dev/null; }
fi

# containers.conf and storage as this machine needs them: vfs, runc, cgroupfs, host network
export CONTAINERS_CONF="$work/containers.conf" CONTAINERS_STORAGE_CONF="$work/storage.conf"
cat >"$CONTAINERS_CONF" <<CONF
[containers]
netns="host"
default_ulimits=["nofile=20000:20000","nproc=32768:32768"]
[engine]
cgroup_manager="cgroupfs"
events_logger="file"
runtime="runc"
CONF
cat >"$CONTAINERS_STORAGE_CONF" <<CONF
[storage]
driver="vfs"
runroot="$work/run"
graphroot="$work/storage"
CONF

# the base image the Dockerfile's FROM expects, from the machine's configured Debian mirror
mirror=$(awk '/^URIs:/{print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)
debootstrap --variant=minbase bookworm "$work/rootfs" "${mirror:-http://deb.debian.org/debian}" >/dev/null
# CI base only (never in the Dockerfile): this machine's CA bundle, so pip inside the build verifies certificates
cp /etc/ssl/certs/ca-certificates.crt "$work/rootfs/etc/ssl/certs/ca-certificates.crt" 2>/dev/null || true
mkdir -p "$work/rootfs/usr/local/share/ca-certificates"
cp /usr/local/share/ca-certificates/*.crt "$work/rootfs/usr/local/share/ca-certificates/" 2>/dev/null || true
printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' >"$work/rootfs/etc/pip.conf"
tar -C "$work/rootfs" -c . | podman import - debian:bookworm-slim >/dev/null
rm -rf "$work/rootfs"

started=$(date +%s)
# docker format: OCI images drop HEALTHCHECK
buildah bud --format docker --isolation chroot --network host -t mgcn-service:ci -f Dockerfile . >"$work/build.log" 2>&1 \
  || { tail -50 "$work/build.log"; exit 1; }
echo "image built in $(( $(date +%s) - started )) s; size: $(podman image inspect mgcn-service:ci --format '{{.Size}}' | awk '{printf "%.0f MB", $1/1e6}')"

podman run -d --name "$name" --network host --read-only --tmpfs /tmp -e MGCN_PORT="$port" -e MGCN_THREADS=1 \
  mgcn-service:ci >/dev/null
for _ in $(seq 1 120); do
  curl -fs "http://127.0.0.1:$port/readyz" >/dev/null 2>&1 && break
  sleep 0.5
done
python3 - "$port" <<'PY'
import json, sys, urllib.request
port = sys.argv[1]
base = f"http://127.0.0.1:{port}"
assert json.load(urllib.request.urlopen(f"{base}/readyz"))["status"] == "ready"
window = [[[0.0, -400.0 + 40 * j, 10.0 * f] for j in range(22)] for f in range(10)]
request = urllib.request.Request(f"{base}/v1/predict", json.dumps({"poses": window, "horizon": 25}).encode(),
                                 {"content-type": "application/json"})
frames = json.load(urllib.request.urlopen(request))["frames"]
assert len(frames) == 25 and len(frames[0]) == 22
print("container: /readyz and /v1/predict ok")
PY
python3 - "$port" <<'PY'
import asyncio, json, sys
try:
    import websockets
except ImportError:
    print("container: websocket check skipped (no websockets module for this python)"); sys.exit(0)
async def main():
    async with websockets.connect(f"ws://127.0.0.1:{sys.argv[1]}/v1/stream") as ws:
        await ws.send(json.dumps({"type": "hello", "horizon": 10}))
        assert json.loads(await ws.recv())["type"] == "ready"
        for seq in range(10):
            await ws.send(json.dumps({"type": "pose", "seq": seq, "joints": [[0.0, 40.0 * j, seq] for j in range(22)]}))
        assert json.loads(await ws.recv())["type"] == "prediction"
    print("container: websocket stream ok")
asyncio.run(main())
PY
podman healthcheck run "$name" || { echo "HEALTHCHECK fails on port $port"; exit 1; }
echo "container: HEALTHCHECK passes on port $port (MGCN_PORT)"
user=$(podman exec "$name" id -u)
[ "$user" != "0" ] || { echo "container runs as root"; exit 1; }
echo "container: runs as uid $user"
podman kill --signal TERM "$name" >/dev/null
status=$(podman wait "$name")
[ "$status" = "0" ] || { echo "container exited with $status on SIGTERM"; podman logs "$name" | tail -20; exit 1; }
echo "container: SIGTERM -> exit 0"
