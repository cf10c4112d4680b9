# Override for deploy/compose.yaml: adds `recorder`, the measuring side of a containerised run
# (recorder.py beside this file, mounted read-only; results in the RECORD_OUT volume).
#   podman-compose -f deploy/compose.yaml -f tests/containers/compose.record.yaml up ...
# Relative paths are relative to the first file's folder (deploy/), as Compose resolves them.
# It lives here, not in deploy/compose.yaml, because `safefollow up` starts every service of
# that file as a local process.
services:
  recorder:
    image: "safefollow:${SAFEFOLLOW_TAG:-latest}"
    user: "0:0"  # writes into a bind mount owned by the host user
    environment:
      SAFEFOLLOW__RUNTIME__PREFIX: "${PREFIX:-safefollow}"
      SAFEFOLLOW__RUNTIME__ZENOH__CONNECT: '["tcp/${ZENOH_HOST:-router}:${ZENOH_PORT:-7461}"]'
      SAFEFOLLOW__RUNTIME__ZENOH__LISTEN: '["tcp/0.0.0.0:0"]'
      MPLBACKEND: Agg
      MPLCONFIGDIR: /tmp/matplotlib
    command: ["python3", "/recorder/recorder.py", "--out", "/out",
              "--scenario", "${SCENARIO:-forward}", "--source", "${SOURCE:-gps}",
              "--mode", "${MODE:-aware}", "--alpha", "${ALPHA:-1.0}",
              "--law", "${LAW:-follow}", "--seed", "${SEED:-0}",
              "--filter-rate", "${FILTER_RATE:-50}", "--timeout", "${RECORD_TIMEOUT:-180}"]
    volumes:
      - "${RECORDER_DIR:-../tests/containers}:/recorder:ro"
      - "${RECORD_OUT:-../out/containers}:/out"
    restart: "no"
    depends_on:
      - router
