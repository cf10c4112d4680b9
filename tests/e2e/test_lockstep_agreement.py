"""The lock-step evaluation and the distributed pipeline are the same code: one scenario flown
both ways gives the same minimum and mean distance, within a stated tolerance."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.lockstep.sweep import run_scenario
from tests.support.flights import fly

pytestmark = pytest.mark.e2e

# Why 0.3 m: the distributed run adds real-time jitter (a 20 ms tick at up to 4 m/s closing
# speed moves the pair 0.08 m), its sensing noise and dropouts are a different random
# realisation (different wall-clock time base), its follower starts following at the end of
# a real take-off rather than after the lock-step's 1 s hover, and its scoring window ends
# 2 s after the trajectory (the pair settles at d_follow ≈ 4 m, pulling the mean by < 0.1 m).
# Measured: forward/mocap/robust 3.77/4.73 m lock-step vs 3.73/4.69 m distributed.
TOLERANCE_M = 0.3


@pytest.mark.parametrize("mode", ["robust"])
def test_that_lockstep_and_distributed_runs_agree(tmp_path: Path, mode: str) -> None:
    # The lock-step model has no PX4 clock or estimate error: fly the emulation without them
    # too, so that the two runs differ only where the pipeline does.
    config = tmp_path / "ideal-px4.toml"
    config.write_text("[sim]\npx4_realities = false\n")
    distributed = fly(tmp_path / "run", "--scenario", "forward", "--source", "mocap",
                      "--mode", mode, "--no-land", "--config", str(config))
    lockstep = run_scenario("forward", source="mocap", mode=mode, law="follow").metrics
    for name in ("min_distance", "mean_distance"):
        assert abs(distributed[name] - lockstep[name]) <= TOLERANCE_M, (
            name, distributed[name], lockstep[name])
