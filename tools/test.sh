#!/usr/bin/env bash
# The whole test suite: sets up the environment, lints, then runs pytest.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$repo/tools/bootstrap.sh"
# The report test opens the HTML in a real headless browser: Debian's chromium + chromedriver.
if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "test: installing chromium and chromium-driver (Debian)" >&2
    apt-get update -qq >&2 || true
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >&2
  else
    echo "test: chromium/chromedriver missing and cannot install (not root): browser test will fail" >&2
  fi
fi
cd "$repo"
echo "== ruff check" >&2
ruff check .
echo "== pytest" >&2
exec python -m pytest "$@"
