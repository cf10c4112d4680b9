"""The filter plans with PX4's own velocity limits once the bridge has read them back."""

from __future__ import annotations

import time

from schemas import StateSource, TrackState, VehicleState, VelocityCommand
from services.safety_filter.config import FilterConfig, follow_autopilot_limits
from services.safety_filter.node import FilterNode


def _inputs(now: float) -> tuple[TrackState, VehicleState, VelocityCommand]:
    eye = tuple(0.01 * float(i == j) for i in range(6) for j in range(6))
    # A target 6 m straight above, diving at 3 m/s: the escape is down and sideways.
    track = TrackState(stamp=now, follower="follower", target="target", source="mocap",
                       position_ned_m=(0.0, 0.0, -16.0), velocity_ned_mps=(0.0, 0.0, 3.0),
                       covariance=eye, newest_measurement_stamp=now, measurement_age_s=0.0,
                       oldest_input_stamp=now)
    state = VehicleState(stamp=now, vehicle="follower", source=StateSource.AUTOPILOT,
                         position_ned_m=(0.0, 0.0, -10.0), velocity_ned_mps=(0.0, 0.0, 0.0))
    desired = VelocityCommand(stamp=now, follower="follower", velocity_ned_mps=(0.0, 0.0, 5.0),
                              law="follow", input_stamp=now)
    return track, state, desired


def test_that_the_limits_follow_the_autopilot_and_bad_values_stay_configured() -> None:
    cfg, refused = follow_autopilot_limits(
        FilterConfig(), {"MPC_XY_VEL_MAX": 5.0, "MPC_Z_VEL_MAX_UP": 2.0,
                         "MPC_Z_VEL_MAX_DN": float("nan")})
    assert (cfg.v_xy_max_mps, cfg.v_z_up_max_mps) == (5.0, 2.0)
    assert cfg.v_z_dn_max_mps == FilterConfig().v_z_dn_max_mps
    assert cfg.backup_speed_xy_mps <= cfg.v_xy_max_mps
    assert set(refused) == {"MPC_Z_VEL_MAX_DN"} and "finite" in refused["MPC_Z_VEL_MAX_DN"]


def test_that_the_node_reports_and_obeys_the_autopilots_descent_limit() -> None:
    now = time.time()
    node = FilterNode(FilterConfig())
    assert node.parameters().limits_from_autopilot == ()
    refused = node.follow_autopilot(
        {"MPC_XY_VEL_MAX": 4.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 0.7})
    assert refused == {}
    reported = node.parameters()
    assert (reported.v_xy_max_mps, reported.v_z_dn_max_mps) == (4.0, 0.7)
    assert set(reported.limits_from_autopilot) == {
        "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN"}
    for k in range(5):
        out = node.step(now + 0.02 * k, *_inputs(now + 0.02 * k))
        vn, ve, vd = out.velocity_ned_mps
        # Never a command PX4 would clip: descent within 0.7 m/s, horizontal within 4 m/s.
        assert vd <= 0.7 + 1e-6, out
        assert (vn * vn + ve * ve) ** 0.5 <= 4.0 + 1e-6, out
