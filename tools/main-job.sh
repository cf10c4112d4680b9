#!/usr/bin/env bash
# The main job: sets up the environment, then flies the default follow scenario.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$repo/tools/bootstrap.sh"
cd "$repo"
exec safefollow demo-lockstep "$@"
