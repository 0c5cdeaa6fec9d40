# syntax=docker/dockerfile:1
#
# portloc: multi-stage image. Build:   docker build -t portloc:local .
#                             Run:     see docker/compose.yaml (profiles `single` and `replicas`).
#
# `.ci/docker-check` lints this file with hadolint and replays its build and
# start commands without a Docker engine (it reads them from this file).

############################ builder ############################
# Pinned to the toolchain the project is developed and tested with (rust-version = "1.95").
FROM rust:1.95-slim-bookworm AS builder
WORKDIR /build
# .ci/docker-check replays this stage's COPY and RUN instructions outside
# Docker, in a scratch directory standing for WORKDIR and with its own
# CARGO_TARGET_DIR: keep RUN paths relative to WORKDIR or under
# $CARGO_TARGET_DIR.
ENV CARGO_TARGET_DIR=/build/target

# 1. Dependencies, in a layer of their own: only Cargo.toml and Cargo.lock
#    invalidate it. Dummy targets stand in for the crate's own sources so
#    that `cargo build` compiles (and the layer caches) every dependency.
#    benches/engine.rs and benches/jobs.rs are declared by [[bench]] sections,
#    and cargo refuses a manifest whose declared target file is missing, so
#    they get stubs too (benches are not built by `cargo build --release`).
COPY Cargo.toml Cargo.lock ./
RUN mkdir -p src benches \
 && echo 'fn main() {}' > src/main.rs \
 && echo '' > src/lib.rs \
 && echo 'fn main() {}' > benches/engine.rs \
 && echo 'fn main() {}' > benches/jobs.rs \
 && cargo build --release --locked \
 && rm -rf src

# 2. The crate itself. migrations/ are embedded with include_str!; openapi/
#    is the committed spec. The copied files keep the build context's mtimes,
#    which may be older than the dummy build: touch them so cargo rebuilds the
#    crate instead of linking the dummy.
COPY src ./src
COPY migrations ./migrations
COPY openapi ./openapi
RUN touch src/main.rs src/lib.rs \
 && cargo build --release --locked \
 && install -D -m 0755 "$CARGO_TARGET_DIR/release/portloc" out/portloc \
 && strip --strip-debug out/portloc \
 && out/portloc --version

############################ runtime ############################
FROM debian:bookworm-slim

# curl is only for the HEALTHCHECK below (the binary has no health
# subcommand yet). Not pinned on purpose: Debian's security updates replace
# old versions on the mirror, so a pinned `curl=x.y` would break the build
# within weeks; bookworm itself is pinned by the base image tag.
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends curl \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 portloc \
 && useradd --system --no-log-init --uid 10001 --gid 10001 \
      --home-dir /nonexistent --no-create-home --shell /usr/sbin/nologin portloc \
 && mkdir -p /data /etc/portloc \
 && chown 10001:10001 /data \
 && chmod 0750 /data

COPY --from=builder /build/out/portloc /usr/local/bin/portloc

# Configuration by environment (flags and the optional config file say the same):
# - PORTLOC_ADDR: 0.0.0.0 so that the published port reaches it. Binding to
#   anything but loopback means authentication is REQUIRED: the service
#   refuses to start unless PORTLOC_API_KEYS_FILE names a key file (lines of
#   `SCOPE SHA256HEX NAME`, see docker/api-keys.example; keys come from
#   `portloc keygen --scope write --name gateway`), or unless
#   PORTLOC_ALLOW_UNAUTHENTICATED=true is set explicitly (never in production).
#   Neither is set here: mount a key file and set the variable at run time.
# - PORTLOC_DATA_DIR: the embedded SQLite database; the only path the process
#   writes, so the container runs with a read-only root filesystem
#   (`--read-only --tmpfs /tmp`). With PORTLOC_DATABASE_URL (PostgreSQL) it is unused.
# - PORTLOC_CONFIG: an optional TOML file (docker/portloc.toml is an example);
#   environment variables and flags override it.
ENV PORTLOC_ADDR=0.0.0.0:8080 \
    PORTLOC_DATA_DIR=/data \
    PORTLOC_CONFIG=/etc/portloc/portloc.toml

USER 10001:10001
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8080

# /healthz answers 200 while the process is alive. It assumes the default
# port 8080: change it here too when PORTLOC_ADDR moves.
HEALTHCHECK --interval=15s --timeout=3s --start-period=10s --retries=3 \
  CMD ["curl", "-fsS", "-o", "/dev/null", "--max-time", "2", "http://127.0.0.1:8080/healthz"]

# SIGTERM (docker stop) drains in-flight requests and exits 0; give it the
# jobs' grace period (compose: stop_grace_period).
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/portloc"]
CMD ["serve"]
