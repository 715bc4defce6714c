# Two mgcn-serve replicas sharing sessions through Redis, behind HAProxy (websockets included), on :8080.
#   docker compose -f deploy/compose.yaml up --build      (or podman-compose)
# A third replica: copy mgcn-2 as mgcn-3 and add "server mgcn-3 ..." to haproxy.cfg.
x-replica: &replica
  build: ..
  image: mgcn-service
  read_only: true
  tmpfs: [/tmp]
  environment:
    MGCN_HOST: 0.0.0.0
    MGCN_SESSION_STORE: redis://redis:6379/0
    MGCN_API_KEY: ${MGCN_API_KEY:-}
    MGCN_DRAIN_S: "3"   # on stop, /readyz fails first: HAProxy's checks (1 s, fall 2) take it out of rotation
  stop_grace_period: 20s
  depends_on:
    redis:
      condition: service_healthy
  restart: unless-stopped

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--save", "", "--appendonly", "no"]   # sessions are short-lived: no persistence
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
    restart: unless-stopped

  mgcn-1: *replica
  mgcn-2: *replica

  balancer:
    image: haproxy:2.6
    volumes:
      - ./haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    environment:
      MGCN_BALANCER_BIND: ":8080"
      MGCN_REPLICA_1: mgcn-1:8000
      MGCN_REPLICA_2: mgcn-2:8000
    ports: ["8080:8080"]
    depends_on: [mgcn-1, mgcn-2]
    healthcheck:
      test: ["CMD", "haproxy", "-c", "-f", "/usr/local/etc/haproxy/haproxy.cfg"]
      interval: 30s
    restart: unless-stopped
