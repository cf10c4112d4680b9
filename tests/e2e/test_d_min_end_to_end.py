"""End to end (real processes, real zenoh, MAVLink to the PX4 emulation): ``safefollow run
--d-min D`` reaches the safety filter — the filter reports D in its status, metrics.json
records the reported value — and the true distance stays at or above D on the forward
scenario, for a d_min below and above the default stand-off."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support import REPO

pytestmark = pytest.mark.e2e


def _run(out: Path, *args: str) -> dict:
    cmd = [sys.executable, "-m", "services.cli", "run", "--out", str(out), "--quiet", *args]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    log = (out / "services.log").read_text()[-3000:] if (out / "services.log").exists() else ""
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}\n{log}"
    return json.loads((out / "metrics.json").read_text())


@pytest.mark.parametrize("d_min", [1.5, 6.0])
def test_that_run_d_min_is_what_the_filter_keeps(tmp_path: Path, d_min: float) -> None:
    m = _run(
        tmp_path / f"d{d_min}", "--scenario", "forward", "--source", "mocap",
        "--d-min", str(d_min), "--no-land",
    )
    reported = m["config"]["filter"]
    assert reported is not None, "the filter reported no parameters"
    assert reported["d_min_m"] == d_min and m["config"]["d_min_m"] == d_min
    assert reported["mode"] == "robust"  # the default everywhere
    assert reported["trigger"] == "track"  # event-driven by default
    assert m["run"]["error"] is None
    assert m["scored_duration_s"] > 5.0
    assert m["min_distance"] >= d_min, m["min_distance"]
    assert m["violation_time_s"] == 0.0
    cmds = m["commands"]
    assert cmds["barrier_rows_mode"] == "robust"
    # Each command replayed through a fresh core on the recorded inputs (CommandReplay). The
    # live core also tries last tick's escape direction first, which the recording does not
    # carry, so a command certified at the boundary (certificate ~1 mm) can come back moved
    # by the replay: a few, small; an uncertified stream would move most commands by m/s.
    assert cmds["barrier_rows_checked"] > 100, cmds
    assert cmds["barrier_row_violations"] == 0, cmds  # none moved beyond 0.5 m/s
    assert cmds["robust_replay_moved"] <= 0.03 * cmds["barrier_rows_checked"], cmds
    # the truth checked against the filter's bounds, with the measured peaks
    assert set(m["target_observed"]) == {"speed_mps", "accel_mps2", "jerk_mps3"}
    assert m["target_bounds"]["speed_mps"] == reported["v_target_max_mps"]


def test_that_run_filter_trigger_and_rate_are_what_the_filter_runs_on(tmp_path: Path) -> None:
    # The fixed-rate loop, at a rate that is not the default: reported, and flown at that rate.
    m = _run(
        tmp_path / "clock", "--scenario", "forward", "--source", "mocap",
        "--filter-trigger", "clock", "--filter-rate", "40", "--no-land",
    )
    reported = m["config"]["filter"]
    assert reported["trigger"] == "clock" and reported["rate_hz"] == 40.0
    assert m["run"]["error"] is None and m["min_distance"] >= reported["d_min_m"]
    cmds = m["commands"]
    # 40 Hz over the scored flight (track-triggered, mocap's 120 Hz tracks give ~117 Hz)
    rate_hz = cmds["published"] / m["scored_duration_s"]
    assert 36.0 < rate_hz < 42.0, (cmds["published"], m["scored_duration_s"])
    assert cmds["barrier_row_violations"] == 0, cmds
