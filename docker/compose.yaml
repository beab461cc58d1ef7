# gammapilot deployment: a Zenoh router (`gammapilot router`, from the service image: nothing but
# pip), two policy replicas that join it in client mode, and (profile "rollout") the closed-loop
# harness and the metrics client, which know only the router. Host networking, because the
# project's private dockerd runs without a bridge.
#
#   docker/build-wheelhouse.sh wheelhouse                  # once per code change
#   ROOMS="contract common sim_harness client" EXTRAS="sim metrics" \
#       docker/build-wheelhouse.sh wheelhouse-harness      # for the rollout profile
#   GAMMAPILOT_MODEL_DIR=$PWD/runs docker-compose -p gammapilot -f docker/compose.yaml up --build
#   mkdir -p runs/report; GAMMAPILOT_UID=$(id -u) GAMMAPILOT_GID=$(id -g) \
#       docker-compose -p gammapilot -f docker/compose.yaml --profile rollout up  # + harness, metrics
#   docker-compose -p gammapilot -f docker/compose.yaml --profile rollout down
#
# (BASE_IMAGE=gammapilot-base:bookworm-gomp for the build on the engine .ci/setup-docker.sh
# makes.) Written for the Compose file format that Debian's docker-compose 1.29 reads as well as
# `docker compose` v2: no top-level `name` (give it with -p). Clients connect to the router,
# tcp/127.0.0.1:${GAMMAPILOT_ROUTER_PORT:-7447}; PolicyClient spreads requests over both
# replicas. tests/test_compose.py checks every command below against the CLI's own parser;
# tests/test_compose_engine.py runs the file with docker-compose 1.29 against the engine.

services:
  router:
    build:
      context: ..
      dockerfile: docker/Dockerfile.service
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    image: ${GAMMAPILOT_SERVICE_IMAGE:-gammapilot-service:latest}
    network_mode: host
    entrypoint: ["gammapilot", "router"]
    command:
      - --listen=tcp/127.0.0.1:${GAMMAPILOT_ROUTER_PORT:-7447}
    healthcheck:
      disable: true  # the image's check asks a policy service; the router has none
    stop_signal: SIGTERM
    restart: unless-stopped

  policy-a:
    image: ${GAMMAPILOT_SERVICE_IMAGE:-gammapilot-service:latest}
    network_mode: host
    volumes:
      - ${GAMMAPILOT_MODEL_DIR:-../runs}:/models:ro
    command:
      - --model=/models/${GAMMAPILOT_MODEL_FILE:-policy.onnx}
      - --mode=client
      - --connect=tcp/127.0.0.1:${GAMMAPILOT_ROUTER_PORT:-7447}
      - --instance=policy-a
      - --metrics-host=127.0.0.1
      - --metrics-port=${GAMMAPILOT_METRICS_PORT_A:-9464}
      - --namespace=${GAMMAPILOT_NAMESPACE:-default}
    healthcheck:
      test: ["CMD", "gammapilot", "health", "--quiet", "--timeout", "3",
             "--connect", "tcp/127.0.0.1:${GAMMAPILOT_ROUTER_PORT:-7447}",
             "--namespace", "${GAMMAPILOT_NAMESPACE:-default}",
             "--instance", "policy-a"]
      interval: 10s
      timeout: 5s
      start_period: 20s
      retries: 3
    depends_on:
      - router
    stop_signal: SIGTERM
    stop_grace_period: 15s  # the service finishes queries in flight (--drain-timeout 10)
    restart: unless-stopped

  policy-b:
    image: ${GAMMAPILOT_SERVICE_IMAGE:-gammapilot-service:latest}
    network_mode: host
    volumes:
      - ${GAMMAPILOT_MODEL_DIR:-../runs}:/models:ro
    command:
      - --model=/models/${GAMMAPILOT_MODEL_FILE:-policy.onnx}
      - --mode=client
      - --connect=tcp/127.0.0.1:${GAMMAPILOT_ROUTER_PORT:-7447}
      - --instance=policy-b
      - --metrics-host=127.0.0.1
      - --metrics-port=${GAMMAPILOT_METRICS_PORT_B:-9465}
      - --namespace=${GAMMAPILOT_NAMESPACE:-default}
    healthcheck:
      test: ["CMD", "gammapilot", "health", "--quiet", "--timeout", "3",
             "--connect", "tcp/127.0.0.1:${GAMMAPILOT_ROUTER_PORT:-7447}",
             "--namespace", "${GAMMAPILOT_NAMESPACE:-default}",
             "--instance", "policy-b"]
      interval: 10s
      timeout: 5s
      start_period: 20s
      retries: 3
    depends_on:
      - router
    stop_signal: SIGTERM
    stop_grace_period: 15s
    restart: unless-stopped

  metrics:
    profiles: ["rollout"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.harness
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    image: ${GAMMAPILOT_HARNESS_IMAGE:-gammapilot-harness:latest}
    network_mode: host
    # the report folder must be writable by this user: give your own uid and gid
    # (GAMMAPILOT_UID=$(id -u) GAMMAPILOT_GID=$(id -g)) to get the report owned by you
    user: "${GAMMAPILOT_UID:-10001}:${GAMMAPILOT_GID:-10001}"
    environment:
      MPLCONFIGDIR: /tmp/matplotlib  # HOME is not this user's when it is not the image's
    volumes:
      - ${GAMMAPILOT_REPORT_DIR:-../runs/report}:/work/report
    command:
      - metrics
      - --connect=tcp/127.0.0.1:${GAMMAPILOT_ROUTER_PORT:-7447}
      - --namespace=${GAMMAPILOT_NAMESPACE:-default}
      # the rollout's summaries: 3 x GAMMAPILOT_EPISODES (the service, expert and zero runs)
      - --expect=${GAMMAPILOT_SUMMARIES:-9}
      - --out-dir=/work/report
    depends_on:
      - router

  rollout:
    profiles: ["rollout"]
    image: ${GAMMAPILOT_HARNESS_IMAGE:-gammapilot-harness:latest}
    network_mode: host
    command:
      - rollout
      - --episodes=${GAMMAPILOT_EPISODES:-3}
      - --connect=tcp/127.0.0.1:${GAMMAPILOT_ROUTER_PORT:-7447}
      - --namespace=${GAMMAPILOT_NAMESPACE:-default}
      - --wait-metrics-s=60
    depends_on:
      - router
      - policy-a
      - policy-b
      - metrics
