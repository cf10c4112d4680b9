"""The lock-step evaluation and the distributed pipeline are the same code: one scenario flown
both ways gives the same minimum and mean distance, within a stated tolerance."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.lockstep.scenario import PipelineTiming, run_scenario
from services.run.flight import SETTLE_S
from services.sim.trajectories import make_trajectory
from tests.support.flights import fly

pytestmark = pytest.mark.e2e

# Why 0.3 m: the distributed run adds real-time jitter (a 20 ms tick at up to 4 m/s closing
# speed moves the pair 0.08 m), and its sensing noise and dropouts are a different random
# realisation (different wall-clock time base).
#
# The lock-step runs the services' own triggering (an event-driven tracker and bridge, the
# filter on its 50 Hz clock) and is scored as `safefollow run` scores: until 2 s after the
# trajectory, while the pair settles. The robust mean distance is mostly the approach
# transient, so one more setting matters (measured, forward/mocap): the distributed filter
# watches the hovering target for ~10 s (the follower's take-off) before it moves, so the
# tracker's start-up transient has left the filter's target-bounds window; the lock-step's
# default 1 s hover leaves it in (+0.23 m): 3 s of hover here. Measured: lock-step 7.12 m,
# distributed 7.23 m; before the pipeline was event-driven 7.75 (lock-step, 1 s hover, 12 s
# scored) against 7.16-7.20 m.
TOLERANCE_M = 0.3


@pytest.mark.parametrize("mode", ["robust"])
def test_that_lockstep_and_distributed_runs_agree(tmp_path: Path, mode: str) -> None:
    # The lock-step model has no PX4 clock or estimate error: fly the emulation without them
    # too, so that the two runs differ only where the pipeline does.
    config = tmp_path / "ideal-px4.toml"
    config.write_text("[sim]\npx4_realities = false\n")
    distributed = fly(tmp_path / "run", "--scenario", "forward", "--source", "mocap",
                      "--mode", mode, "--no-land", "--config", str(config))
    timing = PipelineTiming(warmup_s=3.0)
    trajectory_s = make_trajectory("forward").duration_s
    lockstep = run_scenario("forward", source="mocap", mode=mode, law="follow", timing=timing,
                            duration_s=trajectory_s + SETTLE_S).metrics
    for name in ("min_distance", "mean_distance"):
        assert abs(distributed[name] - lockstep[name]) <= TOLERANCE_M, (
            name, distributed[name], lockstep[name])
