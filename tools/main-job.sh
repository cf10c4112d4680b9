#!/usr/bin/env bash
# The main job: sets up the environment, then flies a full follow scenario with every service
# as its own process on the built-in simulator, and writes the report to out/main-job/.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$repo/tools/bootstrap.sh"
cd "$repo"
exec safefollow run --scenario "${SCENARIO:-backward}" --source "${SOURCE:-gps}" \
  --mode "${MODE:-robust}" --out "${OUT:-out/main-job}" "$@"
