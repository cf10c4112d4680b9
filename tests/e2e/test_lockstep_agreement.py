"""The lock-step evaluation and the distributed pipeline are the same code: one scenario flown
both ways gives the same minimum and mean distance, within a stated tolerance."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from schemas import Keys, TargetState, VehicleState
from services.lockstep.scenario import PipelineTiming, run_scenario
from services.run.flight import SETTLE_S
from services.safety_filter.config import FilterConfig
from services.sim.trajectories import make_trajectory
from services.tracker.nominal import NominalConfig
from tests.support.flights import fly
from tests.support.recording import read_messages

pytestmark = pytest.mark.e2e

# Why 0.3 m: the distributed run adds real-time jitter (a 20 ms tick at up to 4 m/s closing
# speed moves the pair 0.08 m), and its sensing noise and dropouts are a different random
# realisation (different wall-clock time base).
#
# The lock-step runs the services' own triggering (a pose runs the tracker, a track the filter,
# a command the bridge, each at once; their rates are deadlines) and is scored as
# `safefollow run` scores: until 2 s after the
# trajectory, while the pair settles. The robust mean distance is mostly the approach
# transient, so one more setting matters (measured, forward/mocap): the distributed filter
# watches the hovering target for ~10 s (the follower's take-off) before it moves, so the
# tracker's start-up transient has left the filter's target-bounds window; the lock-step's
# default 1 s hover leaves it in (+0.23 m): 3 s of hover here. Measured at the 5 m start:
# lock-step 7.12 m, distributed 7.23 m (before the take-off was filtered); at the 8 m stand-off:
# mean 8.22 / 8.39 m (lock-step / distributed) with the filter on its 50 Hz clock, 8.21 / 8.55
# track-triggered, until the PX4 emulation stopped dropping the time since its last physics
# step at every setpoint it received (the more setpoints, the slower its vehicle flew); since
# then mean 8.21 / 8.17 m track-triggered (8.22 / 8.18 on the clock), min 7.63 / 7.59 m.
TOLERANCE_M = 0.3
STAND_OFF_M = 8.0


def follower_start_in_trajectory_frame(recording: Path, scenario: str) -> tuple[float, float, float]:
    """Where the distributed follower really was when the target began flying, in the
    trajectory's frame (the take-off is filtered and PX4 drifts: it need not end exactly at the
    scenario's start point), so that the lock-step starts from there."""
    keys = Keys()
    follower = target = None
    for key, m in read_messages(recording, (VehicleState,)):
        if key == keys.truth("follower"):
            follower = m
        elif key == keys.truth("target") and m.mode == TargetState.FLYING:
            target = m
            break
    assert follower is not None and target is not None, "no flying target in the recording"
    relative = np.asarray(follower.position_ned_m) - np.asarray(target.position_ned_m)
    start = make_trajectory(scenario).sample(0.0).position_ned_m + relative
    return (float(start[0]), float(start[1]), float(start[2]))


@pytest.mark.parametrize("mode", ["robust"])
def test_that_lockstep_and_distributed_runs_agree(tmp_path: Path, mode: str) -> None:
    # The lock-step model has no PX4 clock or estimate error: fly the emulation without them
    # too, so that the two runs differ only where the pipeline does.
    config = tmp_path / "ideal-px4.toml"
    config.write_text("[sim]\npx4_realities = false\n")
    # An 8 m stand-off (and start): at the scenarios' 5 m the robust filter will not let the
    # follower finish its take-off next to the hovering target (it ended 7.0 m away, and the
    # two runs then settle 0.5 m apart in the robust barrier's chatter near the stand-off).
    distributed = fly(tmp_path / "run", "--scenario", "forward", "--source", "mocap",
                      "--mode", mode, "--no-land", "--stand-off", str(STAND_OFF_M),
                      "--config", str(config))
    timing = PipelineTiming(warmup_s=3.0)
    trajectory_s = make_trajectory("forward").duration_s
    start = follower_start_in_trajectory_frame(tmp_path / "run" / "recording.mcap", "forward")
    nominal = NominalConfig(d_min_m=FilterConfig().d_min_m, d_follow_m=STAND_OFF_M)
    lockstep = run_scenario("forward", source="mocap", mode=mode, nominal_config=nominal,
                            timing=timing, duration_s=trajectory_s + SETTLE_S,
                            follower_start_ned_m=start).metrics
    for name in ("min_distance", "mean_distance"):
        assert abs(distributed[name] - lockstep[name]) <= TOLERANCE_M, (
            name, distributed[name], lockstep[name])
