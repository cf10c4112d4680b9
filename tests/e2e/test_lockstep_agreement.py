"""The lock-step evaluation and the distributed pipeline are the same code: one scenario flown
both ways gives the same minimum and mean distance, within a stated tolerance."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.localisation.sensing_config import default_config
from services.lockstep.scenario import PipelineTiming, run_scenario
from services.run.flight import SETTLE_S
from services.sim.trajectories import make_trajectory
from tests.support.flights import fly

pytestmark = pytest.mark.e2e

# Why 0.3 m: the distributed run adds real-time jitter (a 20 ms tick at up to 4 m/s closing
# speed moves the pair 0.08 m), and its sensing noise and dropouts are a different random
# realisation (different wall-clock time base).
#
# The lock-step run is set up as the distributed pipeline runs, because the robust mean
# distance is its approach transient and moves with each of these (measured, forward/mocap):
# - the tracker is event-driven (a track and cmd/desired per fused pose): the lock-step
#   tracker runs at the source's sample rate (50 Hz clock instead: +0.2 m);
# - `safefollow run` scores until 2 s after the trajectory, while the pair settles;
# - the distributed filter watches the hovering target for ~10 s (the follower's take-off)
#   before it moves, so the tracker's start-up transient has left the filter's target-bounds
#   window; the lock-step's 1 s hover leaves it in (+0.25 m): 3 s of hover here.
# Measured: lock-step 7.22 m, distributed 7.16 / 7.20 m (two runs); with the default
# lock-step timing and window 7.75 m.
TOLERANCE_M = 0.3


@pytest.mark.parametrize("mode", ["robust"])
def test_that_lockstep_and_distributed_runs_agree(tmp_path: Path, mode: str) -> None:
    # The lock-step model has no PX4 clock or estimate error: fly the emulation without them
    # too, so that the two runs differ only where the pipeline does.
    config = tmp_path / "ideal-px4.toml"
    config.write_text("[sim]\npx4_realities = false\n")
    distributed = fly(tmp_path / "run", "--scenario", "forward", "--source", "mocap",
                      "--mode", mode, "--no-land", "--config", str(config))
    timing = PipelineTiming(tracker_rate_hz=default_config("mocap").rate_hz, warmup_s=3.0)
    trajectory_s = make_trajectory("forward").duration_s
    lockstep = run_scenario("forward", source="mocap", mode=mode, law="follow", timing=timing,
                            duration_s=trajectory_s + SETTLE_S).metrics
    for name in ("min_distance", "mean_distance"):
        assert abs(distributed[name] - lockstep[name]) <= TOLERANCE_M, (
            name, distributed[name], lockstep[name])
