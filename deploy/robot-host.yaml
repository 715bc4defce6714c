# The service on a robot's own computer, beside its controller (amd64 or arm64: the image is multi-arch).
#   docker compose -f deploy/robot-host.yaml up -d        (or podman-compose)
# The controller reaches it on its loopback; its supervisor watches the container's health, which the image's
# HEALTHCHECK reports (docker inspect --format '{{.State.Health.Status}}' mgcn), or polls GET /readyz itself.
# Set MGCN_CPUS to cores the controller does not use, MGCN_BIND to a private interface's address to serve a
# second computer on the robot.
services:
  mgcn:
    image: ${MGCN_IMAGE:-mgcn-service}
    container_name: mgcn
    network_mode: host
    environment:
      MGCN_HOST: ${MGCN_BIND:-127.0.0.1}
      MGCN_PORT: ${MGCN_PORT:-8000}
      MGCN_API_KEY: ${MGCN_API_KEY:-}
    cpuset: ${MGCN_CPUS:-2,3}
    mem_limit: 768m
    memswap_limit: 768m
    read_only: true
    tmpfs: [/tmp]
    cap_drop: [ALL]
    security_opt: [no-new-privileges:true]
    restart: unless-stopped
    stop_grace_period: 20s
