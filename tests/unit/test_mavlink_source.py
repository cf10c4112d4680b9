"""MAVLink -> PoseEstimate core: conversions, rejections, clock offsets, datagram parsing.

Every message here is packed by pymavlink as a sender would and parsed back from bytes, so
the fields the converter reads are the ones on the wire (quantisation included).
"""

from __future__ import annotations

import math
import os

import numpy as np
import pymap3d
import pytest

from services.localisation.mavlink.cli import build_parser, main_mavlink, overrides_from_args
from services.localisation.mavlink.clock import SenderClock
from services.localisation.mavlink.config import MavlinkSourceConfig, converter_from_config
from services.localisation.mavlink.converter import (
    ADSB_FLAGS_VALID_ALTITUDE,
    ADSB_FLAGS_VALID_COORDS,
    ADSB_FLAGS_VALID_HEADING,
    ADSB_FLAGS_VALID_VELOCITY,
    ADSB_FLAGS_VERTICAL_VELOCITY_VALID,
    INT32_MAX,
    MavlinkPoseConverter,
)
from services.localisation.mavlink.datagram import DatagramParser
from services.localisation.mavlink.geometry import (
    adsb_velocity_ned,
    position_cov_from_upper_triangle,
)
from services.localisation.mavlink.settings import ConverterSettings, LocalFrame, parse_icao
from services.mavlink_common import mavlink2

LAT0, LON0, ALT0 = 47.397742, 8.545594, 488.0  # PX4 SITL home
NAN = float("nan")
T0 = 1_700_000_000.0
ADSB_ALL = (
    ADSB_FLAGS_VALID_COORDS
    | ADSB_FLAGS_VALID_ALTITUDE
    | ADSB_FLAGS_VALID_HEADING
    | ADSB_FLAGS_VALID_VELOCITY
    | ADSB_FLAGS_VERTICAL_VELOCITY_VALID
)


def wire(
    msg: mavlink2.MAVLink_message, sysid: int = 2, compid: int = 1
) -> mavlink2.MAVLink_message:
    """Pack as sender ``sysid/compid`` and parse back from the bytes."""
    tx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    parser = DatagramParser()
    msgs = parser.parse(msg.pack(tx))
    assert len(msgs) == 1 and parser.bad_data == 0
    return msgs[0]


def gpi(
    lat_deg: float = LAT0,
    lon_deg: float = LON0,
    alt_m: float = ALT0,
    v_cmps: tuple[int, int, int] = (0, 0, 0),
    boot_ms: int = 1000,
    *,
    lat_e7: int | None = None,
    lon_e7: int | None = None,
    alt_mm: int | None = None,
    sysid: int = 2,
) -> mavlink2.MAVLink_message:
    return wire(
        mavlink2.MAVLink_global_position_int_message(
            boot_ms,
            round(lat_deg * 1e7) if lat_e7 is None else lat_e7,
            round(lon_deg * 1e7) if lon_e7 is None else lon_e7,
            round(alt_m * 1e3) if alt_mm is None else alt_mm,
            round((alt_m - ALT0) * 1e3),
            *v_cmps,
            65535,
        ),
        sysid=sysid,
    )


def odom(
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0),
    v: tuple[float, float, float] = (0.0, 0.0, 0.0),
    *,
    frame_id: int = mavlink2.MAV_FRAME_LOCAL_NED,
    child_frame_id: int = mavlink2.MAV_FRAME_LOCAL_NED,
    q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
    cov: list[float] | None = None,
    time_usec: int = 1_000_000,
    reset_counter: int = 0,
    quality: int = 0,
    sysid: int = 2,
) -> mavlink2.MAVLink_message:
    return wire(
        mavlink2.MAVLink_odometry_message(
            time_usec,
            frame_id,
            child_frame_id,
            *xyz,
            list(q),
            *v,
            0.0,
            0.0,
            0.0,
            [NAN] * 21 if cov is None else cov,
            [NAN] * 21,
            reset_counter,
            mavlink2.MAV_ESTIMATOR_TYPE_VIO,
            quality,
        ),
        sysid=sysid,
    )


def adsb(
    lat_deg: float = LAT0,
    lon_deg: float = LON0,
    alt_m: float = ALT0,
    *,
    icao: int = 0xABCDEF,
    heading_cdeg: int = 9000,
    hor_cmps: int = 1000,
    ver_cmps: int = 200,
    flags: int = ADSB_ALL,
    tslc_s: int = 0,
    lat_e7: int | None = None,
) -> mavlink2.MAVLink_message:
    return wire(
        mavlink2.MAVLink_adsb_vehicle_message(
            icao,
            round(lat_deg * 1e7) if lat_e7 is None else lat_e7,
            round(lon_deg * 1e7),
            mavlink2.ADSB_ALTITUDE_TYPE_GEOMETRIC,
            round(alt_m * 1e3),
            heading_cdeg,
            hor_cmps,
            ver_cmps,
            b"TARGET",
            mavlink2.ADSB_EMITTER_TYPE_UAV,
            tslc_s,
            flags,
            0,
        ),
        sysid=51,  # the ADS-B receiver's sysid: not in the sysid map, ADSB uses the ICAO map
    )


def converter(**settings: object) -> MavlinkPoseConverter:
    return MavlinkPoseConverter(
        LAT0,
        LON0,
        ALT0,
        {2: "target", 1: "follower"},
        icao_vehicles={0xABCDEF: "target"},
        local_frames={"target": LocalFrame(offset_ned_m=(10.0, -5.0, -2.0), yaw_deg=90.0)},
        settings=ConverterSettings(**settings),
    )


# ---- geodetic --------------------------------------------------------------------------------


def test_100_m_north_is_about_0_000899_deg_of_latitude() -> None:
    c = converter()
    n, e, d = c.geodetic_to_ned(LAT0 + 0.000899, LON0, ALT0)
    assert n == pytest.approx(100.0, abs=0.1)
    assert e == pytest.approx(0.0, abs=1e-6)
    assert d == pytest.approx(0.0, abs=0.01)  # curvature: 100^2 / 2R < 1 mm


@pytest.mark.parametrize(
    ("lat", "lon", "alt"),
    [
        (LAT0, LON0, ALT0),
        (LAT0 + 0.01, LON0 - 0.02, ALT0 + 50.0),
        (LAT0 - 0.003, LON0 + 0.004, 400.0),
    ],
)
def test_global_position_int_matches_pymap3d(lat: float, lon: float, alt: float) -> None:
    est = converter().convert(gpi(lat, lon, alt, v_cmps=(150, -230, 40)), T0)
    assert est is not None
    lat_q, lon_q, alt_q = round(lat * 1e7) * 1e-7, round(lon * 1e7) * 1e-7, round(alt * 1e3) * 1e-3
    expected = pymap3d.geodetic2ned(lat_q, lon_q, alt_q, LAT0, LON0, ALT0)
    assert est.position_ned_m == pytest.approx(expected, abs=1e-6)
    # cm/s NED -> m/s; the origin's axes differ from the vehicle's by < 1e-3 rad here
    assert est.velocity_ned_mps == pytest.approx((1.5, -2.3, 0.4), abs=5e-3)
    assert est.vehicle == "target" and est.source == "mavlink"
    assert est.covariance_ned_m2 == pytest.approx((2.25, 0, 0, 0, 2.25, 0, 0, 0, 9.0))


def test_altitude_above_origin_is_negative_down() -> None:
    est = converter().convert(gpi(alt_m=ALT0 + 10.0), T0)
    assert est is not None
    assert est.position_ned_m == pytest.approx((0.0, 0.0, -10.0), abs=1e-6)


def test_a_gnss_fix_states_its_configured_bias_share_and_odometry_none() -> None:
    # Off by default: PX4 sends ODOMETRY and GNSS fixes under this one source, and the
    # tracker takes a sample's bias as its whole source's (settings.gnss_bias_share).
    est = converter().convert(gpi(alt_m=ALT0), T0)
    assert est is not None and est.bias_covariance_ned_m2 is None
    # Configured (a target sending GNSS fixes alone): a GNSS error stays for minutes, so the
    # tracker must not average it as noise.
    est = converter(gnss_bias_share=0.5).convert(gpi(alt_m=ALT0), T0)
    assert est is not None and est.bias_covariance_ned_m2 is not None
    assert est.bias_covariance_ned_m2 == pytest.approx(
        tuple(0.5 * c for c in est.covariance_ned_m2)
    )
    est = converter(gnss_bias_share=0.5).convert(odom((1.0, 2.0, -3.0), (0.5, 0.0, -0.1)), T0)
    assert est is not None and est.bias_covariance_ned_m2 is None
    with pytest.raises(ValueError):  # the white rest must stay wide enough for the gate
        converter(gnss_bias_share=0.95)


def test_velocity_is_rotated_into_the_origin_axes_far_away() -> None:
    """10 km east the local vertical is tilted 1.6 mrad: a pure climb has an east component."""
    c = converter()
    lon = LON0 + 10_000.0 / (111_320.0 * math.cos(math.radians(LAT0)))
    est = c.convert(gpi(lon_deg=lon, v_cmps=(0, 0, -1000)), T0)
    assert est is not None and est.velocity_ned_mps is not None
    tilt = 10_000.0 / 6_378_137.0
    assert est.velocity_ned_mps[1] == pytest.approx(10.0 * tilt, rel=0.05)
    assert est.velocity_ned_mps[2] == pytest.approx(-10.0, abs=1e-3)


# ---- GLOBAL_POSITION_INT rejections ------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"lat_e7": INT32_MAX}, "unknown_sentinel"),
        ({"lon_e7": INT32_MAX}, "unknown_sentinel"),
        ({"alt_mm": INT32_MAX}, "unknown_sentinel"),
        ({"lat_e7": 910_000_000}, "out_of_range"),
        ({"lat_e7": -910_000_000}, "out_of_range"),
        ({"lon_e7": 1_810_000_000}, "out_of_range"),
        ({"lat_e7": 0, "lon_e7": 0}, "no_fix"),
        ({"lat_deg": LAT0 + 2.0}, "too_far"),  # 222 km from the origin
        ({"sysid": 7}, "unmapped_sysid"),
    ],
)
def test_global_position_int_rejections_are_counted(kwargs: dict, reason: str) -> None:
    c = converter()
    assert c.convert(gpi(**kwargs), T0) is None
    assert c.counters[f"rejected.{reason}"] == 1
    assert c.counters["rejected.total"] == 1
    assert not any(k.startswith("accepted.") for k in c.counters)


def test_other_message_types_are_ignored_not_rejected() -> None:
    c = converter()
    hb = wire(mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3))
    assert c.convert(hb, T0) is None
    assert c.counters["ignored"] == 1 and c.counters["rejected.total"] == 0


# ---- ODOMETRY -------------------------------------------------------------------------------


def test_odometry_local_ned_is_offset_by_the_vehicle_local_frame() -> None:
    c = MavlinkPoseConverter(
        LAT0,
        LON0,
        ALT0,
        {2: "target"},
        local_frames={"target": LocalFrame(offset_ned_m=(10.0, -5.0, -2.0), yaw_deg=90.0)},
    )
    est = c.convert(odom((1.0, 2.0, -3.0), (0.5, 0.0, -0.1)), T0)
    assert est is not None
    # LOCAL_NED is north-aligned by definition: only the offset applies, not the yaw
    assert est.position_ned_m == pytest.approx((11.0, -3.0, -5.0), abs=1e-6)
    assert est.velocity_ned_mps == pytest.approx((0.5, 0.0, -0.1), abs=1e-6)
    # no covariance given (NaN first element): the configured default
    assert est.covariance_ned_m2 == pytest.approx((0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01))


def test_odometry_default_local_frame_is_ours() -> None:
    c = MavlinkPoseConverter(LAT0, LON0, ALT0, {2: "target"})
    est = c.convert(odom((1.0, 2.0, -3.0)), T0)
    assert est is not None and est.position_ned_m == pytest.approx((1.0, 2.0, -3.0), abs=1e-6)


def test_odometry_local_frd_is_rotated_by_its_heading() -> None:
    est = converter().convert(
        odom(
            (1.0, 0.0, -1.0),
            (2.0, 0.0, 0.0),
            frame_id=mavlink2.MAV_FRAME_LOCAL_FRD,
            child_frame_id=mavlink2.MAV_FRAME_LOCAL_FRD,
        ),
        T0,
    )
    assert est is not None
    # FRD x axis points east (yaw 90°): 1 m forward = 1 m east, plus the offset
    assert est.position_ned_m == pytest.approx((10.0, -4.0, -3.0), abs=1e-6)
    assert est.velocity_ned_mps == pytest.approx((0.0, 2.0, 0.0), abs=1e-6)


def test_odometry_body_frd_velocity_is_rotated_by_the_attitude() -> None:
    """PX4 sends child_frame_id BODY_FRD: velocity in the body frame, q = body -> local."""
    yaw = math.radians(90.0)
    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))  # heading east
    est = converter().convert(
        odom((0.0, 0.0, 0.0), (3.0, 0.0, 0.5), child_frame_id=mavlink2.MAV_FRAME_BODY_FRD, q=q),
        T0,
    )
    assert est is not None
    assert est.velocity_ned_mps == pytest.approx((0.0, 3.0, 0.5), abs=1e-6)


def test_odometry_velocity_nan_means_unknown_not_rejected() -> None:
    c = converter()
    est = c.convert(odom((1.0, 1.0, -1.0), (NAN, NAN, NAN)), T0)
    assert est is not None and est.velocity_ned_mps is None
    est = c.convert(
        odom(
            (1.0, 1.0, -1.0),
            (1.0, 0.0, 0.0),
            child_frame_id=mavlink2.MAV_FRAME_BODY_FRD,
            q=(NAN, NAN, NAN, NAN),
            time_usec=2_000_000,
        ),
        T0 + 1,
    )
    assert est is not None and est.velocity_ned_mps is None
    assert c.counters["velocity_unknown_attitude"] == 1


def upper_triangle(c6: np.ndarray) -> list[float]:
    return [float(c6[i, j]) for i in range(6) for j in range(i, 6)]


def test_odometry_covariance_upper_triangle_mapping() -> None:
    c6 = np.diag([0.04, 0.09, 0.16, 0.01, 0.01, 0.01])
    c6[0, 1] = c6[1, 0] = 0.02
    c6[0, 2] = c6[2, 0] = -0.01
    c6[1, 2] = c6[2, 1] = 0.03
    c6[0, 3] = c6[3, 0] = 0.005  # position-attitude terms are not ours
    ut = upper_triangle(c6)
    assert len(ut) == 21
    block = position_cov_from_upper_triangle(ut)
    assert block is not None
    np.testing.assert_allclose(block, c6[:3, :3])

    c = MavlinkPoseConverter(LAT0, LON0, ALT0, {2: "target"})
    est = c.convert(odom(cov=ut), T0)
    assert est is not None
    np.testing.assert_allclose(np.reshape(est.covariance_ned_m2, (3, 3)), c6[:3, :3], atol=1e-7)


def test_odometry_covariance_in_frd_is_rotated() -> None:
    c6 = np.diag([0.25, 0.01, 0.04, 0.0, 0.0, 0.0])  # long along forward
    est = converter().convert(
        odom(cov=upper_triangle(c6), frame_id=mavlink2.MAV_FRAME_LOCAL_FRD), T0
    )
    assert est is not None
    cov = np.reshape(est.covariance_ned_m2, (3, 3))
    np.testing.assert_allclose(np.diag(cov), [0.01, 0.25, 0.04], atol=1e-7)  # forward = east


def test_odometry_malformed_covariance_falls_back_and_zero_is_floored() -> None:
    c = MavlinkPoseConverter(LAT0, LON0, ALT0, {2: "target"})
    bad = upper_triangle(np.diag([0.04, 0.04, 0.04, 0, 0, 0]))
    bad[1] = 1.0  # |xy| > sqrt(xx yy): not positive semi-definite
    est = c.convert(odom(cov=bad), T0)
    assert est is not None and est.covariance_ned_m2[0] == pytest.approx(0.01)
    assert c.counters["cov_fallback"] == 1
    est = c.convert(odom(cov=[0.0] * 21, time_usec=2_000_000), T0 + 1)
    assert est is not None
    assert np.diag(np.reshape(est.covariance_ned_m2, (3, 3))) == pytest.approx([1e-6] * 3)
    assert position_cov_from_upper_triangle([NAN] * 21) is None
    assert position_cov_from_upper_triangle([0.1] * 5 + [NAN] + [0.1] * 15) is not None  # yaw term


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"xyz": (NAN, 0.0, 0.0)}, "not_finite"),
        ({"xyz": (0.0, 0.0, float("inf"))}, "not_finite"),
        ({"frame_id": mavlink2.MAV_FRAME_BODY_FRD}, "unsupported_frame"),
        ({"frame_id": mavlink2.MAV_FRAME_LOCAL_ENU}, "unsupported_frame"),
        ({"quality": -1}, "estimator_failed"),
        ({"xyz": (2e5, 0.0, 0.0)}, "too_far"),
        ({"sysid": 9}, "unmapped_sysid"),
    ],
)
def test_odometry_rejections_are_counted(kwargs: dict, reason: str) -> None:
    c = converter()
    assert c.convert(odom(**kwargs), T0) is None
    assert c.counters[f"rejected.{reason}"] == 1 and c.counters["rejected.total"] == 1


def test_odometry_unix_time_usec_is_trusted_when_plausible() -> None:
    c = converter()
    est = c.convert(odom(time_usec=int((T0 - 0.02) * 1e6)), T0)
    assert est is not None and est.stamp == pytest.approx(T0 - 0.02, abs=1e-6)
    # a Unix stamp 10 s old is not believed: the latency-floor estimator takes over
    est = c.convert(odom(time_usec=int((T0 - 10.0) * 1e6), xyz=(0.1, 0, 0)), T0 + 1.0)
    assert est is not None and est.stamp == pytest.approx(T0 + 1.0)
    assert c.counters["unix_time_untrusted"] == 1


def test_odometry_reset_counter_change_reanchors_the_jump_gate() -> None:
    c = converter()
    assert c.convert(odom((0.0, 0.0, 0.0), time_usec=1_000_000), T0) is not None
    assert c.convert(odom((50.0, 0.0, 0.0), time_usec=1_100_000), T0 + 0.1) is None  # jump
    est = c.convert(odom((50.0, 0.0, 0.0), time_usec=1_200_000, reset_counter=1), T0 + 0.2)
    assert est is not None
    assert c.counters["odometry_resets"] == 1


# ---- ADSB_VEHICLE ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("heading_cdeg", "expected"),
    [
        (0, (10.0, 0.0)),
        (9000, (0.0, 10.0)),
        (18000, (-10.0, 0.0)),
        (27000, (0.0, -10.0)),
        (4500, (10 / math.sqrt(2), 10 / math.sqrt(2))),
    ],
)
def test_adsb_heading_and_speed_to_ned(heading_cdeg: int, expected: tuple[float, float]) -> None:
    v = adsb_velocity_ned(heading_cdeg, 1000, 250)
    assert v == pytest.approx((*expected, -2.5), abs=1e-9)  # ver_velocity is positive up


def test_adsb_vehicle_conversion() -> None:
    c = converter(adsb_latency_s=0.1)
    est = c.convert(adsb(LAT0 + 0.000899, LON0, ALT0 + 12.0, tslc_s=1), T0)
    assert est is not None
    assert est.vehicle == "target"
    expected = pymap3d.geodetic2ned(
        round((LAT0 + 0.000899) * 1e7) * 1e-7,
        round(LON0 * 1e7) * 1e-7,
        ALT0 + 12.0,
        LAT0,
        LON0,
        ALT0,
    )
    assert est.position_ned_m == pytest.approx(expected, abs=1e-6)
    assert est.velocity_ned_mps == pytest.approx((0.0, 10.0, -2.0), abs=1e-3)
    assert est.stamp == pytest.approx(T0 - 0.1 - 1.0)  # receive - latency - time since contact
    assert est.covariance_ned_m2 == pytest.approx((25, 0, 0, 0, 25, 0, 0, 0, 64))


def test_adsb_velocity_needs_its_flags() -> None:
    c = converter()
    est = c.convert(adsb(flags=ADSB_FLAGS_VALID_COORDS | ADSB_FLAGS_VALID_ALTITUDE), T0)
    assert est is not None and est.velocity_ned_mps is None
    est = c.convert(adsb(heading_cdeg=36000, lat_deg=LAT0 + 1e-5), T0 + 1)
    assert est is not None and est.velocity_ned_mps is None
    assert c.counters["adsb_no_velocity"] == 2


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"icao": 0x123456}, "unmapped_icao"),
        ({"flags": ADSB_FLAGS_VALID_ALTITUDE}, "missing_fields"),
        ({"flags": ADSB_FLAGS_VALID_COORDS}, "missing_fields"),
        ({"lat_e7": INT32_MAX}, "unknown_sentinel"),
        ({"lat_e7": 950_000_000}, "out_of_range"),
    ],
)
def test_adsb_rejections_are_counted(kwargs: dict, reason: str) -> None:
    c = converter()
    assert c.convert(adsb(**kwargs), T0) is None
    assert c.counters[f"rejected.{reason}"] == 1 and c.counters["rejected.total"] == 1


def test_parse_icao() -> None:
    assert parse_icao("ABCDEF") == 0xABCDEF == parse_icao("0xabcdef") == parse_icao(0xABCDEF)
    with pytest.raises(ValueError):
        parse_icao("XYZ")
    with pytest.raises(ValueError):
        parse_icao("1000000")


# ---- jump gate and ordering -------------------------------------------------------------------


def _north(m: float) -> float:
    return LAT0 + m / 111_200.0


def test_jump_is_rejected_and_a_consistent_new_position_reanchors() -> None:
    c = converter(max_speed_mps=60.0, jump_margin_m=5.0, jump_confirm_count=3)
    assert c.convert(gpi(_north(0.0), boot_ms=1000), T0) is not None
    assert c.convert(gpi(_north(8.0), boot_ms=1100), T0 + 0.1) is not None  # 80 m/s but margin
    assert c.convert(gpi(_north(500.0), boot_ms=1200), T0 + 0.2) is None  # 4.9 km/s
    assert c.counters["rejected.jump"] == 1
    assert c.convert(gpi(_north(501.0), boot_ms=1300), T0 + 0.3) is None
    est = c.convert(gpi(_north(502.0), boot_ms=1400), T0 + 0.4)  # third consistent fix
    assert est is not None and est.position_ned_m[0] == pytest.approx(502.0, abs=0.5)
    assert c.counters["rejected.jump"] == 2 and c.counters["jump_reanchored"] == 1
    assert c.convert(gpi(_north(503.0), boot_ms=1500), T0 + 0.5) is not None


def test_isolated_outlier_does_not_reanchor() -> None:
    c = converter(jump_confirm_count=2)
    assert c.convert(gpi(_north(0.0), boot_ms=1000), T0) is not None
    assert c.convert(gpi(_north(900.0), boot_ms=1100), T0 + 0.1) is None
    assert c.convert(gpi(_north(-900.0), boot_ms=1200), T0 + 0.2) is None  # not consistent
    assert c.convert(gpi(_north(1.0), boot_ms=1300), T0 + 0.3) is not None
    assert c.counters["jump_reanchored"] == 0


def test_duplicate_and_out_of_order_stamps_are_rejected() -> None:
    c = converter()
    assert c.convert(gpi(boot_ms=2000), T0) is not None
    assert c.convert(gpi(boot_ms=2000), T0 + 0.01) is None  # duplicate
    assert c.convert(gpi(boot_ms=1900), T0 + 0.02) is None  # reordered by the link
    assert c.counters["rejected.out_of_order"] == 2


def test_gates_are_per_vehicle() -> None:
    c = converter()
    assert c.convert(gpi(_north(0.0), boot_ms=1000), T0) is not None
    assert c.convert(gpi(_north(5000.0), boot_ms=1000, sysid=1), T0 + 0.01) is not None
    assert c.counters["accepted.GLOBAL_POSITION_INT"] == 2


# ---- clock offset -----------------------------------------------------------------------------


def test_sender_clock_offset_is_the_latency_floor() -> None:
    clock = SenderClock(drift_ppm=0.0)
    boot_epoch = T0 - 1000.0  # sender booted 1000 s before T0
    latencies = [0.050, 0.020, 0.080, 0.010, 0.030]
    stamps = []
    for i, lat in enumerate(latencies):
        sent = 1000.0 + 0.1 * i
        received = boot_epoch + sent + lat
        stamp = clock.to_unix(sent, received)
        assert stamp <= received + 1e-9  # never later than it arrived
        stamps.append(stamp - (boot_epoch + sent))  # stamp error vs true time
    assert clock.offset_s == pytest.approx(boot_epoch + 0.010)
    # error = floor so far - true latency floor: shrinks as lower-latency samples arrive
    assert stamps == pytest.approx([0.050, 0.020, 0.020, 0.010, 0.010])


def test_sender_clock_follows_a_slow_sender_clock_within_the_drift_bound() -> None:
    clock = SenderClock(drift_ppm=100.0)
    # sender clock 50 ppm slow: received - sent grows by 50 us per second
    for k in range(0, 3600, 10):
        received = T0 + k
        sent = 100.0 + k * (1 - 50e-6)
        stamp = clock.to_unix(sent, received - 0.0)
        assert received - stamp == pytest.approx(0.0, abs=1e-3)


def test_sender_clock_resets_on_reboot_and_on_a_step() -> None:
    clock = SenderClock(reset_s=2.0)
    clock.to_unix(500.0, T0)
    clock.to_unix(500.1, T0 + 0.1)
    assert clock.to_unix(1.0, T0 + 0.2) == pytest.approx(T0 + 0.2)  # rebooted: time went back
    assert clock.resets == 1
    clock.to_unix(1.1, T0 + 0.3)
    assert clock.to_unix(1.2, T0 + 10.4) == pytest.approx(T0 + 10.4)  # offset jumped 10 s
    assert clock.resets == 2


def test_offset_estimation_through_the_converter_is_per_sender() -> None:
    c = converter()
    boot_epoch_2, boot_epoch_1 = T0 - 100.0, T0 - 5000.0
    e1 = c.convert(gpi(boot_ms=100_000, sysid=2), boot_epoch_2 + 100.0 + 0.08)
    e2 = c.convert(gpi(boot_ms=100_100, sysid=2), boot_epoch_2 + 100.1 + 0.02)
    e3 = c.convert(gpi(boot_ms=100_200, sysid=2), boot_epoch_2 + 100.2 + 0.05)
    f1 = c.convert(gpi(boot_ms=5_000_000, sysid=1), boot_epoch_1 + 5000.0 + 0.03)
    assert e1 and e2 and e3 and f1
    assert e1.stamp == pytest.approx(boot_epoch_2 + 100.0 + 0.08)
    assert e2.stamp == pytest.approx(boot_epoch_2 + 100.1 + 0.02)  # floor 20 ms now
    assert e3.stamp == pytest.approx(boot_epoch_2 + 100.2 + 0.02)
    assert f1.stamp == pytest.approx(boot_epoch_1 + 5000.0 + 0.03)  # its own clock
    assert len(c.clocks) == 2


def test_time_zero_means_untimed() -> None:
    c = converter(untimed_latency_s=0.2)
    est = c.convert(gpi(boot_ms=0), T0)
    assert est is not None and est.stamp == pytest.approx(T0 - 0.2)


# ---- datagram parsing ------------------------------------------------------------------------


def _packed(sysid: int = 2) -> bytes:
    tx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return mavlink2.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(tx)


def test_garbage_datagram_does_not_swallow_the_next_packets() -> None:
    """A header claiming 200 bytes would make a stream parser eat the following datagrams."""
    p = DatagramParser()
    assert p.parse(bytes([0xFD, 200, 0, 0, 0, 0, 0, 0, 0, 0])) == []
    assert p.truncated == 1
    good = _packed()
    assert [m.get_type() for m in p.parse(good)] == ["HEARTBEAT"]
    assert [m.get_type() for m in p.parse(good + good)] == ["HEARTBEAT", "HEARTBEAT"]
    assert p.parse(good[: len(good) // 2]) == [] and p.truncated == 2
    assert len(p.parse(good)) == 1


def test_bad_crc_and_noise_are_counted() -> None:
    p = DatagramParser()
    bad = bytearray(_packed())
    bad[-1] ^= 0xFF
    assert p.parse(bytes(bad)) == []
    assert p.parse(b"hello, not mavlink") == []
    assert p.parse(os.urandom(300).replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00")) == []
    assert p.bad_data >= 3
    assert len(p.parse(_packed())) == 1


def test_mavlink1_packets_parse_too() -> None:
    tx = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
    msg = mavlink2.MAVLink_global_position_int_message(
        1000, round(LAT0 * 1e7), round(LON0 * 1e7), 488000, 0, 0, 0, 0, 0
    )
    msgs = DatagramParser().parse(msg.pack(tx, force_mavlink1=True))
    assert [m.get_type() for m in msgs] == ["GLOBAL_POSITION_INT"]
    assert converter().convert(msgs[0], T0) is not None


# ---- configuration / CLI ----------------------------------------------------------------------


def test_cli_flags_build_the_config() -> None:
    args = build_parser().parse_args(
        [
            "--source",
            "mavlink",
            "--listen-mavlink",
            "udpin:127.0.0.1:14999",
            "--origin",
            "47.1,8.2,400",
            "--map",
            "2=target",
            "--map",
            "1=follower",
            "--map-icao",
            "ABCDEF=target",
            "--local-frame",
            "target=1,2,3,45",
            "--max-speed",
            "30",
        ]
    )
    cfg = MavlinkSourceConfig.model_validate(overrides_from_args(args))
    assert cfg.listen_mavlink == "udpin:127.0.0.1:14999"
    assert cfg.origin == (47.1, 8.2, 400.0)
    assert cfg.vehicles == {2: "target", 1: "follower"}
    assert cfg.icao_vehicles == {"ABCDEF": "target"}
    assert cfg.local_frames["target"] == LocalFrame(offset_ned_m=(1, 2, 3), yaw_deg=45)
    assert cfg.converter.max_speed_mps == 30.0
    conv = converter_from_config(cfg)
    assert conv.icao_vehicles == {0xABCDEF: "target"}


@pytest.mark.parametrize(
    "argv",
    [
        ["--map", "2=target"],  # no origin
        ["--origin", "47,8", "--map", "2=target"],
        ["--origin", "47,8,400", "--map", "two=target"],
        ["--origin", "47,8,400", "--map", "2=bad/name"],
        ["--origin", "47,8,400", "--map-icao", "XYZ=target"],
        ["--origin", "95,8,400"],
    ],
)
def test_bad_command_lines_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    from services.runtime.config import ConfigError

    # services.cli turns a ConfigError into one line on stderr and exit 2
    with pytest.raises((SystemExit, ConfigError)) as exc:
        main_mavlink(argv)
    if isinstance(exc.value, SystemExit):
        assert exc.value.code == 2
