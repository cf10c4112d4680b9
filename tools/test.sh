#!/usr/bin/env bash
# The whole test suite: sets up the environment, lints, then runs pytest.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$repo/tools/bootstrap.sh"
cd "$repo"
echo "== ruff check" >&2
ruff check .
echo "== pytest" >&2
exec python -m pytest "$@"
