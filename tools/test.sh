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
if [ -z "${SAFEFOLLOW_PX4_SITL:-}" ]; then
  {
    echo "!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!"
    echo "!!! SAFEFOLLOW_PX4_SITL is not set: the PX4 tier (tests/px4, real PX4 SITL) cannot"
    echo "!!! run, and pytest will stop with an error while it is selected. Point it at the"
    echo "!!! px4-sitl folder (start.sh, bin/px4), or pass -m \"not px4\" to run without it."
    echo "!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!"
  } >&2
fi
if [ "$#" -gt 0 ]; then
  echo "== pytest $*" >&2
  exec python -m pytest "$@"
fi
# The CPU-bound tiers (pure cores, lock-step Monte Carlo) on every core at once; the tiers that
# fly processes in real time one test at a time, so that no test's load can fail another's.
rc=0
echo "== pytest: fast and montecarlo tiers, in parallel (pytest-xdist)" >&2
python -m pytest -m "fast or montecarlo" -n auto || rc=$?
echo "== pytest: integration, e2e, faults, px4, multihost, containers tiers" >&2
# --durations: where the wall time of this tier goes, printed at the end of every run.
python -m pytest -m "not fast and not montecarlo" --durations=25 || rc=$?
exit "$rc"
