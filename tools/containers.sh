#!/usr/bin/env bash
# Build the safefollow image and fly a scenario with one container per service, offline.
#
#   tools/containers.sh [STEP...]      steps: setup base wheels build run (default: all five)
#                                      also: down (remove a stack left running), clean (cache)
#
# setup  installs podman, runc, podman-compose and debootstrap with apt-get when missing, and
#        writes the containers.conf this machine needs (runc; as root explicit ulimits).
# base   the base image `safefollow-base`: Debian bookworm made with debootstrap from the apt
#        mirror (no image registry needed); kept in podman's storage and as a tarball in the cache.
# wheels wheels of every dependency, made on the host with .venv's pip (PyPI or its mirror);
#        rebuilt only when pyproject.toml or the Python version changes.
# build  `safefollow:latest` from deploy/Containerfile, installing from those wheels (--no-index).
# run    `compose up` of deploy/compose.yaml + tests/containers/compose.record.yaml: router, sim,
#        localisation-$SOURCE, tracker, safety-filter, mavlink-bridge and a recorder, each its own
#        container on the compose network; waits for the recorder, collects every log, `down`.
#        Results in $SAFEFOLLOW_CONTAINERS_OUT (default out/containers): metrics.json,
#        report.html + PNGs, recording.mcap, check.json, logs/, timings.txt.
#
# Environment: CONTAINER_ENGINE (podman|docker, default podman), SAFEFOLLOW_CONTAINER_CACHE
# (default .cache/containers, must lie inside the repository: it is the build context),
# SAFEFOLLOW_CONTAINERS_OUT, SCENARIO, SOURCE, MODE, SEED, RECORD_TIMEOUT (s, default 180),
# DEBIAN_MIRROR (default: the first Debian URI of the apt sources). Exit codes: 0 flown and
# checked; 1 a step failed; 3 the engine cannot be installed; 4 it cannot run containers here.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$repo"

engine="${CONTAINER_ENGINE:-podman}"
cache="${SAFEFOLLOW_CONTAINER_CACHE:-$repo/.cache/containers}"
out="${SAFEFOLLOW_CONTAINERS_OUT:-$repo/out/containers}"
project=safefollow
base_image=localhost/safefollow-base
image="safefollow:${SAFEFOLLOW_TAG:-latest}"
suite=bookworm  # python3.11, as the host's .venv that makes the wheels (checked in `wheels`)
export SCENARIO="${SCENARIO:-forward}" SOURCE="${SOURCE:-gps}" MODE="${MODE:-robust}"
export SEED="${SEED:-0}" RECORD_TIMEOUT="${RECORD_TIMEOUT:-180}"

mkdir -p "$cache"
cache="$(cd "$cache" && pwd)"
case "$cache/" in
  "$repo"/*) wheels_rel="${cache#"$repo"/}/wheels" ;;
  *) echo "containers: SAFEFOLLOW_CONTAINER_CACHE=$cache must lie inside $repo" >&2; exit 1 ;;
esac
# The cache is never committed, whatever .gitignore says.
[ -f "$cache/.gitignore" ] || echo '*' > "$cache/.gitignore"

log() { echo "containers: $*" >&2; }
die() { local code="$1"; shift; log "ERROR: $*"; exit "$code"; }

timings=""
step() {  # step NAME FUNCTION: run it and record its wall time
  local name="$1" t0 t1
  shift
  log "== $name"
  t0=$(date +%s.%N)
  "$@"
  t1=$(date +%s.%N)
  local dt
  dt=$(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.1f", b - a }')
  timings+="$name ${dt}s"$'\n'
  log "== $name done in ${dt} s"
}

# ---- setup ------------------------------------------------------------------------------------

compose_cmd=()
find_compose() {
  if [ "$engine" = docker ]; then
    docker compose version >/dev/null 2>&1 && compose_cmd=(docker compose) && return 0
    command -v docker-compose >/dev/null && compose_cmd=(docker-compose) && return 0
  else
    command -v podman-compose >/dev/null && compose_cmd=(podman-compose) && return 0
    podman compose version >/dev/null 2>&1 && compose_cmd=(podman compose) && return 0
  fi
  return 1
}

apt_install() {
  [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null \
    || die 3 "cannot install $* (need root and apt-get)"
  log "installing $* (apt-get)"
  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@"; } >&2 \
    || die 3 "apt-get install $* failed"
}

write_containers_conf() {
  # Podman as root here: crun is not installed, and the default rlimits (nofile 1048576) are
  # refused inside this sandbox ("error setting rlimit type 7: operation not permitted").
  local conf="$cache/containers.conf"
  {
    echo "# written by tools/containers.sh"
    echo "[containers]"
    if [ "$(id -u)" = 0 ]; then
      echo 'default_ulimits = ["nofile=20000:20000", "nproc=32768:32768"]'
    fi
    echo "[engine]"
    echo 'runtime = "runc"'
  } > "$conf"
  export CONTAINERS_CONF="${SAFEFOLLOW_CONTAINERS_CONF:-$conf}"
}

do_setup() {
  local need=()
  if [ "$engine" = podman ]; then
    command -v podman >/dev/null || need+=(podman)
    command -v runc >/dev/null || need+=(runc)
    find_compose || need+=(podman-compose)
  else
    command -v docker >/dev/null || die 3 "docker is not installed (install Docker, or use podman)"
    find_compose || die 3 "neither 'docker compose' nor docker-compose is available"
  fi
  command -v debootstrap >/dev/null || [ -n "$(_base_cached)" ] || need+=(debootstrap)
  [ ${#need[@]} -eq 0 ] || apt_install "${need[@]}"
  find_compose || die 3 "no compose command after installing (podman-compose)"
  "$engine" --version >&2
  "${compose_cmd[@]}" version 2>/dev/null | grep -i -m1 version >&2 || true
}

# ---- base -------------------------------------------------------------------------------------

_base_cached() { [ -f "$cache/base.tar" ] && echo "$cache/base.tar"; true; }

debian_mirror() {
  if [ -n "${DEBIAN_MIRROR:-}" ]; then echo "$DEBIAN_MIRROR"; return; fi
  # First Debian URI of the apt sources (deb822 "URIs:" or one-line "deb URI suite"), not security.
  local uri
  uri=$(cat /etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources \
          2>/dev/null \
        | awk '/^URIs:/ { for (i = 2; i <= NF; i++) print $i } /^deb / { print ($2 ~ /^\[/ ? $3 : $2) }' \
        | grep -E '/debian/?$' | head -n1 || true)
  echo "${uri:-http://deb.debian.org/debian}"
}

do_base() {
  if "$engine" image exists "$base_image" 2>/dev/null \
     || { [ "$engine" = docker ] && docker image inspect "$base_image" >/dev/null 2>&1; }; then
    log "base image $base_image already present"
  else
    if [ ! -f "$cache/base.tar" ]; then
      local mirror root="$cache/rootfs.tmp"
      mirror=$(debian_mirror)
      log "debootstrap $suite from $mirror (minbase + python3, venv, pip)"
      rm -rf "$root"
      debootstrap --variant=minbase --include=python3,python3-venv,python3-pip \
        "$suite" "$root" "$mirror" > "$cache/debootstrap.log" 2>&1 \
        || { tail -20 "$cache/debootstrap.log" >&2; die 1 "debootstrap failed (log: $cache/debootstrap.log)"; }
      rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
      tar -C "$root" -c . > "$cache/base.tar.tmp"
      mv "$cache/base.tar.tmp" "$cache/base.tar"
      rm -rf "$root"
    fi
    log "importing $cache/base.tar as $base_image"
    "$engine" import "$cache/base.tar" "$base_image" >/dev/null
  fi
  # Fundamental check first: can this machine run a container at all?
  local err
  if ! err=$("$engine" run --rm "$base_image" true 2>&1); then
    die 4 "$engine cannot run containers here: $err"
  fi
  log "$engine runs containers: '$engine run --rm $base_image true' ok"
}

# ---- wheels -----------------------------------------------------------------------------------

do_wheels() {
  if [ ! -x "$repo/.venv/bin/pip" ]; then
    # shellcheck source=tools/bootstrap.sh
    source "$repo/tools/bootstrap.sh"
    cd "$repo"
  fi
  local host_py base_py key
  host_py=$("$repo/.venv/bin/python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
  base_py=$("$engine" run --rm "${BASE_IMAGE_OVERRIDE:-$base_image}" \
              python3 -c 'import sys; print("%d.%d" % sys.version_info[:2])')
  [ "$host_py" = "$base_py" ] \
    || die 1 "host .venv has Python $host_py but the base image $base_py: wheels would not fit"
  key="$(sha256sum pyproject.toml | cut -d' ' -f1) py$host_py $(uname -m)"
  if [ -f "$cache/wheels/.key" ] && [ "$(cat "$cache/wheels/.key")" = "$key" ]; then
    log "wheels up to date ($(ls "$cache/wheels" | grep -c '\.whl$') in $cache/wheels)"
    return
  fi
  rm -rf "$cache/wheels"
  mkdir -p "$cache/wheels"
  # Every dependency plus the build backend (the project is built in the image, --no-index).
  "$repo/.venv/bin/pip" wheel --quiet -w "$cache/wheels" "$repo" setuptools wheel >&2
  rm -f "$cache/wheels"/safefollow-*.whl
  echo "$key" > "$cache/wheels/.key"
  log "$(ls "$cache/wheels" | grep -c '\.whl$') wheels in $cache/wheels"
}

# ---- build ------------------------------------------------------------------------------------

do_build() {
  [ -d "$cache/wheels" ] || die 1 "no wheels: run '$0 wheels' first"
  "$engine" build -f deploy/Containerfile \
    --build-arg "BASE_IMAGE=$base_image" --build-arg "WHEELS=$wheels_rel" \
    -t "$image" "$repo" > "$cache/build.log" 2>&1 \
    || { tail -30 "$cache/build.log" >&2; die 1 "image build failed (log: $cache/build.log)"; }
  "$engine" run --rm "$image" safefollow version >&2
}

# ---- run --------------------------------------------------------------------------------------

compose() {
  "${compose_cmd[@]}" -p "$project" -f deploy/compose.yaml -f tests/containers/compose.record.yaml "$@"
}

do_down() {
  find_compose || return 0
  compose down -t 3 >> "$out/compose.log" 2>&1 || true
}

container_of() {
  "$engine" ps -a -q --filter "label=com.docker.compose.project=$project" \
    --filter "label=com.docker.compose.service=$1"
}

collect_logs() {
  mkdir -p "$out/logs"
  local id name
  for id in $("$engine" ps -a -q --filter "label=com.docker.compose.project=$project"); do
    name=$("$engine" inspect --format '{{ index .Config.Labels "com.docker.compose.service" }}' "$id")
    "$engine" logs "$id" > "$out/logs/$name.log" 2>&1 || true
  done
}

do_run() {
  find_compose || die 1 "no compose command: run '$0 setup' first"
  rm -rf "$out"
  mkdir -p "$out"
  export RECORD_OUT="$out" RECORDER_DIR="$repo/tests/containers"
  local services=(router sim "localisation-$SOURCE" tracker safety-filter mavlink-bridge recorder)
  do_down
  log "compose up: ${services[*]} (scenario $SCENARIO, source $SOURCE, mode $MODE)"
  # Create every container, then start them with the sim last: the sim resolves the bridge's
  # name on every MAVLink send, and while that name does not exist yet the flood of failing
  # lookups stalled it for ~40 s here (podman's aardvark-dns forwarding them upstream).
  if ! compose up --no-build --no-start "${services[@]}" >> "$out/compose.log" 2>&1; then
    tail -30 "$out/compose.log" >&2
    collect_logs
    do_down
    die 1 "compose up failed (log: $out/compose.log)"
  fi
  local svc id rec rc=0
  for svc in router tracker safety-filter mavlink-bridge "localisation-$SOURCE" recorder sim; do
    id=$(container_of "$svc")
    [ -n "$id" ] || { collect_logs; do_down; die 1 "compose created no '$svc' container"; }
    "$engine" start "$id" >> "$out/compose.log" 2>&1 \
      || { collect_logs; do_down; die 1 "cannot start '$svc' (log: $out/compose.log)"; }
  done
  rec=$(container_of recorder)
  log "flying; waiting for the recorder (at most $((RECORD_TIMEOUT + 60)) s)"
  local code
  code=$(timeout $((RECORD_TIMEOUT + 60)) "$engine" wait "$rec" 2>>"$out/compose.log") || code=timeout
  "$engine" ps -a --filter "label=com.docker.compose.project=$project" \
    --format '{{.Names}} {{.Status}}' > "$out/containers.txt" 2>&1 || true
  collect_logs
  do_down
  grep '^recorder |' "$out/logs/recorder.log" | tail -4 >&2 || true
  [ "$code" = 0 ] || die 1 "recorder exited with $code (logs: $out/logs/)"
  check_results || rc=$?
  return "$rc"
}

check_results() {
  [ -f "$out/metrics.json" ] && [ -f "$out/check.json" ] || die 1 "no metrics.json/check.json in $out"
  python3 - "$out/check.json" <<'EOF'
import json, sys
c = json.load(open(sys.argv[1]))
alt = c["follower_truth_altitude_max_m"] or 0.0
problems = []
if alt < 8.0:
    problems.append(f"follower truth altitude max {alt:.2f} m < 8 m")
if "flying" not in c["target_modes"]:
    problems.append(f"target never flying: {c['target_modes']}")
if "follow" not in c["bridge_phases"]:
    problems.append(f"bridge never in follow: {c['bridge_phases']}")
print(f"containers: check: altitude max {alt:.2f} m, target {c['target_modes']}, "
      f"bridge {c['bridge_phases']}, services {sorted(c['services'])}", file=sys.stderr)
if problems:
    sys.exit("containers: check FAILED: " + "; ".join(problems))
EOF
}

do_clean() {
  rm -rf "$cache/wheels" "$cache/base.tar" "$cache/rootfs.tmp"
  "$engine" rmi -f "$image" "$base_image" >/dev/null 2>&1 || true
  log "removed the cache and the images"
}

# ---- main -------------------------------------------------------------------------------------

steps=("$@")
[ ${#steps[@]} -gt 0 ] || steps=(setup base wheels build run)
write_containers_conf
mkdir -p "$out"
trap 'printf "%s" "$timings" > "$cache/timings.txt"; [ -d "$out" ] && printf "%s" "$timings" > "$out/timings.txt"' EXIT
for s in "${steps[@]}"; do
  case "$s" in
    setup|base|wheels|build|run|down|clean) step "$s" "do_$s" ;;
    *) die 1 "unknown step '$s' (setup base wheels build run down clean)" ;;
  esac
done
log "timings:"$'\n'"$timings"
