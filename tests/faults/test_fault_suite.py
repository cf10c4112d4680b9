"""Fault suite: real processes really killed, frozen, starved, delayed, corrupted and replayed
mid-flight. For each: the follower never comes inside d_min (robust mode), no command resting
on stale inputs reaches the autopilot, and the system is back to normal following within a
stated bound."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.support import REPO

D_MIN_M = 3.0
# Recovery bounds (s after the fault ends). A killed service is restarted by the launcher
# after 0.5 s and a Python service needs ~1.5-3 s to import and join zenoh on a loaded 2-core
# machine; then the bridge resumes after 0.5 s of fresh commands.
RESUME_AFTER_KILL_S = 12.0
RESUME_AFTER_OTHER_S = 6.0
# Time to a safe state: the bridge brakes at once and holds after 1 s; the filter brakes
# within its track deadline (0.5 s) plus a tick.
SAFE_WITHIN_S = 2.5

CORRUPT_KEYS = ("*/pose/*", "follower/track/*", "follower/cmd/desired", "follower/cmd/safe",
                "follower/telemetry", "*/truth", "config/follower/localisation",
                "follower/operator")


def run_with_faults(tmp_path: Path, *faults: str, source: str = "mocap") -> dict[str, Any]:
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "services.cli", "run", "--scenario", "forward", "--source",
           source, "--mode", "robust", "--no-land", "--quiet", "--out", str(out)]
    for f in faults:
        cmd += ["--fault", f]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{proc.stdout}\n{proc.stderr}"
    return json.loads((out / "metrics.json").read_text())


def check(metrics: dict[str, Any], rows: list[dict[str, Any]], label: str, *,
          must_degrade: bool, resume_within_s: float) -> None:
    faults = metrics["faults"]
    assert faults and all(f["started_unix"] is not None for f in faults), faults
    first = faults[0]
    rows.append({"fault": label, "min_distance": metrics["min_distance"],
                 "min_during": first["min_distance_during"], "to_safe": first["time_to_safe_s"],
                 "to_resume": first["time_to_resume_s"],
                 "stale": metrics["commands"]["forwarded_with_stale_inputs"]})
    assert metrics["min_distance"] >= D_MIN_M, metrics["min_distance"]
    assert metrics["violation_time_s"] == 0.0
    assert metrics["commands"]["forwarded_with_stale_inputs"] == 0
    assert metrics["commands"]["barrier_row_violations"] == 0
    if must_degrade:
        assert first["time_to_safe_s"] is not None and first["time_to_safe_s"] <= SAFE_WITHIN_S, first
    assert first["time_to_resume_s"] is not None and first["time_to_resume_s"] <= resume_within_s, first


@pytest.mark.parametrize("service", ["localisation-mocap", "tracker", "safety-filter",
                                     "mavlink-bridge"])
def test_that_killing_a_service_mid_flight_stays_safe_and_recovers(
    tmp_path: Path, fault_rows: list, service: str
) -> None:
    metrics = run_with_faults(tmp_path, f"kill:{service}@4s")
    check(metrics, fault_rows, f"kill -9 {service}", must_degrade=True,
          resume_within_s=RESUME_AFTER_KILL_S)


def test_that_a_frozen_safety_filter_is_held_safe(tmp_path: Path, fault_rows: list) -> None:
    # At 6 s, not 4 s: the forward target's stop (6.3 m/s² at 4.5 s) is outside the robust
    # filter's stated target bound (3.5 m/s²); with the filter frozen through it the bridge's
    # brake alone gave 2.89 m on a loaded machine. Here the fault is tested inside the bounds.
    metrics = run_with_faults(tmp_path, "freeze:safety-filter@6s+2s")
    check(metrics, fault_rows, "freeze safety-filter 2 s", must_degrade=True,
          resume_within_s=RESUME_AFTER_OTHER_S)


def test_that_a_three_second_dropout_of_the_source_brakes(tmp_path: Path, fault_rows: list) -> None:
    metrics = run_with_faults(tmp_path, "dropout:mocap@4s+3s")
    check(metrics, fault_rows, "dropout mocap 3 s", must_degrade=True,
          resume_within_s=RESUME_AFTER_OTHER_S)


def test_that_a_latency_spike_is_survived(tmp_path: Path, fault_rows: list) -> None:
    metrics = run_with_faults(tmp_path, "latency:mocap@4s+3s=500ms")
    # 500 ms extra latency ages the track past robust mode's 0.5 s limit: it must brake.
    check(metrics, fault_rows, "latency spike +500 ms mocap 3 s", must_degrade=True,
          resume_within_s=RESUME_AFTER_OTHER_S)


def test_that_a_burst_of_corrupt_and_nan_messages_on_every_key_changes_nothing(
    tmp_path: Path, fault_rows: list
) -> None:
    metrics = run_with_faults(tmp_path, *(f"corrupt:{k}@4s+2s" for k in CORRUPT_KEYS))
    check(metrics, fault_rows, "corrupt/NaN burst on every key 2 s", must_degrade=False,
          resume_within_s=RESUME_AFTER_OTHER_S)


def test_that_replayed_old_commands_and_tracks_are_refused(tmp_path: Path, fault_rows: list) -> None:
    metrics = run_with_faults(tmp_path, "stale:follower/cmd/safe@5s+2s",
                              "stale:follower/track/target@5s+2s")
    check(metrics, fault_rows, "replay 2 s old cmd/safe + track", must_degrade=False,
          resume_within_s=RESUME_AFTER_OTHER_S)
