"""The robust replay oracle (CommandReplay): a command the live core computed, replayed from
its recorded inputs and escape, comes back unchanged; one it did not certify is moved."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from schemas import FilterMode, StateSource, TrackState, VehicleState, VelocityCommand
from services.safety_filter.command import safe_command
from services.safety_filter.config import FilterConfig
from services.safety_filter.node import CommandReplay, FilterNode, computed_by_core

T0 = 1_800_000_000.0
EYE6 = tuple(0.01 * float(i == j) for i in range(6) for j in range(6))
CONFIG = FilterConfig(mode=FilterMode.ROBUST, d_min_m=3.0)


def _inputs(k: int) -> tuple[TrackState, VehicleState, VelocityCommand]:
    t = T0 + 0.02 * k
    # a target closing at 2 m/s from 9 m, a follower asking to close at 3 m/s: the filter works
    track = TrackState(stamp=t, seq=k + 1, follower="follower", target="target", source="mocap",
                       position_ned_m=(9.0 - 2.0 * 0.02 * k, 0.0, -10.0),
                       velocity_ned_mps=(-2.0, 0.0, 0.0), covariance=EYE6,
                       newest_measurement_stamp=t, measurement_age_s=0.0, oldest_input_stamp=t)
    state = VehicleState(stamp=t, seq=k + 1, vehicle="follower", source=StateSource.AUTOPILOT,
                         position_ned_m=(0.0, 0.0, -10.0), velocity_ned_mps=(0.0, 0.0, 0.0))
    desired = VelocityCommand(stamp=t, follower="follower", velocity_ned_mps=(3.0, 0.0, 0.0),
                              law="follow", input_stamp=t)
    return track, state, desired


def test_that_every_command_the_core_computed_replays_unchanged_from_its_record() -> None:
    node = FilterNode(CONFIG)
    replay = CommandReplay(CONFIG)
    moved = []
    escapes = 0
    for k in range(40):
        track, state, desired = _inputs(k)
        out = node.step(track.stamp, track, state, desired)
        # through the message, as the recorder sees it
        msg = safe_command(out, stamp=track.stamp, seq=k + 1, follower="follower",
                           mode=CONFIG.mode, valid_for_s=0.5)
        assert computed_by_core(msg.solver_status)
        escapes += msg.backup_escape_ned is not None
        moved.append(replay.check(msg.stamp, track, state, msg.velocity_ned_mps,
                                  msg.backup_escape_ned))
    assert escapes == 40  # every command certified, each with its escape recorded
    assert max(moved) == 0.0, moved


def test_that_a_command_the_core_did_not_certify_is_moved() -> None:
    node = FilterNode(CONFIG)
    replay = CommandReplay(CONFIG)
    for k in range(10):
        track, state, desired = _inputs(k)
        out = node.step(track.stamp, track, state, desired)
        replay.check(track.stamp, track, state, out.velocity_ned_mps, out.escape_ned)
    track, state, _ = _inputs(10)
    # straight at a target closing at 2 m/s, 8.6 m away: no escape certifies that
    reckless = (10.0, 0.0, 0.0)
    moved = replay.check(track.stamp, track, state, reckless, out.escape_ned)
    assert moved > 0.5, moved


def test_that_a_malformed_recorded_escape_is_refused() -> None:
    replay = CommandReplay(CONFIG)
    track, state, _ = _inputs(0)
    for bad in ((0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (float("nan"), 0.0, 1.0)):
        try:
            replay.check(track.stamp, track, state, (0.0, 0.0, 0.0), bad)
        except ValueError:
            continue
        raise AssertionError(f"escape {bad} accepted")
    assert np.isfinite(replay.check(track.stamp, track, state, (0.0, 0.0, 0.0), None))


def test_that_a_safe_command_with_a_non_unit_escape_does_not_validate() -> None:
    node = FilterNode(CONFIG)
    track, state, desired = _inputs(0)
    msg = safe_command(node.step(track.stamp, track, state, desired), stamp=track.stamp, seq=1,
                       follower="follower", mode=CONFIG.mode, valid_for_s=0.5)
    data = msg.model_dump()
    data["backup_escape_ned"] = (0.5, 0.0, 0.0)
    with pytest.raises(ValidationError, match="unit vector"):
        type(msg).model_validate(data)
