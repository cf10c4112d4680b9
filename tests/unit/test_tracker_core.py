"""The tracker's pure core: the gates a sample passes, the source switch, and its outputs."""

from __future__ import annotations

import numpy as np
import pytest

from schemas import PoseEstimate, StateSource, VehicleState
from services.tracker.core import (
    FUSED,
    MAX_PAST_STAMP_S,
    PoseVerdict,
    TrackerCore,
    TrackerServiceConfig,
)

T0 = 1_800_000_000.0
EYE = (0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.01)


def pose(stamp: float, *, source: str = "mocap", vehicle: str = "target",
         position: tuple[float, float, float] = (5.0, 0.0, -10.0),
         cov: tuple[float, ...] = EYE) -> PoseEstimate:
    return PoseEstimate(stamp=stamp, vehicle=vehicle, source=source, position_ned_m=position,
                        covariance_ned_m2=cov)


def follower(stamp: float) -> VehicleState:
    return VehicleState(stamp=stamp, vehicle="follower", source=StateSource.AUTOPILOT,
                        position_ned_m=(0.0, 0.0, -10.0), velocity_ned_mps=(0.0, 0.0, 0.0))


@pytest.fixture
def core() -> TrackerCore:
    return TrackerCore(TrackerServiceConfig(source="mocap"), T0)


def test_that_samples_of_another_vehicle_are_never_fused(core: TrackerCore) -> None:
    assert core.ingest(pose(T0, vehicle="follower"), T0) is PoseVerdict.REJECTED_VEHICLE
    assert core.output(T0, follower(T0)).track is None


def test_that_an_indefinite_covariance_is_refused(core: TrackerCore) -> None:
    # symmetric, positive diagonal, but indefinite: passes the schema, not the gate
    bad = (1.0, 2.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    assert core.ingest(pose(T0, cov=bad), T0) is PoseVerdict.REJECTED_COVARIANCE


def test_that_stamps_far_in_the_future_or_past_are_refused(core: TrackerCore) -> None:
    assert core.ingest(pose(T0 + 5.0), T0) is PoseVerdict.REJECTED_FUTURE_STAMP
    assert core.ingest(pose(T0 - MAX_PAST_STAMP_S - 1.0), T0) is PoseVerdict.REJECTED_OLD_STAMP
    assert core.live_sources(T0) == []  # a refused sample does not make its source live


def test_that_a_fused_sample_gives_a_track_and_a_nominal_command(core: TrackerCore) -> None:
    verdict = core.ingest(pose(T0), T0)
    assert verdict in FUSED
    out = core.output(T0 + 0.01, follower(T0))
    assert out.track is not None and out.desired is not None
    assert out.track.stamp == T0 + 0.01
    assert np.allclose(out.track.position_ned_m, (5.0, 0.0, -10.0), atol=0.05)
    assert out.desired.input_stamp == min(out.track.oldest_input_stamp, T0)


def test_that_no_nominal_command_rests_on_a_stale_follower_state(core: TrackerCore) -> None:
    core.ingest(pose(T0), T0)
    late = T0 + core.cfg.state_deadline_s + 0.1
    out = core.output(late, follower(T0))
    assert out.track is not None and out.desired is None


def test_that_a_switch_to_a_silent_source_is_refused_and_to_a_live_one_done(
    core: TrackerCore,
) -> None:
    ok, why = core.request_source("gps", "test", T0)
    assert not ok and "not publishing" in why and core.active_source == "mocap"
    core.ingest(pose(T0, source="gps"), T0)
    ok, why = core.request_source("gps", "test", T0 + 0.5)
    assert ok and core.active_source == "gps" and core.selection().requested_by == "test"
    # heard too long ago: no longer live
    ok, _ = core.request_source("mocap", "test", T0 + 0.5)
    assert not ok


def _diag(*v: float) -> tuple[float, ...]:
    return (v[0], 0.0, 0.0, 0.0, v[1], 0.0, 0.0, 0.0, v[2])


@pytest.mark.parametrize("bias", [
    _diag(0.02, 0.0, 0.0),  # larger than the stated accuracy on one axis
    (0.001, 0.002, 0.0, 0.002, 0.001, 0.0, 0.0, 0.0, 0.001),  # symmetric but indefinite
])
def test_that_a_bias_not_within_the_stated_accuracy_is_refused(
    core: TrackerCore, bias: tuple[float, ...]
) -> None:
    p = pose(T0, cov=EYE).model_copy(update={"bias_covariance_ned_m2": bias})
    assert core.ingest(p, T0) is PoseVerdict.REJECTED_COVARIANCE
    assert core.output(T0, follower(T0)).track is None
    assert core.live_sources(T0) == []  # a refused sample does not make its source live


def test_that_a_bias_is_not_averaged_away_however_many_samples_agree() -> None:
    # 0.5 m white + 0.7 m bias (GPS-like), 10 Hz for 20 s at a hovering target. Averaging
    # shrinks the white part only: the bias stays in every sample, so the track's position
    # variance must not fall below it. Stated as all-white, it falls below (the old fault).
    total, bias = _diag(0.74, 0.74, 0.74), _diag(0.49, 0.49, 0.49)
    variances = {}
    for split in (True, False):
        c = TrackerCore(TrackerServiceConfig(source="gps"), T0)
        for k in range(200):
            p = pose(T0 + 0.1 * k, source="gps", cov=total)
            if split:
                p = p.model_copy(update={"bias_covariance_ned_m2": bias})
            assert c.ingest(p, T0 + 0.1 * k) in FUSED
        track = c.output(T0 + 19.95, follower(T0 + 19.9)).track
        assert track is not None
        variances[split] = np.diag(np.reshape(track.covariance, (6, 6)))[:3]
    assert np.all(variances[True] >= 0.49) and np.all(variances[True] < 0.7), variances
    assert np.all(variances[False] < 0.49), variances
    # The split publishes the white-only filter's variance plus the bias, exactly once.
    c = TrackerCore(TrackerServiceConfig(source="gps"), T0)
    white = _diag(0.25, 0.25, 0.25)
    for k in range(200):
        assert c.ingest(pose(T0 + 0.1 * k, source="gps", cov=white), T0 + 0.1 * k) in FUSED
    track = c.output(T0 + 19.95, follower(T0 + 19.9)).track
    assert track is not None
    white_var = np.diag(np.reshape(track.covariance, (6, 6)))[:3]
    assert variances[True] == pytest.approx(white_var + 0.49, rel=1e-9), (variances, white_var)
