# The safefollow stack: one service per container (Compose spec). This file is the one source
# of truth for what runs: `safefollow up` and `safefollow run` read it too and start the same
# services as local processes, in dependency order, replacing the zenoh and MAVLink addresses
# by loopback ones (see services/run/launcher.py).
#
# An unset variable is written ${VAR}, never with an empty default (a colon, a dash, nothing):
# podman-compose 1.0 (Debian 12) passes that on literally, and a service got it as its config.
#
# Variables: SCENARIO (forward|backward|turns|erratic|replay), TRACK (a t_s,north_m,east_m,down_m
# CSV the target flies), SOURCE (gps|mocap|uips), ZENOH_PORT, MAVLINK_PORT, PREFIX, SEED, CONFIG
# (a TOML file every service reads: [safety_filter.filter], [tracker.nominal], ...); AUTOPILOT
# (the bridge's MAVLink URL) with FOLLOWER_AUTOPILOT=external and FOLLOWER_STATE for a
# real/external PX4. Safety parameters (MODE paper|aware|robust, D_MIN, ALPHA, V_TARGET_MAX,
# A_TARGET_MAX, J_TARGET_MAX, K_SIGMA_POS, K_SIGMA_VEL, ROBUST_ALPHA; STAND_OFF for the follow
# law) have no default here: unset, the filter's own defaults apply (robust mode, d_min 3 m:
# services/safety_filter/config.py, the only copy), and the filter reports what it uses.
# START_DISTANCE: how far behind the target the follower starts (`run` sets it: --start-distance,
# else the larger of 5 m and the stand-off).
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
              "--track", "${TRACK}", "--config", "${CONFIG}",
              "--seed", "${SEED:-0}",
              "--mavlink-local-port", "${MAVLINK_SIM_PORT:-14580}",
              "--mavlink-remote", "${MAVLINK_BRIDGE_HOST:-mavlink-bridge}:${MAVLINK_PORT:-14540}",
              "--com-of-loss-t", "${COM_OF_LOSS_T:-0.5}", "--com-fail-act-t", "${COM_FAIL_ACT_T:-0}",
              "--follower-autopilot", "${FOLLOWER_AUTOPILOT:-internal}",
              "--follower-state", "${FOLLOWER_STATE:-udpin:0.0.0.0:19410}"]
    environment:
      <<: *zenoh-env
      # the follower starts this far behind the target (unset: the scenario's 5 m)
      SAFEFOLLOW__START_DISTANCE_M: "${START_DISTANCE}"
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
              "--law", "${LAW:-follow}", "--config", "${CONFIG}"]
    environment:
      <<: *zenoh-env
      # the stand-off follows d_min unless STAND_OFF is set (services/tracker/nominal.py)
      SAFEFOLLOW__NOMINAL__D_MIN_M: "${D_MIN}"
      SAFEFOLLOW__NOMINAL__D_FOLLOW_M: "${STAND_OFF}"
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
      cmd/takeoff: mavlink-bridge/cmd/takeoff
      autopilot/params: mavlink-bridge/autopilot/params
    x-outputs: [cmd/safe]
    command: ["safefollow", "service", "safety-filter", "--config", "${CONFIG}"]
    environment:
      <<: *zenoh-env
      # Empty (unset) values leave the config file and the filter's defaults in force.
      SAFEFOLLOW__FILTER__MODE: "${MODE}"
      SAFEFOLLOW__FILTER__D_MIN_M: "${D_MIN}"
      SAFEFOLLOW__FILTER__ALPHA_PER_S: "${ALPHA}"
      SAFEFOLLOW__FILTER__V_TARGET_MAX_MPS: "${V_TARGET_MAX}"
      SAFEFOLLOW__FILTER__A_TARGET_MAX_MPS2: "${A_TARGET_MAX}"
      SAFEFOLLOW__FILTER__J_TARGET_MAX_MPS3: "${J_TARGET_MAX}"
      SAFEFOLLOW__FILTER__K_SIGMA_POS: "${K_SIGMA_POS}"
      SAFEFOLLOW__FILTER__K_SIGMA_VEL: "${K_SIGMA_VEL}"
      SAFEFOLLOW__FILTER__ROBUST_ALPHA_PER_S: "${ROBUST_ALPHA}"
      SAFEFOLLOW__FILTER__RATE_HZ: "${FILTER_RATE}"
      SAFEFOLLOW__FILTER__TRIGGER: "${FILTER_TRIGGER}"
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
    x-outputs: [cmd/takeoff, telemetry, origin, autopilot/params]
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
