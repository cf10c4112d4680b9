"""The robust filter's claim, checked on the real cores in lock-step: over hundreds of seeded
erratic targets that respect their stated bounds (speed, acceleration, jerk), for every
localisation source, the follower never comes inside d_min. Targets that broke their bounds
are counted apart, never silently scored."""

from __future__ import annotations

import os

import pytest

from services.lockstep.falsify import random_track
from services.lockstep.pool import Job, run_jobs

# Seeds per source in CI; the benchmark is `safefollow sweep montecarlo --runs 1000 --modes
# robust` (≥ 1000 per source). Override with SAFEFOLLOW_MC_SEEDS for a longer soak.
SEEDS = int(os.environ.get("SAFEFOLLOW_MC_SEEDS", "40"))
D_MIN_M = 3.0


# 40 robust lock-step runs of 5-10 CPU-s each per test, two at a time beside another xdist
# worker: minutes, not the default 300 s deadline.
pytestmark = [pytest.mark.montecarlo, pytest.mark.timeout(1800)]


def _jobs(source: str, targets: str) -> list[Job]:
    if targets == "level":
        return [Job(f"robust/{source}/{seed}", "erratic",
                    {"source": source, "mode": "robust", "seed": seed}) for seed in range(SEEDS)]
    # 3-D erratic targets: any start from 70° below to 80° above, dives, charges, orbits
    return [Job(f"robust3d/{source}/{seed}", "replay",
                {"source": source, "mode": "robust", "seed": seed, "duration_s": 15.0,
                 "trajectory": random_track(seed, duration_s=12.0)}) for seed in range(SEEDS)]


@pytest.mark.parametrize("targets", ["3d", "level"])
@pytest.mark.parametrize("source", ["gps", "mocap", "uips"])
def test_that_robust_mode_never_violates_d_min_over_many_erratic_targets(
    source: str, targets: str
) -> None:
    results = run_jobs(_jobs(source, targets), workers=2, progress=False)
    errors = [r for r in results if r.error and not (r.metrics or {}).get("target_out_of_bounds")]
    assert not errors, errors[:3]
    scored = [r for r in results if r.metrics and not r.metrics.get("target_out_of_bounds")]
    out_of_bounds = len(results) - len(scored)
    assert len(scored) >= 0.9 * SEEDS, f"{out_of_bounds} of {SEEDS} targets broke their bounds"
    violations = [(r.label, r.metrics["min_distance"]) for r in scored
                  if r.metrics["violation_time_s"] > 0 or r.metrics["min_distance"] < D_MIN_M]
    assert not violations, violations
    print(f"{source}/{targets}: {len(scored)} runs, min distance "
          f"{min(r.metrics['min_distance'] for r in scored):.2f} m, "
          f"{out_of_bounds} out of bounds")
