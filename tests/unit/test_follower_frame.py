"""The follower's frame comes from the autopilot: the origin from PX4's own HOME_POSITION /
GPS_GLOBAL_ORIGIN (numbers read from PX4 v1.15.4 SITL), the target anchored to where the
follower really is, and the start altitude judged by the autopilot's estimate."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from schemas import StateSource
from schemas.models import OriginSource
from services.mavlink_bridge.frame import (
    origin_from_gps_global_origin,
    origin_from_home_position,
)
from services.sim.core import FollowerReading, Pair, TargetClock
from services.sim.trajectories import make_trajectory

pytestmark = pytest.mark.fast

# Read from stock PX4 v1.15.4 SITL (SIH default home), one run: HOME_POSITION and the
# GPS_GLOBAL_ORIGIN it answered MAV_CMD_REQUEST_MESSAGE with.
HOME = (454671150, -737578372, 32313, -0.40778133, 0.06992587, 1.31844461)
GPS_GLOBAL_ORIGIN = (454671187, -737578382, 33632)


def test_that_home_minus_its_local_position_is_px4s_own_origin() -> None:
    from_home = origin_from_home_position(*HOME)
    origin = origin_from_gps_global_origin(*GPS_GLOBAL_ORIGIN)
    assert from_home is not None and origin is not None
    assert from_home.source is OriginSource.HOME_POSITION
    n, e, d = pymap3d.geodetic2ned(
        from_home.latitude_deg, from_home.longitude_deg, from_home.altitude_amsl_m,
        origin.latitude_deg, origin.longitude_deg, origin.altitude_amsl_m,
    )
    assert np.hypot(n, e) < 0.05 and abs(d) < 0.01  # the same point, to PX4's rounding


def test_that_px4s_default_home_is_nowhere_near_the_old_constant() -> None:
    origin = origin_from_gps_global_origin(*GPS_GLOBAL_ORIGIN)
    assert origin is not None
    n, e, _ = pymap3d.geodetic2ned(47.397742, 8.545594, 488.0, origin.latitude_deg,
                                   origin.longitude_deg, origin.altitude_amsl_m)
    assert np.hypot(n, e) > 5_000_000  # the fixed home put the follower 5,798 km away


def test_that_an_empty_origin_is_not_an_origin() -> None:
    assert origin_from_gps_global_origin(0, 0, 0) is None
    assert origin_from_home_position(0, 0, 0, 0.0, 0.0, 0.0) is None


def reading(pos, *, estimate=None, armed=True, landed=False, offboard=True) -> FollowerReading:
    return FollowerReading(
        np.asarray(pos, float), np.zeros(3), np.zeros(3), (0.0, 0.0, 0.0), armed,
        "OFFBOARD" if offboard else "POSCTL", offboard, landed, StateSource.SIM, estimate,
    )


def make_pair() -> Pair:
    traj = make_trajectory("forward")
    return Pair("follower", "target", None, TargetClock(traj, 10.0, 1.0, 1.0), np.zeros(3))


def test_that_the_target_is_placed_once_relative_to_where_the_follower_really_stands() -> None:
    pair = make_pair()
    # The autopilot's estimate (60 m off before its GPS fix) does not place the target.
    est = FollowerReading(np.array([60.0, -20.0, 0.0]), np.zeros(3), np.zeros(3),
                          (0.0, 0.0, 0.0), False, "POSCTL", False, True, StateSource.AUTOPILOT)
    pair.update_anchor(est, 0.0)
    assert pair.anchor_ned_m is None  # no target published yet
    # The truth: standing 1.3 m below PX4's origin, 3 m east of it.
    pair.update_anchor(reading((0.0, 3.0, 1.3), armed=False, landed=True, offboard=False), 0.5)
    assert pair.target_offset_ned_m() == pytest.approx([0.0, 3.0, 1.3])
    # Never moved again (a jump is a speed the target never flew), whatever the follower does.
    pair.update_anchor(reading((8.0, 0.0, -11.0)), 5.0)
    assert pair.target_offset_ned_m() == pytest.approx([0.0, 3.0, 1.3])


def test_that_without_truth_the_estimate_places_the_target_after_a_while() -> None:
    from services.sim.core import ANCHOR_TRUTH_WAIT_S

    pair = make_pair()
    est = FollowerReading(np.array([60.0, -20.0, 0.5]), np.zeros(3), np.zeros(3),
                          (0.0, 0.0, 0.0), False, "POSCTL", False, True, StateSource.AUTOPILOT)
    pair.update_anchor(est, 0.0)
    pair.update_anchor(est, ANCHOR_TRUTH_WAIT_S - 0.1)
    assert pair.anchor_ned_m is None
    pair.update_anchor(est, ANCHOR_TRUTH_WAIT_S + 0.1)
    assert pair.target_offset_ned_m() == pytest.approx([60.0, -20.0, 0.5])


@pytest.mark.parametrize("estimate_error_m", [-2.0, -1.1, 0.0, 1.8, 2.0])
def test_that_the_target_starts_when_px4s_estimate_is_off_the_truth(estimate_error_m) -> None:
    pair = make_pair()
    # On the ground the estimate reads the error below its own origin; the bridge climbs
    # 10 m by the estimate, so the truth ends up anywhere within the error of 10 m.
    ground = reading((0, 0, 0.0), estimate=-estimate_error_m, armed=False, landed=True,
                     offboard=False)
    pair.altitude_above_takeoff_m(ground)
    t = 0.0
    for _ in range(300):
        f = reading((0, 0, -(10.0 + estimate_error_m)), estimate=10.0 - estimate_error_m)
        pair.clock.update(t, True, pair.altitude_above_takeoff_m(f))
        t += 0.01
    assert pair.clock.t0_mono is not None, "the target never started"
