# portloc with Docker Compose. Two setups, chosen by profile:
#
#   docker compose -f docker/compose.yaml --profile single up --build
#       one portloc on the embedded SQLite, data in the named volume `portloc-data`.
#
#   docker compose -f docker/compose.yaml --profile replicas up --build
#       PostgreSQL 15, two portloc replicas (portloc-a, portloc-b) sharing
#       captures and jobs through it, and nginx load-balancing them.
#
# Either way the API is on http://localhost:8080 (run one profile at a time).
#
# Authentication: portloc listens on 0.0.0.0 inside the container, and on a
# non-loopback address it refuses to start without an API key file
# (PORTLOC_API_KEYS_FILE) unless PORTLOC_ALLOW_UNAUTHENTICATED=true. Both
# setups mount docker/api-keys.example as /etc/portloc/api-keys: it holds the
# hash of a PUBLIC placeholder key, so replace it with your own keys
# (`portloc keygen --scope write --name gateway`) before exposing the port.
#
# `.ci/docker-check` validates this file against the Compose specification.

name: portloc

# Shared by every portloc service.
x-portloc: &portloc
  build:
    context: ..
    dockerfile: Dockerfile
  image: portloc:local
  # The binary writes only /data (SQLite); /tmp is for SQLite's temp files.
  read_only: true
  tmpfs:
    - /tmp
  cap_drop:
    - ALL
  security_opt:
    - no-new-privileges:true
  configs:
    - source: portloc-config
      target: /etc/portloc/portloc.toml
  secrets:
    - source: portloc-api-keys
      target: /etc/portloc/api-keys
  healthcheck:
    test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "--max-time", "2", "http://127.0.0.1:8080/healthz"]
    interval: 15s
    timeout: 3s
    retries: 3
    start_period: 10s
  # SIGTERM drains; running jobs get jobs.grace_period_ms (20 s) to finish.
  stop_signal: SIGTERM
  stop_grace_period: 30s
  restart: unless-stopped

x-portloc-env: &portloc-env
  PORTLOC_ADDR: "0.0.0.0:8080"
  PORTLOC_DATA_DIR: /data
  PORTLOC_CONFIG: /etc/portloc/portloc.toml
  PORTLOC_API_KEYS_FILE: /etc/portloc/api-keys
  PORTLOC_JSON_LOGS: "true"
  RUST_LOG: info

services:
  # ---------------------------------------------------------------- single
  portloc:
    <<: *portloc
    profiles: ["single"]
    environment:
      <<: *portloc-env
    volumes:
      - portloc-data:/data
    ports:
      - "8080:8080"
      # The PLC face (Modbus TCP): set PORTLOC_MODBUS_ADDR: "0.0.0.0:5020" and
      # PORTLOC_MODBUS_ALLOW_HOSTS (the PLCs' IPs or CIDRs), then publish it:
      # - "5020:5020"

  # -------------------------------------------------------------- replicas
  postgres:
    image: postgres:15-bookworm
    profiles: ["replicas"]
    environment:
      POSTGRES_USER: portloc
      POSTGRES_PASSWORD: portloc
      POSTGRES_DB: portloc
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "portloc", "-d", "portloc", "-h", "127.0.0.1"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 10s
    restart: unless-stopped

  portloc-a:
    <<: *portloc
    profiles: ["replicas"]
    environment:
      <<: *portloc-env
      PORTLOC_DATABASE_URL: postgres://portloc:portloc@postgres:5432/portloc
    # With PostgreSQL nothing is kept in /data: a tmpfs instead of a volume.
    tmpfs:
      - /tmp
      - /data:uid=10001,gid=10001,mode=0750
    depends_on:
      postgres:
        condition: service_healthy

  portloc-b:
    <<: *portloc
    profiles: ["replicas"]
    environment:
      <<: *portloc-env
      PORTLOC_DATABASE_URL: postgres://portloc:portloc@postgres:5432/portloc
    tmpfs:
      - /tmp
      - /data:uid=10001,gid=10001,mode=0750
    depends_on:
      postgres:
        condition: service_healthy

  nginx:
    image: nginx:1.28-alpine
    profiles: ["replicas"]
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8080:8080"
    depends_on:
      portloc-a:
        condition: service_healthy
      portloc-b:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8080/healthz"]
      interval: 15s
      timeout: 3s
      retries: 3
    restart: unless-stopped

volumes:
  portloc-data:
  postgres-data:

# File-backed configs and secrets are bind-mounted read-only at `target`.
# The container runs as uid 10001: keep both files world-readable (0644) or
# owned by uid 10001.
configs:
  portloc-config:
    file: ./portloc.toml

secrets:
  portloc-api-keys:
    file: ./api-keys.example
