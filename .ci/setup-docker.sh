#!/usr/bin/env bash
# Provide a Docker engine, Compose and a base image for the container tests (tests/test_docker.py,
# tests/test_compose_engine.py).
#
# On a machine with a working Docker this only records it. Otherwise (this project's machines:
# no engine running, no image registry reachable) it installs Debian's docker.io, starts a
# private dockerd without iptables or a bridge (containers then run with --network host), and
# makes a Debian bookworm base image locally with debootstrap. Either way it installs Debian's
# docker-compose (1.29) when no Compose is on PATH. What it found is written to
# runs/ci-docker.env (DOCKER_HOST, GAMMAPILOT_BASE_IMAGE), which the test reads.
set -euo pipefail
cd "$(dirname "$0")/.."
STATE_DIR="${GAMMAPILOT_DOCKER_DIR:-/tmp/gammapilot-docker}"
ENV_FILE="runs/ci-docker.env"
BASE_IMAGE="gammapilot-base:bookworm-gomp"  # with libgomp1, which Pinocchio (harness image) needs
mkdir -p runs "$STATE_DIR"
log() { echo "setup-docker: $*" >&2; }

write_env() {  # $1 DOCKER_HOST (may be empty), $2 base image
  printf 'DOCKER_HOST=%s\nGAMMAPILOT_BASE_IMAGE=%s\n' "$1" "$2" > "$ENV_FILE.tmp"
  mv "$ENV_FILE.tmp" "$ENV_FILE"
  log "wrote $ENV_FILE (DOCKER_HOST=${1:-default}, base image $2)"
}

install_debs() {  # Debian packages, installed only when missing
  [ $# -gt 0 ] || return 0
  log "installing $*"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -q >/dev/null
  apt-get install -y -q "$@" >/dev/null
}

# 0. Compose (tests/test_compose_engine.py runs docker/compose.yaml with it).
command -v docker-compose >/dev/null || install_debs docker-compose

# 1. A normal engine that can already pull the default base image: nothing to do.
if command -v docker >/dev/null && docker info >/dev/null 2>&1; then
  if docker image inspect python:3.11-slim >/dev/null 2>&1 \
      || timeout 120 docker pull -q python:3.11-slim >/dev/null 2>&1; then
    write_env "${DOCKER_HOST:-}" "python:3.11-slim"
    exit 0
  fi
fi

# 2. A private engine.
need=()
command -v dockerd >/dev/null || need+=(docker.io)
command -v debootstrap >/dev/null || need+=(debootstrap)
install_debs ${need[@]+"${need[@]}"}
SOCK="$STATE_DIR/docker.sock"
export DOCKER_HOST="unix://$SOCK"
if ! docker info >/dev/null 2>&1; then
  log "starting dockerd (data root $STATE_DIR/data)"
  mkdir -p "$STATE_DIR/data" "$STATE_DIR/exec"
  nohup dockerd --iptables=false --ip6tables=false --bridge=none \
    --data-root "$STATE_DIR/data" --exec-root "$STATE_DIR/exec" \
    --pidfile "$STATE_DIR/dockerd.pid" -H "$DOCKER_HOST" \
    > "$STATE_DIR/dockerd.log" 2>&1 &
  for _ in $(seq 1 60); do
    docker info >/dev/null 2>&1 && break
    sleep 1
  done
  docker info >/dev/null 2>&1 || { log "dockerd did not start; see $STATE_DIR/dockerd.log"; exit 1; }
fi

# 3. A base image made locally: Debian bookworm's python3 is 3.11, like python:3.11-slim.
if ! docker image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
  log "debootstrap bookworm -> $BASE_IMAGE (about a minute)"
  ROOT="$STATE_DIR/rootfs"
  rm -rf "$ROOT"
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates,libgomp1 \
    bookworm "$ROOT" > "$STATE_DIR/debootstrap.log" 2>&1 \
    || { log "debootstrap failed; see $STATE_DIR/debootstrap.log"; exit 1; }
  tar -C "$ROOT" -c . | docker import - "$BASE_IMAGE" >/dev/null
  rm -rf "$ROOT"
fi
write_env "$DOCKER_HOST" "$BASE_IMAGE"
