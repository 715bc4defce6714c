#!/usr/bin/env bash
# Builds the service image for linux/amd64 and linux/arm64 (under emulation) as one manifest list and
# smoke-tests each for real: podman + buildah (vfs storage, runc, host network), Debian bookworm bases made
# locally with debootstrap (no registry is reachable here). Prints each image's size and cold start, then runs
# deploy/robot-host.yaml on the amd64 image. Everything lives in a private storage under a /tmp work folder,
# removed afterwards. Called by .ci/run; MGCN_CONTAINER_ARCHES="amd64" builds one architecture alone.
set -euo pipefail
cd "$(dirname "$0")/.."
port=${MGCN_CONTAINER_PORT:-18777}
work=$(mktemp -d /tmp/mgcn-container.XXXXXX)
# containers.conf and storage as this machine needs them (vfs, runc, cgroupfs, host network), private to this run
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
cleanup() {
  podman pod rm -af >/dev/null 2>&1 || true  # this run's pods and containers only: the storage is its own
  podman rm -af -t 5 >/dev/null 2>&1 || true
  rm -rf "$work"
}
trap cleanup EXIT
fail() { echo "$*"; exit 1; }

bash .ci/apt-install.sh podman=podman buildah=buildah debootstrap=debootstrap runc=runc \
  qemu-aarch64-static=qemu-user-static,binfmt-support
for tool in podman-compose python3; do command -v "$tool" >/dev/null || fail "$tool is missing (the CI venv has it)"; done
python3 -c 'import websockets' 2>/dev/null || fail "python3 lacks websockets (the CI venv has it)"

# Emulation for arm64: Debian's qemu-user-static registers its binfmt handler with the F flag, so arm64
# binaries run inside containers too. binfmt_misc is mounted where it is not (that needs root).
arches=${MGCN_CONTAINER_ARCHES:-amd64 arm64}
if [[ " $arches " == *" arm64 "* ]]; then
  [ -e /proc/sys/fs/binfmt_misc/status ] || mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc 2>/dev/null || true
  [ -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ] || update-binfmts --enable qemu-aarch64 >/dev/null 2>&1 || true
  if [ ! -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ]; then
    [ -z "${MGCN_CONTAINER_ARCHES:-}" ] || fail "arm64 asked for, but no binfmt_misc handler for aarch64 could be registered"
    arches=${arches/arm64/}
    echo "image arm64: skipped: no binfmt_misc handler for aarch64 could be registered (it needs root and binfmt_misc)"
  fi
fi
native=$(podman info --format '{{.Host.Arch}}')
mirror=$(awk '/^URIs:/{print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)

# Debian bookworm for ARCH, made locally with debootstrap (its second stage under emulation for arm64), tagged as
# the Dockerfile's BASE for that architecture
make_base() {
  local arch=$1 rootfs="$work/rootfs-$1"
  debootstrap --arch "$arch" --variant=minbase bookworm "$rootfs" "${mirror:-http://deb.debian.org/debian}" >/dev/null
  rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/*
  # CI base only (never in the Dockerfile): this machine's CA bundle, so pip inside the build verifies certificates
  cp /etc/ssl/certs/ca-certificates.crt "$rootfs/etc/ssl/certs/ca-certificates.crt" 2>/dev/null || true
  mkdir -p "$rootfs/usr/local/share/ca-certificates"
  cp /usr/local/share/ca-certificates/*.crt "$rootfs/usr/local/share/ca-certificates/" 2>/dev/null || true
  printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' >"$rootfs/etc/pip.conf"
  tar -C "$rootfs" -c . | podman import --quiet --arch "$arch" - "mgcn-base:$arch" >/dev/null
  rm -rf "$rootfs"
}

# waits until URL answers, while container NAME runs (at most TRIES half-seconds)
wait_ready() {
  local url=$1 name=$2 tries=$3
  for _ in $(seq 1 "$tries"); do
    curl -fs -m 5 "$url" >/dev/null 2>&1 && return 0
    [ "$(podman inspect --format '{{.State.Running}}' "$name" 2>/dev/null)" = true ] || break
    sleep 0.5
  done
  podman logs "$name" 2>&1 | tail -20
  fail "$name: never ready at $url"
}

# builds the image for ARCH (added to the manifest list mgcn-service:ci), runs it and smoke-tests it; the answers
# of every architecture after the first must equal the first's
reference=""
smoke() {
  local arch=$1 name="mgcn-ci-$1" started size user status
  started=$(date +%s)
  make_base "$arch"
  # docker format: OCI images drop HEALTHCHECK
  buildah bud --format docker --isolation chroot --network host --platform "linux/$arch" --pull=never \
    --build-arg BASE="localhost/mgcn-base:$arch" --manifest mgcn-service:ci -t "mgcn-service:ci-$arch" \
    -f Dockerfile . >"$work/build-$arch.log" 2>&1 || { tail -50 "$work/build-$arch.log"; fail "image $arch: build failed"; }
  size=$(podman image inspect "mgcn-service:ci-$arch" --format '{{.Size}}' | awk '{printf "%.0f", $1/1e6}')
  echo "image $arch: built in $(( $(date +%s) - started )) s"
  # Under user-mode emulation /proc/cpuinfo is this machine's x86 one, and onnxruntime's CPU detection crashes
  # matching it against the arm64 CPU topology in /sys: hiding the topology makes the detection give up, as
  # onnxruntime allows. Nothing is hidden for the native architecture (nor on a real arm64 computer).
  local emulated=()
  [ "$arch" = "$native" ] || emulated=(--security-opt mask=/sys/devices/system/cpu)
  ! curl -fs -m 5 "http://127.0.0.1:$port/readyz" >/dev/null 2>&1 || fail "port $port is taken: set MGCN_CONTAINER_PORT"
  started=$(date +%s%N)
  podman run -d --name "$name" --arch "$arch" --network host --read-only --tmpfs /tmp "${emulated[@]}" \
    -e MGCN_PORT="$port" -e MGCN_THREADS=1 "mgcn-service:ci-$arch" >/dev/null
  wait_ready "http://127.0.0.1:$port/readyz" "$name" 1200  # 10 minutes: emulated start-up is slow
  echo "image $arch: container start to /readyz in $(( ($(date +%s%N) - started) / 1000000 )) ms"
  local against=()
  [ -z "$reference" ] || against=(--against "$reference")
  python3 .ci/smoke.py "http://127.0.0.1:$port" --out "$work/answers-$arch.json" "${against[@]}"
  reference=${reference:-$work/answers-$arch.json}
  podman healthcheck run "$name" || fail "image $arch: HEALTHCHECK fails on port $port"
  user=$(podman exec "$name" python -c 'import os; print(os.getuid())')
  [ "$user" != "0" ] || fail "image $arch: runs as root"
  podman kill --signal TERM "$name" >/dev/null
  status=$(timeout 60 podman wait "$name") || fail "image $arch: still running 60 s after SIGTERM"
  [ "$status" = "0" ] || { podman logs "$name" 2>&1 | tail -20; fail "image $arch: exited with $status on SIGTERM"; }
  podman rm "$name" >/dev/null
  echo "image $arch: HEALTHCHECK passes on port $port (MGCN_PORT), runs as uid $user, SIGTERM -> exit 0"
  echo "image $arch: $size MB, smoke ok"
}

# deploy/robot-host.yaml for real on the amd64 image, bound to this machine's non-loopback address: the service
# answers there and not on loopback, its HEALTHCHECK probes that address, and the limits hold
robot_host() {
  local address settings compose=(podman-compose -f deploy/robot-host.yaml)
  address=$(python3 -c 'import socket
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.connect(("192.0.2.1", 9)); print(s.getsockname()[0])' \
    2>/dev/null || true)
  case "$address" in
    ""|127.*) echo "robot host: skipped: this machine has no non-loopback IPv4 address"; return ;;
  esac
  export MGCN_IMAGE=mgcn-service:ci-amd64 MGCN_BIND="$address" MGCN_PORT="$port" MGCN_CPUS=0
  "${compose[@]}" up -d >"$work/compose.log" 2>&1 || { cat "$work/compose.log"; fail "robot host: compose up failed"; }
  wait_ready "http://$address:$port/readyz" mgcn 120
  ! curl -fs -m 5 "http://127.0.0.1:$port/readyz" >/dev/null 2>&1 || fail "robot host: answers on loopback"
  python3 .ci/smoke.py "http://$address:$port" --out "$work/answers-robot-host.json" --against "$reference"
  podman healthcheck run mgcn || fail "robot host: HEALTHCHECK fails at $address:$port"
  settings=$(podman inspect mgcn --format \
    '{{.HostConfig.ReadonlyRootfs}} {{.HostConfig.Memory}} {{.HostConfig.CpusetCpus}} {{.HostConfig.RestartPolicy.Name}}')
  [ "$settings" = "true 805306368 0 unless-stopped" ] || fail "robot host: settings are $settings"
  echo "robot host: deploy/robot-host.yaml serves on $address:$port only, HEALTHCHECK passes there," \
    "read-only, 768 MiB, cpuset 0, unless-stopped; memory in use $(podman stats --no-stream --format '{{.MemUsage}}' mgcn)"
  "${compose[@]}" down >>"$work/compose.log" 2>&1 || { cat "$work/compose.log"; fail "robot host: compose down failed"; }
  unset MGCN_IMAGE MGCN_BIND MGCN_PORT MGCN_CPUS
}

for arch in $arches; do
  smoke "$arch"
  [ "$arch" != amd64 ] || robot_host
done
held=$(podman manifest inspect mgcn-service:ci | python3 -c 'import json, sys
print(" ".join(sorted(m["platform"]["architecture"] for m in json.load(sys.stdin)["manifests"])))')
[ "$held" = "$(echo $arches | tr ' ' '\n' | sort | xargs)" ] || fail "manifest mgcn-service:ci holds '$held', not '$arches'"
echo "manifest mgcn-service:ci: $held"
