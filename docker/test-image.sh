#!/usr/bin/env bash
# Builds the covplan image from docker/Dockerfile with podman, runs it with a bearer token, checks
# readiness (the image's HEALTHCHECK and /readyz), one REST and one gRPC NextActions call on a snapshot
# from ../shared/bench/scenarios/arl-sub-4r.jsonl, the store in its data volume, and a clean SIGTERM
# stop; then removes what it made.
#
# Made for machines without a registry or a Docker engine (../shared/docs/containers.md): base images are
# made locally with debootstrap, the builder uses the host's Rust toolchain and crate cache (mounted), and
# podman runs with runc and fixed ulimits. Run as root from anywhere: `bash docker/test-image.sh`.
set -euo pipefail

started=$(date +%s)
root=$(cd "$(dirname "$0")/.." && pwd)
shared=$(cd "$root/../shared" 2>/dev/null && pwd || true)
work=$(mktemp -d)
tag="covplan-test-$$"
image="localhost/$tag:latest"
container="$tag"
port="${COVPLAN_TEST_PORT:-18080}"
made_base=()

log() { printf '[test-image %3ds] %s\n' "$(( $(date +%s) - started ))" "$*"; }

cleanup() {
    podman rm -f "$container" >/dev/null 2>&1 || true
    podman rmi -f "$image" >/dev/null 2>&1 || true
    for base in "${made_base[@]}"; do podman rmi -f "$base" >/dev/null 2>&1 || true; done
    rm -rf "$work"
}
trap cleanup EXIT

if ! command -v podman >/dev/null || ! command -v runc >/dev/null || ! command -v debootstrap >/dev/null; then
    log "installing podman, runc and debootstrap"
    apt-get update -qq && apt-get install -y -qq podman runc debootstrap >/dev/null
fi
[ -n "$shared" ] && [ -f "$shared/bench/scenarios/arl-sub-4r.jsonl" ] || { echo "needs ../shared/bench" >&2; exit 1; }

# crun cannot run on this machine's hybrid cgroups, and the default open-file limit cannot be raised.
cat > "$work/containers.conf" <<'CONF'
[containers]
default_ulimits = ["nofile=1024:1024", "nproc=1024:1024"]
[engine]
runtime = "runc"
CONF
export CONTAINERS_CONF="$work/containers.conf"

# The Dockerfile's base images, made locally when absent (and removed again at the end).
if ! podman image exists docker.io/library/debian:bookworm-slim; then
    log "making a bookworm base image with debootstrap"
    debootstrap --variant=minbase bookworm "$work/rootfs" http://deb.debian.org/debian >/dev/null
    rm -rf "$work/rootfs/var/cache/apt/archives/"*.deb "$work/rootfs/var/lib/apt/lists/"*
    tar -C "$work/rootfs" -c . | podman import - "localhost/$tag-base:latest" >/dev/null
    rm -rf "$work/rootfs"
    podman tag "localhost/$tag-base:latest" docker.io/library/debian:bookworm-slim
    made_base+=("docker.io/library/debian:bookworm-slim" "localhost/$tag-base:latest")
fi
if ! podman image exists docker.io/library/rust:1-bookworm; then
    # A stand-in for the official Rust image: the same layout, with the toolchain mounted from the host.
    log "making a rust:1-bookworm stand-in (base + gcc)"
    cat > "$work/Containerfile.rust" <<'RUST'
FROM docker.io/library/debian:bookworm-slim
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends gcc libc6-dev binutils >/dev/null \
    && rm -rf /var/lib/apt/lists/*
ENV CARGO_HOME=/usr/local/cargo RUSTUP_HOME=/usr/local/rustup PATH=/usr/local/cargo/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
RUST
    podman build -q --pull=never -t docker.io/library/rust:1-bookworm -f "$work/Containerfile.rust" "$work" >/dev/null
    made_base+=("docker.io/library/rust:1-bookworm")
fi

log "fetching crates on the host (the build runs offline)"
(cd "$root" && cargo fetch --locked -q)

log "building $image from docker/Dockerfile"
podman build --pull=never --network=none --format docker --layers=false \
    -v "$HOME/.cargo:/usr/local/cargo:O" -v "$HOME/.rustup:/usr/local/rustup:ro" \
    --build-arg CARGO_NET_OFFLINE=true \
    -f "$root/docker/Dockerfile" -t "$image" "$root" > "$work/build.log" 2>&1 \
    || { tail -40 "$work/build.log"; exit 1; }
podman image inspect "$image" --format '{{.Config.User}} {{json .Config.ExposedPorts}}' | grep -q '^10001 .*8080' \
    || { echo "image does not run as uid 10001 or does not expose 8080" >&2; exit 1; }

head -c 24 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$work/token"
chmod 644 "$work/token"
log "starting the container on port $port"
podman run -d --name "$container" -p "127.0.0.1:$port:8080" \
    -v "$work/token:/run/secrets/covplan-token:ro" -e COVPLAN_AUTH_TOKEN_FILE=/run/secrets/covplan-token \
    -v "$shared/bench/scenarios:/data:ro" "$image" >/dev/null

for _ in $(seq 1 60); do
    podman healthcheck run "$container" >/dev/null 2>&1 && break
    sleep 0.5
done
podman healthcheck run "$container" >/dev/null || { podman logs "$container"; echo "never became healthy" >&2; exit 1; }
log "healthy (HEALTHCHECK: covplan healthcheck)"
curl -fsS "http://127.0.0.1:$port/readyz" | grep -q '"ready"'
log "/readyz answers ready"

# Unauthenticated calls are refused; health is not.
code=$(curl -s -o /dev/null -w '%{http_code}' "http://127.0.0.1:$port/v1/models")
[ "$code" = 401 ] || { echo "GET /v1/models without a token gave $code, expected 401" >&2; exit 1; }

podman exec "$container" covplan request --scenarios /data/arl-sub-4r.jsonl > "$work/request.json"
curl -fsS -H "Authorization: Bearer $(cat "$work/token")" -H 'content-type: application/json' \
    --data @"$work/request.json" "http://127.0.0.1:$port/v1/next-actions" > "$work/answer.json"
# REST answers are the proto3 JSON mapping: lowerCamelCase names.
robots=$(grep -o '"nextWaypoint"' "$work/answer.json" | wc -l || true)
[ "$robots" = 4 ] || { cat "$work/answer.json"; echo "expected 4 actions" >&2; exit 1; }
log "REST NextActions: 4 robots answered"

# State goes to the image's data volume (the embedded SQLite store).
podman exec "$container" test -s /var/lib/covplan/covplan.db \
    || { echo "no store in /var/lib/covplan" >&2; exit 1; }
log "the store is in the /var/lib/covplan volume"

podman exec "$container" covplan loadgen --target http://127.0.0.1:8080 --scenarios /data/arl-sub-4r.jsonl \
    --concurrency 1 --seconds 1 --auth-token-file /run/secrets/covplan-token | tee "$work/grpc.txt"
grep -q ' 0 errors' "$work/grpc.txt" || { echo "gRPC NextActions failed" >&2; exit 1; }
log "gRPC NextActions answered"

stop_started=$(date +%s%N)
podman stop -t 10 "$container" >/dev/null
stop_ms=$(( ($(date +%s%N) - stop_started) / 1000000 ))
[ "$stop_ms" -lt 5000 ] || { echo "stopping took ${stop_ms} ms" >&2; exit 1; }
log "stopped on SIGTERM in ${stop_ms} ms"
log "passed in $(( $(date +%s) - started )) s"
