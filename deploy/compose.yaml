# The safefollow stack: one service per container (Compose spec). This file is the one source
# of truth for what runs: `safefollow up` and `safefollow run` read it too and start the same
# services as local processes, in dependency order, replacing the zenoh and MAVLink addresses
# by loopback ones (see services/run/launcher.py).
#
# Variables: SCENARIO (forward|backward|turns|erratic), SOURCE (gps|mocap|uips), MODE
# (paper|aware|robust), ALPHA, ZENOH_PORT, MAVLINK_PORT, PREFIX, SEED; AUTOPILOT (the bridge's
# MAVLink URL) with FOLLOWER_AUTOPILOT=external and FOLLOWER_STATE for a real/external PX4.
name: safefollow

# The dataflow, as each service's code declares it (services/<name>/dataflow.py, checked
# against this file by tests/unit/test_dataflow.py): x-inputs maps each topic a service
# subscribes to its producers (node/topic, dora style; `cli` is the safefollow command),
# x-outputs lists what it publishes. Every service also publishes `status` and takes `fault`.

x-zenoh-env: &zenoh-env
  SAFEFOLLOW__RUNTIME__PREFIX: "${PREFIX:-safefollow}"
  SAFEFOLLOW__RUNTIME__ZENOH__CONNECT: '["tcp/${ZENOH_HOST:-router}:${ZENOH_PORT:-7461}"]'
  SAFEFOLLOW__RUNTIME__ZENOH__LISTEN: '["tcp/${LISTEN_HOST:-0.0.0.0}:0"]'

# Every service runs the one image of deploy/Containerfile (build context: the repository).
# `docker compose build` fetches the base image and the wheels from the network; offline (and
# with Podman) `tools/containers.sh build` makes both locally: see docs/containers.md.
x-service: &service
  image: "safefollow:${SAFEFOLLOW_TAG:-latest}"
  build:
    context: ..
    dockerfile: deploy/Containerfile
    args:
      BASE_IMAGE: "${SAFEFOLLOW_BASE_IMAGE:-docker.io/library/python:3.11-slim}"
      WHEELS: "${SAFEFOLLOW_WHEELS:-deploy}"
  environment: *zenoh-env
  restart: on-failure
  stop_signal: SIGTERM
  stop_grace_period: 3s

services:
  router:
    <<: *service
    x-safefollow-alive: router
    x-inputs: {}
    x-outputs: []
    command: ["safefollow", "service", "router", "--listen", "tcp/${ROUTER_LISTEN_HOST:-0.0.0.0}:${ZENOH_PORT:-7461}"]
    environment:
      SAFEFOLLOW__RUNTIME__PREFIX: "${PREFIX:-safefollow}"
    healthcheck:
      test: ["CMD", "safefollow", "alive", "--expect", "router", "--connect", "tcp/127.0.0.1:${ZENOH_PORT:-7461}"]
      interval: 2s
      timeout: 5s
      retries: 10

  sim:
    <<: *service
    x-safefollow-alive: sim
    x-inputs: {telemetry: mavlink-bridge/telemetry, origin: mavlink-bridge/origin}
    x-outputs: [truth]
    command: ["safefollow", "service", "sim", "--scenario", "${SCENARIO:-forward}",
              "--seed", "${SEED:-0}",
              "--mavlink-local-port", "${MAVLINK_SIM_PORT:-14580}",
              "--mavlink-remote", "${MAVLINK_BRIDGE_HOST:-mavlink-bridge}:${MAVLINK_PORT:-14540}",
              "--com-of-loss-t", "${COM_OF_LOSS_T:-0.5}", "--com-fail-act-t", "${COM_FAIL_ACT_T:-0}",
              "--follower-autopilot", "${FOLLOWER_AUTOPILOT:-internal}",
              "--follower-state", "${FOLLOWER_STATE:-udpin:0.0.0.0:19410}"]
    depends_on:
      router: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "safefollow", "alive", "--expect", "sim"]
      interval: 2s
      retries: 10

  localisation-gps:
    <<: *service
    x-safefollow-alive: localisation-gps
    x-inputs: {truth: sim/truth}
    x-outputs: [pose]
    command: ["safefollow", "service", "localisation", "--source", "gps", "--seed", "${SEED:-0}"]
    depends_on:
      sim: {condition: service_healthy}

  localisation-mocap:
    <<: *service
    x-safefollow-alive: localisation-mocap
    x-inputs: {truth: sim/truth}
    x-outputs: [pose]
    command: ["safefollow", "service", "localisation", "--source", "mocap", "--seed", "${SEED:-0}"]
    depends_on:
      sim: {condition: service_healthy}

  localisation-uips:
    <<: *service
    x-safefollow-alive: localisation-uips
    x-inputs: {truth: sim/truth}
    x-outputs: [pose]
    command: ["safefollow", "service", "localisation", "--source", "uips", "--seed", "${SEED:-0}"]
    depends_on:
      sim: {condition: service_healthy}

  tracker:
    <<: *service
    x-safefollow-alive: tracker
    x-inputs:
      pose: [localisation-gps/pose, localisation-mocap/pose, localisation-uips/pose]
      telemetry: mavlink-bridge/telemetry
      config/localisation: cli/config/localisation
    x-outputs: [track, cmd/desired]
    command: ["safefollow", "service", "tracker", "--source", "${SOURCE:-gps}",
              "--law", "${LAW:-follow}"]
    depends_on:
      router: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "safefollow", "alive", "--expect", "tracker"]
      interval: 2s
      retries: 10

  safety-filter:
    <<: *service
    x-safefollow-alive: safety-filter
    x-inputs:
      track: tracker/track
      telemetry: mavlink-bridge/telemetry
      cmd/desired: tracker/cmd/desired
    x-outputs: [cmd/safe]
    command: ["safefollow", "service", "safety-filter", "--mode", "${MODE:-aware}",
              "--alpha", "${ALPHA:-1.0}", "--rate", "${FILTER_RATE:-50}"]
    depends_on:
      tracker: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "safefollow", "alive", "--expect", "safety-filter"]
      interval: 2s
      retries: 10

  mavlink-bridge:
    <<: *service
    x-safefollow-alive: mavlink-bridge
    x-inputs: {cmd/safe: safety-filter/cmd/safe, operator: cli/operator}
    x-outputs: [telemetry, origin, autopilot/params]
    command: ["safefollow", "service", "mavlink-bridge",
              "--autopilot", "${AUTOPILOT:-udpin:0.0.0.0:14540}"]
    depends_on:
      safety-filter: {condition: service_healthy}
      sim: {condition: service_healthy}

  # Live view for Foxglove (read-only: subscribes, publishes nothing). Off by default:
  # `docker compose --profile view up`, or `COMPOSE_PROFILES=view safefollow up`. Then open
  # ws://localhost:${VIEW_PORT:-8765} in Foxglove with deploy/foxglove/safefollow-layout.json.
  view:
    <<: *service
    profiles: ["view"]
    x-inputs: {everything: any}
    x-outputs: []
    command: ["safefollow", "view", "--host", "${VIEW_HOST:-0.0.0.0}", "--port", "${VIEW_PORT:-8765}"]
    ports: ["${VIEW_PORT:-8765}:${VIEW_PORT:-8765}"]
    depends_on:
      router: {condition: service_healthy}
