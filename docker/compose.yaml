# gammapilot deployment: the policy service now; the rollout harness and the metrics client join
# here when their images exist. Host networking, because Zenoh discovery and the harness run on
# the host too (and the project's private dockerd runs without a bridge).
#
#   docker/build-wheelhouse.sh wheelhouse                  # once per code change
#   GAMMAPILOT_MODEL_DIR=$PWD/runs/export docker compose -f docker/compose.yaml up --build
#   docker compose -f docker/compose.yaml --profile router up   # also the official Zenoh router
#
# With the router profile, zenohd listens on 7448 and connects to the service on 7447, so
# clients may use either `--connect tcp/127.0.0.1:7447` (the service) or `tcp/127.0.0.1:7448`.
name: gammapilot

services:
  policy:
    build:
      context: ..
      dockerfile: docker/Dockerfile.service
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    image: gammapilot-service:latest
    network_mode: host
    volumes:
      - ${GAMMAPILOT_MODEL_DIR:-../runs/export}:/models:ro
    command:
      - --model=/models/${GAMMAPILOT_MODEL_FILE:-policy.onnx}
      - --listen=tcp/127.0.0.1:${GAMMAPILOT_PORT:-7447}
      - --metrics-host=127.0.0.1
      - --metrics-port=${GAMMAPILOT_METRICS_PORT:-9464}
      - --namespace=${GAMMAPILOT_NAMESPACE:-default}
    healthcheck:
      test: ["CMD", "gammapilot", "health", "--quiet", "--timeout", "3",
             "--connect", "tcp/127.0.0.1:${GAMMAPILOT_PORT:-7447}"]
      interval: 10s
      timeout: 5s
      start_period: 20s
      retries: 3
    stop_signal: SIGTERM
    stop_grace_period: 15s  # the service finishes queries in flight (--drain-timeout 10)
    restart: unless-stopped

  zenoh-router:
    profiles: ["router"]
    image: eclipse/zenoh:1.10.2
    network_mode: host
    command: ["--listen", "tcp/127.0.0.1:7448",
              "--connect", "tcp/127.0.0.1:${GAMMAPILOT_PORT:-7447}",
              "--no-multicast-scouting", "--rest-http-port", "none"]
    depends_on:
      policy:
        condition: service_healthy
    restart: unless-stopped

  # rollout:      the closed-loop harness (sim_harness room) - image and command to come
  # metrics:      the rollout telemetry client (client room)  - image and command to come
