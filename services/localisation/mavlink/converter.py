"""Pure MAVLink -> PoseEstimate conversion (no I/O; the reception time is passed in).

Messages used (everything else is ignored and counted):

- ``GLOBAL_POSITION_INT`` (the autopilot's fused global position): lat/lon 1e-7 deg, ``alt``
  mm AMSL, vx/vy/vz cm/s NED. Geodetic -> NED about the origin with ``pymap3d.geodetic2ned``
  (WGS84); the origin altitude is AMSL like ``alt`` (a geoid undulation common to both cancels
  over a flying area). The velocity is rotated from the vehicle's NED axes to the origin's.
  Covariance from settings (GPS-grade).
- ``ODOMETRY`` with ``frame_id`` ``MAV_FRAME_LOCAL_NED`` or ``MAV_FRAME_LOCAL_FRD``: position
  in the sender's local frame, placed in ours by a per-vehicle :class:`LocalFrame` (origin
  offset in our NED, and the heading of the FRD x axis). Velocity in ``child_frame_id``
  (``BODY_FRD`` is rotated by the attitude ``q``, as PX4 sends it). ``pose_covariance`` (upper
  triangle of 6x6, NaN first element = unknown) is used when valid, else settings.
  ``quality == -1`` (estimator failed) is rejected; a change of ``reset_counter`` re-anchors
  the jump gate.
- ``ADSB_VEHICLE``: ICAO address -> vehicle (separate map; the sysid is the receiver's),
  lat/lon 1e-7 deg, altitude mm, ``flags`` say which fields are valid; hor_velocity cm/s +
  heading (course over ground) cdeg + ver_velocity cm/s *positive up* -> NED velocity.

Time (``stamp`` = when the position was true): the sender's clock (``time_boot_ms`` /
``time_usec`` since boot) has an unknown epoch; per sender (sysid, compid) a
:class:`~services.localisation.mavlink.clock.SenderClock` maps it to Unix time.
``ODOMETRY.time_usec`` that looks like Unix time (> 1e9 s) is trusted when plausible (hosts
are NTP-synchronised: docs/architecture.md "Time"). ``ADSB_VEHICLE`` has no time field:
``received - adsb_latency_s - tslc``.

Rejections (counted as ``rejected.<reason>``, logged rate-limited, never published): NaN/inf,
lat/lon out of range, INT32_MAX "unknown" sentinels, (0, 0) "no fix", unmapped sysid or ICAO,
missing ADSB flags, unsupported frames, positions too far from the origin, and what the jump
gate (:mod:`services.localisation.mavlink.gate`) refuses.
"""

from __future__ import annotations

import collections
import logging
import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import pymap3d
from pydantic import ValidationError

from schemas.models import PoseEstimate
from services.localisation.mavlink.clock import SenderClock
from services.localisation.mavlink.fix import Fix, RejectedError, RejectReason, SenderTime
from services.localisation.mavlink.gate import JumpGates
from services.localisation.mavlink.geometry import (
    adsb_velocity_ned,
    cov_tuple,
    diag_cov,
    position_cov_from_upper_triangle,
    rot_from_quaternion,
    rot_ned_from_ecef,
    rot_yaw,
)
from services.localisation.mavlink.settings import ConverterSettings, LocalFrame, vehicle_name
from services.mavlink_common import mavlink2
from services.runtime.logs import RateLimitedLog

log = logging.getLogger("safefollow.localisation.mavlink")

INT32_MAX = 2**31 - 1
UINT16_MAX = 2**16 - 1
UNIX_TIME_THRESHOLD_S = 1.0e9  # a "since boot" clock this large would be 31 years of uptime

MAV_FRAME_LOCAL_NED = mavlink2.MAV_FRAME_LOCAL_NED
MAV_FRAME_LOCAL_FRD = mavlink2.MAV_FRAME_LOCAL_FRD
MAV_FRAME_BODY_FRD = mavlink2.MAV_FRAME_BODY_FRD
ADSB_FLAGS_VALID_COORDS = mavlink2.ADSB_FLAGS_VALID_COORDS
ADSB_FLAGS_VALID_ALTITUDE = mavlink2.ADSB_FLAGS_VALID_ALTITUDE
ADSB_FLAGS_VALID_HEADING = mavlink2.ADSB_FLAGS_VALID_HEADING
ADSB_FLAGS_VALID_VELOCITY = mavlink2.ADSB_FLAGS_VALID_VELOCITY
ADSB_FLAGS_VERTICAL_VELOCITY_VALID = mavlink2.ADSB_FLAGS_VERTICAL_VELOCITY_VALID

HANDLED_TYPES = frozenset({"GLOBAL_POSITION_INT", "ODOMETRY", "ADSB_VEHICLE"})


class MavlinkPoseConverter:
    """Pure MAVLink -> :class:`PoseEstimate` conversion (no I/O; time is passed in).

    ``vehicles`` maps a MAVLink sysid to a vehicle name (GLOBAL_POSITION_INT, ODOMETRY);
    ``icao_vehicles`` maps an ICAO address to a vehicle name (ADSB_VEHICLE); ``local_frames``
    places each vehicle's ODOMETRY local frame in ours (default: coincident, north-aligned).
    ``counters`` holds ``accepted.<TYPE>``, ``rejected.<reason>``, ``rejected.total``,
    ``ignored`` and a few notes (``clock_resets``, ``jump_reanchored``, ``cov_fallback``, ...).
    """

    def __init__(
        self,
        origin_lat_deg: float,
        origin_lon_deg: float,
        origin_alt_m: float,
        vehicles: Mapping[int, str],
        *,
        icao_vehicles: Mapping[int, str] | None = None,
        local_frames: Mapping[str, LocalFrame] | None = None,
        settings: ConverterSettings | None = None,
    ) -> None:
        if not (math.isfinite(origin_lat_deg) and -90.0 < origin_lat_deg < 90.0) or not (
            math.isfinite(origin_lon_deg) and -180.0 <= origin_lon_deg <= 180.0
        ):
            raise ValueError(f"origin ({origin_lat_deg!r}, {origin_lon_deg!r}) is not a lat/lon")
        if not math.isfinite(origin_alt_m):
            raise ValueError(f"origin altitude {origin_alt_m!r} is not finite")
        self.origin = (float(origin_lat_deg), float(origin_lon_deg), float(origin_alt_m))
        self.vehicles = {int(k): vehicle_name(v) for k, v in vehicles.items()}
        self.icao_vehicles = {int(k): vehicle_name(v) for k, v in (icao_vehicles or {}).items()}
        self.local_frames = dict(local_frames or {})
        self.settings = settings or ConverterSettings()
        self.counters: collections.Counter[str] = collections.Counter()
        self.clocks: dict[tuple[int, int, str], SenderClock] = {}
        self._rot_origin = rot_ned_from_ecef(origin_lat_deg, origin_lon_deg)
        self._gates = JumpGates(self.settings, self.counters)
        self._reject_log = RateLimitedLog(log, period_s=1.0)
        s = self.settings
        self._cov_gps = diag_cov(s.gps_sigma_h_m, s.gps_sigma_v_m)
        self._cov_adsb = diag_cov(s.adsb_sigma_h_m, s.adsb_sigma_v_m)
        share = s.gnss_bias_share  # 0: the fixes state no bias (all of it white)
        self._bias_gps = tuple(share * c for c in self._cov_gps) if share > 0.0 else None
        self._bias_adsb = tuple(share * c for c in self._cov_adsb) if share > 0.0 else None
        self._cov_odom = np.diag(
            [s.odometry_sigma_h_m**2, s.odometry_sigma_h_m**2, s.odometry_sigma_v_m**2]
        )

    # ---- public --------------------------------------------------------------------------

    def convert(self, msg: Any, received_unix_s: float) -> PoseEstimate | None:
        """One decoded pymavlink message -> a PoseEstimate, or None (ignored or rejected).

        ``sent_at`` is set to ``received_unix_s``; the runner overwrites it with the publish
        time (and ``seq``).
        """
        mtype = msg.get_type()
        if mtype not in HANDLED_TYPES:
            self.counters["ignored"] += 1
            return None
        try:
            if mtype == "GLOBAL_POSITION_INT":
                fix = self._global_position_int(msg, received_unix_s)
            elif mtype == "ODOMETRY":
                fix = self._odometry(msg, received_unix_s)
            else:
                fix = self._adsb_vehicle(msg, received_unix_s)
            self._gates.check(fix, mtype)
            estimate = PoseEstimate(
                stamp=fix.stamp_s,
                vehicle=fix.vehicle,
                source=self.settings.source,
                position_ned_m=tuple(float(v) for v in fix.position_ned_m),
                covariance_ned_m2=fix.covariance,
                bias_covariance_ned_m2=fix.bias_covariance,
                velocity_ned_mps=(
                    None
                    if fix.velocity_ned_mps is None
                    else tuple(float(v) for v in fix.velocity_ned_mps)
                ),
                sent_at=received_unix_s,
            )
        except RejectedError as rej:
            self._reject(mtype, msg, rej.reason, rej.detail)
            return None
        except ValidationError as exc:
            self._reject(mtype, msg, RejectReason.INVALID, str(exc.errors(include_url=False)[:1]))
            return None
        self._gates.commit(fix, mtype)
        self.counters[f"accepted.{mtype}"] += 1
        return estimate

    def convert_all(self, msgs: Iterable[Any], received_unix_s: float) -> list[PoseEstimate]:
        out = []
        for m in msgs:
            est = self.convert(m, received_unix_s)
            if est is not None:
                out.append(est)
        return out

    def geodetic_to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        n, e, d = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, *self.origin)
        return np.array([float(n), float(e), float(d)])

    def ned_velocity_to_origin(
        self, lat_deg: float, lon_deg: float, velocity_ned_mps: np.ndarray
    ) -> np.ndarray:
        """A velocity in the NED axes at (lat, lon) expressed in the origin's NED axes."""
        local = rot_ned_from_ecef(lat_deg, lon_deg)
        return self._rot_origin @ (local.T @ velocity_ned_mps)

    # ---- per message ---------------------------------------------------------------------

    def _sysid_vehicle(self, msg: Any) -> str:
        sysid = int(msg.get_srcSystem())
        vehicle = self.vehicles.get(sysid)
        if vehicle is None:
            raise RejectedError(RejectReason.UNMAPPED_SYSID, f"sysid {sysid} not mapped")
        return vehicle

    def _clock(self, msg: Any, domain: str) -> SenderClock:
        key = (int(msg.get_srcSystem()), int(msg.get_srcComponent()), domain)
        clock = self.clocks.get(key)
        if clock is None:
            s = self.settings
            clock = self.clocks[key] = SenderClock(s.clock_drift_ppm, s.clock_reset_s)
        return clock

    def _boot_stamp(
        self, msg: Any, sent_s: float, received_unix_s: float
    ) -> tuple[float, SenderTime | None]:
        if sent_s <= 0.0:
            self.counters["untimed"] += 1
            return received_unix_s - self.settings.untimed_latency_s, None
        return self._estimated_stamp(msg, "boot", sent_s, received_unix_s)

    def _estimated_stamp(
        self, msg: Any, domain: str, sent_s: float, received_unix_s: float
    ) -> tuple[float, SenderTime]:
        clock = self._clock(msg, domain)
        before = clock.resets
        stamp = clock.to_unix(sent_s, received_unix_s)
        if clock.resets != before:
            self.counters["clock_resets"] += 1
            log.info(
                "sender %d/%d clock re-estimated (reboot or step)",
                msg.get_srcSystem(),
                msg.get_srcComponent(),
            )
        epoch = (int(msg.get_srcSystem()), int(msg.get_srcComponent()), domain, clock.resets)
        return stamp, (epoch, sent_s)

    def _geodetic(self, lat_e7: int, lon_e7: int, alt_mm: int) -> tuple[float, float, float]:
        if INT32_MAX in (lat_e7, lon_e7, alt_mm):
            raise RejectedError(RejectReason.UNKNOWN_SENTINEL, "lat/lon/alt is INT32_MAX (unknown)")
        if lat_e7 == 0 and lon_e7 == 0:
            raise RejectedError(RejectReason.NO_FIX, "lat = lon = 0 (no fix)")
        lat, lon = lat_e7 * 1e-7, lon_e7 * 1e-7
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise RejectedError(RejectReason.OUT_OF_RANGE, f"lat {lat:.7f} lon {lon:.7f}")
        return lat, lon, alt_mm * 1e-3

    def _check_distance(self, position: np.ndarray) -> None:
        dist = float(np.linalg.norm(position))
        if not math.isfinite(dist):
            raise RejectedError(RejectReason.NOT_FINITE, "position is not finite")
        if dist > self.settings.max_distance_from_origin_m:
            raise RejectedError(RejectReason.TOO_FAR, f"{dist:.0f} m from the origin")

    def _global_position_int(self, msg: Any, received_unix_s: float) -> Fix:
        vehicle = self._sysid_vehicle(msg)
        lat, lon, alt = self._geodetic(int(msg.lat), int(msg.lon), int(msg.alt))
        position = self.geodetic_to_ned(lat, lon, alt)
        self._check_distance(position)
        v_local = np.array([msg.vx, msg.vy, msg.vz], dtype=float) * 0.01
        velocity = self.ned_velocity_to_origin(lat, lon, v_local)
        stamp, sender_time = self._boot_stamp(msg, int(msg.time_boot_ms) * 1e-3, received_unix_s)
        return Fix(vehicle, position, self._cov_gps, velocity, stamp, sender_time=sender_time,
                   bias_covariance=self._bias_gps)

    def _odometry(self, msg: Any, received_unix_s: float) -> Fix:
        vehicle = self._sysid_vehicle(msg)
        frame_id = int(msg.frame_id)
        if frame_id not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD):
            raise RejectedError(RejectReason.UNSUPPORTED_FRAME, f"frame_id {frame_id}")
        if int(msg.quality) == -1:
            raise RejectedError(RejectReason.ESTIMATOR_FAILED, "quality -1 (estimator failed)")
        xyz = np.array([msg.x, msg.y, msg.z], dtype=float)
        if not np.all(np.isfinite(xyz)):
            raise RejectedError(RejectReason.NOT_FINITE, f"x, y, z = {xyz.tolist()}")
        lf = self.local_frames.get(vehicle, LocalFrame())
        r_frame = rot_yaw(lf.yaw_deg) if frame_id == MAV_FRAME_LOCAL_FRD else np.eye(3)
        position = np.asarray(lf.offset_ned_m, dtype=float) + r_frame @ xyz
        self._check_distance(position)

        velocity: np.ndarray | None = None
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        child = int(msg.child_frame_id)
        if np.all(np.isfinite(v)):
            if child == MAV_FRAME_BODY_FRD:
                try:
                    velocity = r_frame @ (rot_from_quaternion(msg.q) @ v)
                except ValueError:
                    self.counters["velocity_unknown_attitude"] += 1
            elif child == MAV_FRAME_LOCAL_NED:
                velocity = v
            elif child == MAV_FRAME_LOCAL_FRD:
                velocity = rot_yaw(lf.yaw_deg) @ v
            else:
                self.counters["velocity_frame_unsupported"] += 1

        c = position_cov_from_upper_triangle(list(msg.pose_covariance))
        if c is None:
            if math.isfinite(float(msg.pose_covariance[0])):
                self.counters["cov_fallback"] += 1  # given but malformed / not PSD
            c = self._cov_odom
        else:
            c = r_frame @ c @ r_frame.T
            floor = self.settings.min_variance_m2
            for i in range(3):
                c[i, i] = max(c[i, i], floor)

        time_usec = int(msg.time_usec)
        sent_s = time_usec * 1e-6
        if sent_s > UNIX_TIME_THRESHOLD_S:
            stamp, sender_time = self._unix_stamp(msg, sent_s, received_unix_s)
        else:
            stamp, sender_time = self._boot_stamp(msg, sent_s, received_unix_s)
        return Fix(
            vehicle,
            position,
            cov_tuple(c),
            velocity,
            stamp,
            reset_counter=int(msg.reset_counter),
            sender_time=sender_time,
        )

    def _unix_stamp(
        self, msg: Any, sent_s: float, received_unix_s: float
    ) -> tuple[float, SenderTime]:
        s = self.settings
        if (
            s.trust_unix_time
            and received_unix_s - s.unix_time_max_age_s
            <= sent_s
            <= received_unix_s + s.unix_time_future_tolerance_s
        ):
            epoch = (int(msg.get_srcSystem()), int(msg.get_srcComponent()), "unix-trusted")
            return min(sent_s, received_unix_s), (epoch, sent_s)
        self.counters["unix_time_untrusted"] += 1
        return self._estimated_stamp(msg, "unix", sent_s, received_unix_s)

    def _adsb_vehicle(self, msg: Any, received_unix_s: float) -> Fix:
        icao = int(msg.ICAO_address)
        vehicle = self.icao_vehicles.get(icao)
        if vehicle is None:
            raise RejectedError(RejectReason.UNMAPPED_ICAO, f"ICAO {icao:06X} not mapped")
        flags = int(msg.flags)
        need = ADSB_FLAGS_VALID_COORDS | ADSB_FLAGS_VALID_ALTITUDE
        if flags & need != need:
            raise RejectedError(RejectReason.MISSING_FIELDS, f"flags 0x{flags:04x}: no coords/alt")
        lat, lon, alt = self._geodetic(int(msg.lat), int(msg.lon), int(msg.altitude))
        position = self.geodetic_to_ned(lat, lon, alt)
        self._check_distance(position)

        velocity: np.ndarray | None = None
        heading_cdeg, hor_cmps = int(msg.heading), int(msg.hor_velocity)
        horizontal_ok = (
            flags & ADSB_FLAGS_VALID_VELOCITY
            and flags & ADSB_FLAGS_VALID_HEADING
            and 0 <= heading_cdeg < 36000
            and hor_cmps != UINT16_MAX
        )
        # Senders predating ADSB_FLAGS_VERTICAL_VELOCITY_VALID meant VALID_VELOCITY for both.
        vertical_ok = bool(flags & (ADSB_FLAGS_VERTICAL_VELOCITY_VALID | ADSB_FLAGS_VALID_VELOCITY))
        if horizontal_ok and vertical_ok:
            v_local = adsb_velocity_ned(heading_cdeg, hor_cmps, int(msg.ver_velocity))
            velocity = self.ned_velocity_to_origin(lat, lon, v_local)
        else:
            self.counters["adsb_no_velocity"] += 1
        stamp = received_unix_s - self.settings.adsb_latency_s - float(int(msg.tslc))
        return Fix(vehicle, position, self._cov_adsb, velocity, stamp,
                   bias_covariance=self._bias_adsb)

    def _reject(self, mtype: str, msg: Any, reason: RejectReason, detail: str) -> None:
        self.counters[f"rejected.{reason.value}"] += 1
        self.counters["rejected.total"] += 1
        try:
            sender = f"{msg.get_srcSystem()}/{msg.get_srcComponent()}"
        except Exception:  # a malformed header must not stop the count
            sender = "?"
        self._reject_log.warning(
            f"{reason.value}:{mtype}",
            "rejected %s from %s: %s: %s",
            mtype,
            sender,
            reason.value,
            detail,
        )
