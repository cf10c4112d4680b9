"""The take-off climb is a nominal like any other: the filter clears it, and a follower below the
altitude floor (on the ground, taking off) may climb but never descend.

Real PX4 showed why (CI, turns / uips): the bridge's own, unfiltered climb took the follower up
past a target hovering 5 m away while PX4 drifted it 2 m sideways: 2.77 m of a 3 m d_min."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.models import (
    FilterStatus,
    NominalLaw,
    StateSource,
    TrackState,
    VehicleState,
    VelocityCommand,
)
from services.safety_filter.command import safe_command
from services.safety_filter.config import FilterConfig
from services.safety_filter.node import FilterNode, choose_nominal
from services.sim.vehicle import MulticopterModel

pytestmark = pytest.mark.fast

T0 = 1_700_000_000.0
DT_S = 0.02
CLIMB = (0.0, 0.0, -1.5)
EYE = tuple(0.0025 * float(i == j) for i in range(6) for j in range(6))


def _track(t: float, p_ned_m: tuple[float, float, float]) -> TrackState:
    return TrackState(stamp=t, follower="follower", target="target", source="mocap",
                      position_ned_m=p_ned_m, velocity_ned_mps=(0.0, 0.0, 0.0), covariance=EYE,
                      newest_measurement_stamp=t, measurement_age_s=0.0, oldest_input_stamp=t)


def _state(t: float, p: np.ndarray, v: np.ndarray) -> VehicleState:
    return VehicleState(stamp=t, vehicle="follower", source=StateSource.AUTOPILOT,
                        position_ned_m=tuple(p), velocity_ned_mps=tuple(v))


def _command(t: float, v: tuple[float, float, float], law: NominalLaw) -> VelocityCommand:
    return VelocityCommand(stamp=t, follower="follower", velocity_ned_mps=v, law=law,
                           input_stamp=t)


def test_that_a_fresh_take_off_request_is_the_nominal_and_a_stale_one_is_not() -> None:
    follow = _command(T0, (1.0, 0.0, 0.0), NominalLaw.FOLLOW)
    climb = _command(T0, CLIMB, NominalLaw.TAKEOFF)
    assert choose_nominal(follow, climb, T0 + 0.1, 0.3) is climb
    assert choose_nominal(follow, climb, T0 + 0.5, 0.3) is follow  # the bridge stopped asking
    assert choose_nominal(follow, None, T0, 0.3) is follow
    assert choose_nominal(None, climb, T0, 0.3) is climb


def test_that_a_grounded_follower_far_from_the_target_climbs_unchanged() -> None:
    # Below the 2 m floor: before the fix every command was infeasible here and the "retreat"
    # slid the follower along the ground toward the target at 11 m/s.
    node = FilterNode(FilterConfig())
    for k in range(3):
        t = T0 + k * DT_S
        out = node.step(t, _track(t, (5.0, 0.0, -9.5)), _state(t, np.zeros(3), np.zeros(3)),
                        _command(t, CLIMB, NominalLaw.TAKEOFF))
    assert out.status is FilterStatus.UNCHANGED and out.velocity_ned_mps == CLIMB
    msg = safe_command(out, stamp=t, seq=3, follower="follower", mode=node.config.mode,
                       valid_for_s=0.3)
    assert msg.nominal_law is NominalLaw.TAKEOFF


@pytest.mark.parametrize("offset_m", [0.0, 2.0])
def test_that_a_take_off_under_a_hovering_target_keeps_d_min_and_never_descends(
    offset_m: float,
) -> None:
    """Closed loop from the ground: the target hovers at 10 m, straight over the take-off spot
    or 2 m off it (the unfiltered climb ends 0 or 2 m from it; d_min is 3 m)."""
    cfg = FilterConfig()
    node = FilterNode(cfg)
    model = MulticopterModel(initial_position_ned_m=(0.0, 0.0, 0.0), seed=5)
    target = (offset_m, 0.0, -10.0)
    lams, zs, commands = [], [], []
    t = T0
    for _ in range(int(25.0 / DT_S)):
        est = model.estimate()
        climb = CLIMB if -est.position_ned_m[2] < 10.0 else (0.0, 0.0, 0.0)
        out = node.step(t, _track(t, target), _state(t, est.position_ned_m, est.velocity_ned_mps),
                        _command(t, climb, NominalLaw.TAKEOFF))
        below_floor = -est.position_ned_m[2] < (cfg.altitude_floor_m or 0.0)
        if below_floor:
            assert out.velocity_ned_mps[2] <= 1e-9, "a descent commanded below the floor"
        commands.append(out.velocity_ned_mps)
        model.step(DT_S, np.asarray(out.velocity_ned_mps), armed=True)
        t += DT_S
        p = model.state.position_ned_m
        lams.append(float(np.linalg.norm(np.asarray(target) - p)))
        zs.append(float(p[2]))
    assert min(lams) >= cfg.d_min_m, f"min λ {min(lams):.2f} m"
    assert max(zs) <= 0.05, "the follower went below where it took off from"
    assert min(zs) < -6.0, f"it hardly climbed: {-min(zs):.1f} m"
