"""``safefollow service localisation --source mavlink``: positions from a real MAVLink feed.

Pure core :class:`MavlinkPoseConverter` turns decoded MAVLink messages into
:class:`~schemas.models.PoseEstimate` in the one local NED frame about a configured geodetic
origin; a thin runner (:func:`run_mavlink_source`, entry point :func:`main_mavlink`) reads
MAVLink from a pymavlink connection and publishes on ``<p>/<vehicle>/pose/mavlink``.

Messages used (everything else is ignored and counted):

- ``GLOBAL_POSITION_INT`` (the autopilot's fused global position): lat/lon 1e-7 deg, ``alt``
  mm AMSL, vx/vy/vz cm/s NED. Geodetic -> NED about the origin with ``pymap3d.geodetic2ned``
  (WGS84); the origin altitude is AMSL like ``alt`` (a geoid undulation common to both cancels
  over a flying area). The velocity is rotated from the vehicle's NED axes to the origin's.
  Covariance from config (GPS-grade).
- ``ODOMETRY`` with ``frame_id`` ``MAV_FRAME_LOCAL_NED`` or ``MAV_FRAME_LOCAL_FRD``: position
  in the sender's local frame, placed in ours by a per-vehicle :class:`LocalFrame` (origin
  offset in our NED, and the heading of the FRD x axis). Velocity in ``child_frame_id``
  (``BODY_FRD`` is rotated by the attitude ``q``, as PX4 sends it). ``pose_covariance`` (upper
  triangle of 6x6, NaN first element = unknown) is used when valid, else config.
  ``quality == -1`` (estimator failed) is rejected; a change of ``reset_counter`` re-anchors
  the jump gate.
- ``ADSB_VEHICLE``: ICAO address -> vehicle (separate map; the sysid is the receiver's),
  lat/lon 1e-7 deg, altitude mm, ``flags`` say which fields are valid; hor_velocity cm/s +
  heading (course over ground) cdeg + ver_velocity cm/s *positive up* -> NED velocity.

Time (``stamp`` = when the position was true): the sender's clock (``time_boot_ms`` /
``time_usec`` since boot) has an unknown epoch. Per sender (sysid, compid) a
:class:`SenderClock` estimates boot->Unix offset as the minimum of ``received - sent``
(the latency floor), lets that floor creep up by a bounded drift (a sender clock running slow
would otherwise leave stamps ever older) and resets when the sender's clock steps back
(reboot) or the offset jumps. ``ODOMETRY.time_usec`` that looks like Unix time (> 1e9 s) is
trusted when plausible (hosts are NTP-synchronised: docs/architecture.md "Time").
``ADSB_VEHICLE`` has no time field: ``received - adsb_latency_s - tslc``.

Rejections (counted as ``rejected.<reason>``, logged rate-limited, never published): NaN/inf,
lat/lon out of range, INT32_MAX "unknown" sentinels, (0, 0) "no fix", unmapped sysid or ICAO,
missing ADSB flags, unsupported frames, positions too far from the origin, out-of-order or
duplicate stamps, and jumps faster than ``max_speed_mps`` between consecutive fixes (after
``jump_confirm_count`` mutually consistent rejected fixes the gate re-anchors, so one bad first
fix cannot lock a vehicle out).

UDP: each datagram is parsed on its own (:class:`DatagramParser`), so a truncated or garbage
datagram cannot swallow the valid packets after it (pymavlink's stream parser would wait for
the length the garbage header claims and then drop everything in it).
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: parse MAVLink 2 (and 1) framing

import argparse
import collections
import enum
import logging
import math
import select
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pymap3d
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from schemas.keys import InvalidKeyError, Keys, check_chunk
from schemas.models import PoseEstimate, ServiceState
from services.runtime import RuntimeSettings, ServiceRuntime, load_config
from services.runtime.args import runtime_overrides, service_parser
from services.runtime.logs import RateLimitedLog

log = logging.getLogger("safefollow.localisation.mavlink")

SERVICE_NAME = "localisation-mavlink"
SOURCE_NAME = "mavlink"
CONFIG_SECTION = "localisation_mavlink"

INT32_MAX = 2**31 - 1
UINT16_MAX = 2**16 - 1
UNIX_TIME_THRESHOLD_S = 1.0e9  # a "since boot" clock this large would be 31 years of uptime
TIME_BACKSTEP_RESET_S = 0.5  # sender time going back more than this: reboot, re-estimate
MAX_RECV_PER_WAKE = 256  # datagrams drained per select() wake-up before checking stopping

MAV_FRAME_LOCAL_NED = mavlink2.MAV_FRAME_LOCAL_NED
MAV_FRAME_LOCAL_FRD = mavlink2.MAV_FRAME_LOCAL_FRD
MAV_FRAME_BODY_FRD = mavlink2.MAV_FRAME_BODY_FRD
ADSB_FLAGS_VALID_COORDS = mavlink2.ADSB_FLAGS_VALID_COORDS
ADSB_FLAGS_VALID_ALTITUDE = mavlink2.ADSB_FLAGS_VALID_ALTITUDE
ADSB_FLAGS_VALID_HEADING = mavlink2.ADSB_FLAGS_VALID_HEADING
ADSB_FLAGS_VALID_VELOCITY = mavlink2.ADSB_FLAGS_VALID_VELOCITY
ADSB_FLAGS_VERTICAL_VELOCITY_VALID = mavlink2.ADSB_FLAGS_VERTICAL_VELOCITY_VALID

HANDLED_TYPES = frozenset({"GLOBAL_POSITION_INT", "ODOMETRY", "ADSB_VEHICLE"})


class RejectReason(enum.StrEnum):
    UNMAPPED_SYSID = "unmapped_sysid"
    UNMAPPED_ICAO = "unmapped_icao"
    NOT_FINITE = "not_finite"  # NaN/inf in a field the position needs
    UNKNOWN_SENTINEL = "unknown_sentinel"  # INT32_MAX "unknown" values
    OUT_OF_RANGE = "out_of_range"  # |lat| > 90, |lon| > 180
    NO_FIX = "no_fix"  # lat = lon = 0 (what autopilots send without a fix)
    MISSING_FIELDS = "missing_fields"  # ADSB flags: coordinates or altitude not valid
    UNSUPPORTED_FRAME = "unsupported_frame"  # ODOMETRY frame_id other than LOCAL_NED/FRD
    ESTIMATOR_FAILED = "estimator_failed"  # ODOMETRY quality == -1
    TOO_FAR = "too_far"  # farther from the origin than max_distance_from_origin_m
    OUT_OF_ORDER = "out_of_order"  # stamp not after the last accepted one of that stream
    JUMP = "jump"  # faster than max_speed_mps since the last accepted fix
    INVALID = "invalid"  # the PoseEstimate would not validate (last safety net)


# ---- configuration ------------------------------------------------------------------------


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class LocalFrame(_Frozen):
    """Where a sender's ODOMETRY local frame sits in our NED frame."""

    offset_ned_m: tuple[float, float, float] = Field(
        default=(0.0, 0.0, 0.0), description="the local frame's origin in our NED frame (m)"
    )
    yaw_deg: float = Field(
        default=0.0,
        ge=-360.0,
        le=360.0,
        description="heading of the LOCAL_FRD x axis from north (deg); LOCAL_NED ignores it",
    )

    @field_validator("offset_ned_m")
    @classmethod
    def _finite(cls, value: tuple[float, float, float]) -> tuple[float, float, float]:
        if not all(math.isfinite(v) for v in value):
            raise ValueError(f"offset_ned_m {value!r} must be finite")
        return value


class ConverterSettings(_Frozen):
    """Covariances, gates and timing of :class:`MavlinkPoseConverter` (every value tunable)."""

    source: str = Field(default=SOURCE_NAME, description="source name in the key and message")
    gps_sigma_h_m: float = Field(
        default=1.5, gt=0.0, description="GLOBAL_POSITION_INT 1σ north/east"
    )
    gps_sigma_v_m: float = Field(default=3.0, gt=0.0, description="GLOBAL_POSITION_INT 1σ down")
    odometry_sigma_h_m: float = Field(
        default=0.1, gt=0.0, description="ODOMETRY 1σ north/east when it carries no covariance"
    )
    odometry_sigma_v_m: float = Field(
        default=0.1, gt=0.0, description="ODOMETRY 1σ down when it carries no covariance"
    )
    adsb_sigma_h_m: float = Field(default=5.0, gt=0.0, description="ADSB_VEHICLE 1σ north/east")
    adsb_sigma_v_m: float = Field(default=8.0, gt=0.0, description="ADSB_VEHICLE 1σ down")
    min_variance_m2: float = Field(
        default=1e-6, ge=0.0, description="floor on a sender's variances (an exact 0 misleads a KF)"
    )
    adsb_latency_s: float = Field(
        default=0.1, ge=0.0, le=10.0, description="ADSB_VEHICLE: assumed age at reception (s)"
    )
    untimed_latency_s: float = Field(
        default=0.1, ge=0.0, le=10.0, description="assumed age of a message whose time is 0 (s)"
    )
    max_speed_mps: float = Field(
        default=60.0, gt=0.0, description="fastest plausible motion between consecutive fixes"
    )
    jump_margin_m: float = Field(
        default=5.0, ge=0.0, description="noise allowance added to max_speed_mps * dt (m)"
    )
    jump_confirm_count: int = Field(
        default=3, ge=1, description="consistent rejected fixes in a row that re-anchor the gate"
    )
    max_distance_from_origin_m: float = Field(default=100_000.0, gt=0.0)
    clock_drift_ppm: float = Field(
        default=100.0, ge=0.0, le=10_000.0, description="sender clock drift the offset follows"
    )
    clock_reset_s: float = Field(
        default=2.0, gt=0.0, description="offset jump beyond this re-estimates the sender clock"
    )
    trust_unix_time: bool = Field(
        default=True, description="use ODOMETRY time_usec that is Unix time as the stamp"
    )
    unix_time_max_age_s: float = Field(default=2.0, gt=0.0)
    unix_time_future_tolerance_s: float = Field(default=0.05, ge=0.0)

    @field_validator("source")
    @classmethod
    def _source(cls, value: str) -> str:
        return check_chunk(value, "source")


def _vehicle_name(value: str) -> str:
    Keys().pose(value, SOURCE_NAME)  # raises InvalidKeyError with the value quoted
    if value == "*":
        raise InvalidKeyError("vehicle name '*' is a wildcard")
    return value


def parse_icao(value: str | int) -> int:
    """ICAO 24-bit address from hex text (``ABCDEF``, ``0xabcdef``) or an int."""
    if isinstance(value, int):
        icao = value
    else:
        text = value.strip().lower().removeprefix("0x")
        try:
            icao = int(text, 16)
        except ValueError:
            raise ValueError(f"ICAO address {value!r} is not hexadecimal") from None
    if not 0 <= icao <= 0xFFFFFF:
        raise ValueError(f"ICAO address {value!r} is not 24-bit")
    return icao


# ---- geometry helpers -----------------------------------------------------------------------


def _rot_ned_from_ecef(lat_deg: float, lon_deg: float) -> np.ndarray:
    """Rotation taking ECEF vectors to the NED axes at (lat, lon)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array(
        [
            [-sl * co, -sl * so, cl],
            [-so, co, 0.0],
            [-cl * co, -cl * so, -sl],
        ]
    )


def _rot_yaw(yaw_deg: float) -> np.ndarray:
    """FRD (x forward at heading yaw) -> NED."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_from_quaternion(q: Sequence[float]) -> np.ndarray:
    """Body -> reference rotation of a unit quaternion (w, x, y, z), MAVLink's order."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < 1e-6:
        raise ValueError("quaternion is not finite or zero")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _diag_cov(sigma_h_m: float, sigma_v_m: float) -> tuple[float, ...]:
    h, v = sigma_h_m**2, sigma_v_m**2
    return (h, 0.0, 0.0, 0.0, h, 0.0, 0.0, 0.0, v)


def _cov_tuple(c: np.ndarray) -> tuple[float, ...]:
    c = 0.5 * (c + c.T)  # exact symmetry after rotation
    return tuple(float(v) for v in c.reshape(9))


# Indices of the position block in MAVLink's 21-float upper triangle of a 6x6 (row-major).
_UT_INDEX = {(0, 0): 0, (0, 1): 1, (0, 2): 2, (1, 1): 6, (1, 2): 7, (2, 2): 11}


def position_cov_from_upper_triangle(values: Sequence[float]) -> np.ndarray | None:
    """3x3 position block of a MAVLink 6x6 upper-triangular covariance, or None if unknown
    (NaN first element), malformed (NaN/inf, wrong length) or not positive semi-definite."""
    if len(values) < 12 or not math.isfinite(values[0]):
        return None
    c = np.zeros((3, 3))
    for (i, j), k in _UT_INDEX.items():
        v = float(values[k])
        if not math.isfinite(v):
            return None
        c[i, j] = c[j, i] = v
    scale = max(1.0, float(np.max(np.abs(c))))
    if float(np.min(np.linalg.eigvalsh(c))) < -1e-9 * scale:
        return None
    return c


# ---- time --------------------------------------------------------------------------------


class SenderClock:
    """Maps one sender's clock (unknown epoch) to Unix time.

    ``offset = min(received - sent)`` over the messages seen: the latency floor, so a stamp is
    never later than its reception. The floor may creep up by ``drift_ppm`` of elapsed time (a
    sender clock running slow makes ``received - sent`` grow, which a plain minimum would never
    follow). The estimate restarts when the sender's time steps back by more than
    ``TIME_BACKSTEP_RESET_S`` (reboot, wrap) or ``received - sent`` exceeds the floor by more
    than ``reset_s`` (a clock step, or a link delay so long the stamp would mislead anyway).
    """

    def __init__(self, drift_ppm: float = 100.0, reset_s: float = 2.0) -> None:
        self.drift_per_s = drift_ppm * 1e-6
        self.reset_s = reset_s
        self.offset_s: float | None = None
        self.resets = 0
        self._last_sent_s = -math.inf
        self._last_received_s = 0.0

    def to_unix(self, sent_s: float, received_unix_s: float) -> float:
        candidate = received_unix_s - sent_s
        if self.offset_s is None:
            self.offset_s = candidate
        else:
            elapsed_s = max(0.0, received_unix_s - self._last_received_s)
            floor_s = self.offset_s + elapsed_s * self.drift_per_s
            if sent_s < self._last_sent_s - TIME_BACKSTEP_RESET_S or (
                candidate > floor_s + self.reset_s
            ):
                self.resets += 1
                self.offset_s = candidate
                self._last_sent_s = -math.inf
            else:
                self.offset_s = min(floor_s, candidate)
        self._last_sent_s = max(self._last_sent_s, sent_s)
        self._last_received_s = received_unix_s
        return sent_s + self.offset_s


# ---- jump gate -------------------------------------------------------------------------------


SenderTime = tuple[tuple[Any, ...], float]
"""(clock epoch: sender, domain and reset count; the sender's time of the fix in s)."""


@dataclass
class _Gate:
    position: np.ndarray | None = None
    stamp_s: float = 0.0
    candidate: np.ndarray | None = None
    candidate_stamp_s: float = 0.0
    candidate_count: int = 0
    reset_counter: int | None = None
    sender_time: SenderTime | None = None


def _plausible(a: np.ndarray, b: np.ndarray, dt_s: float, s: ConverterSettings) -> bool:
    return float(np.linalg.norm(a - b)) <= s.max_speed_mps * dt_s + s.jump_margin_m


# ---- the converter ---------------------------------------------------------------------------


@dataclass
class _Fix:
    vehicle: str
    position_ned_m: np.ndarray
    covariance: tuple[float, ...]
    velocity_ned_mps: np.ndarray | None
    stamp_s: float
    reset_counter: int | None = None  # ODOMETRY: the sender's estimator reset counter
    sender_time: SenderTime | None = None  # to order fixes on the sender's own clock


class RejectedError(Exception):
    def __init__(self, reason: RejectReason, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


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
        self.vehicles = {int(k): _vehicle_name(v) for k, v in vehicles.items()}
        self.icao_vehicles = {int(k): _vehicle_name(v) for k, v in (icao_vehicles or {}).items()}
        self.local_frames = dict(local_frames or {})
        self.settings = settings or ConverterSettings()
        self.counters: collections.Counter[str] = collections.Counter()
        self.clocks: dict[tuple[int, int, str], SenderClock] = {}
        self._gates: dict[tuple[str, str], _Gate] = {}
        self._rot_origin = _rot_ned_from_ecef(origin_lat_deg, origin_lon_deg)
        self._reject_log = RateLimitedLog(log, period_s=1.0)
        s = self.settings
        self._cov_gps = _diag_cov(s.gps_sigma_h_m, s.gps_sigma_v_m)
        self._cov_adsb = _diag_cov(s.adsb_sigma_h_m, s.adsb_sigma_v_m)
        self._cov_odom = np.diag(
            [s.odometry_sigma_h_m**2, s.odometry_sigma_h_m**2, s.odometry_sigma_v_m**2]
        )

    @classmethod
    def from_config(cls, cfg: MavlinkSourceConfig) -> MavlinkPoseConverter:
        lat, lon, alt = cfg.origin
        return cls(
            lat,
            lon,
            alt,
            cfg.vehicles,
            icao_vehicles={parse_icao(k): v for k, v in cfg.icao_vehicles.items()},
            local_frames=cfg.local_frames,
            settings=cfg.converter,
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
            self._gate(fix, mtype)
            estimate = PoseEstimate(
                stamp=fix.stamp_s,
                vehicle=fix.vehicle,
                source=self.settings.source,
                position_ned_m=tuple(float(v) for v in fix.position_ned_m),
                covariance_ned_m2=fix.covariance,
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
        self._commit(fix, mtype)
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
        local = _rot_ned_from_ecef(lat_deg, lon_deg)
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

    def _global_position_int(self, msg: Any, received_unix_s: float) -> _Fix:
        vehicle = self._sysid_vehicle(msg)
        lat, lon, alt = self._geodetic(int(msg.lat), int(msg.lon), int(msg.alt))
        position = self.geodetic_to_ned(lat, lon, alt)
        self._check_distance(position)
        v_local = np.array([msg.vx, msg.vy, msg.vz], dtype=float) * 0.01
        velocity = self.ned_velocity_to_origin(lat, lon, v_local)
        stamp, sender_time = self._boot_stamp(msg, int(msg.time_boot_ms) * 1e-3, received_unix_s)
        return _Fix(vehicle, position, self._cov_gps, velocity, stamp, sender_time=sender_time)

    def _odometry(self, msg: Any, received_unix_s: float) -> _Fix:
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
        r_frame = _rot_yaw(lf.yaw_deg) if frame_id == MAV_FRAME_LOCAL_FRD else np.eye(3)
        position = np.asarray(lf.offset_ned_m, dtype=float) + r_frame @ xyz
        self._check_distance(position)

        velocity: np.ndarray | None = None
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        child = int(msg.child_frame_id)
        if np.all(np.isfinite(v)):
            if child == MAV_FRAME_BODY_FRD:
                try:
                    velocity = r_frame @ (_rot_from_quaternion(msg.q) @ v)
                except ValueError:
                    self.counters["velocity_unknown_attitude"] += 1
            elif child == MAV_FRAME_LOCAL_NED:
                velocity = v
            elif child == MAV_FRAME_LOCAL_FRD:
                velocity = _rot_yaw(lf.yaw_deg) @ v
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
        return _Fix(
            vehicle,
            position,
            _cov_tuple(c),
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

    def _adsb_vehicle(self, msg: Any, received_unix_s: float) -> _Fix:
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
        return _Fix(vehicle, position, self._cov_adsb, velocity, stamp)

    # ---- gate ----------------------------------------------------------------------------

    def _gate(self, fix: _Fix, mtype: str) -> None:
        if fix.stamp_s < 0.0 or not math.isfinite(fix.stamp_s):
            raise RejectedError(RejectReason.INVALID, f"stamp {fix.stamp_s!r}")
        gate = self._gates.setdefault((fix.vehicle, mtype), _Gate())
        if (
            fix.reset_counter is not None
            and gate.reset_counter is not None
            and fix.reset_counter != gate.reset_counter
        ):
            self.counters["odometry_resets"] += 1
            gate.position = None  # the sender's local frame jumped on purpose
            gate.candidate = None
        if gate.position is None:
            return
        if (
            fix.sender_time is not None
            and gate.sender_time is not None
            and fix.sender_time[0] == gate.sender_time[0]
        ):
            dt_s = fix.sender_time[1] - gate.sender_time[1]  # the sender's clock orders them
        else:
            dt_s = fix.stamp_s - gate.stamp_s
        if dt_s <= 0.0:
            raise RejectedError(RejectReason.OUT_OF_ORDER, f"stamp {dt_s * 1e3:+.1f} ms after last")
        s = self.settings
        if _plausible(fix.position_ned_m, gate.position, dt_s, s):
            return
        if (
            gate.candidate is not None
            and fix.stamp_s > gate.candidate_stamp_s
            and _plausible(
                fix.position_ned_m, gate.candidate, fix.stamp_s - gate.candidate_stamp_s, s
            )
        ):
            gate.candidate_count += 1
        else:
            gate.candidate_count = 1
        gate.candidate = fix.position_ned_m
        gate.candidate_stamp_s = fix.stamp_s
        if gate.candidate_count >= s.jump_confirm_count:
            self.counters["jump_reanchored"] += 1
            log.warning(
                "%s: %d consistent fixes after a jump: re-anchored",
                fix.vehicle,
                gate.candidate_count,
            )
            return
        dist = float(np.linalg.norm(fix.position_ned_m - gate.position))
        raise RejectedError(RejectReason.JUMP, f"{dist:.1f} m in {dt_s:.3f} s")

    def _commit(self, fix: _Fix, mtype: str) -> None:
        gate = self._gates[(fix.vehicle, mtype)]
        gate.position = fix.position_ned_m
        gate.stamp_s = fix.stamp_s
        gate.sender_time = fix.sender_time
        gate.candidate = None
        gate.candidate_count = 0
        if fix.reset_counter is not None:
            gate.reset_counter = fix.reset_counter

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


def adsb_velocity_ned(
    heading_cdeg: int, hor_velocity_cmps: int, ver_velocity_cmps: int
) -> np.ndarray:
    """ADSB course over ground (cdeg from north), ground speed (cm/s), climb rate (cm/s, up
    positive) -> NED velocity (m/s)."""
    hdg = math.radians(heading_cdeg * 0.01)
    speed = hor_velocity_cmps * 0.01
    return np.array([speed * math.cos(hdg), speed * math.sin(hdg), -ver_velocity_cmps * 0.01])


# ---- datagram parsing -------------------------------------------------------------------------


class DatagramParser:
    """Parses one UDP datagram at a time with pymavlink's robust parser; bytes left over at the
    end of a datagram (a truncated or garbage packet) are dropped, never joined to the next.

    ``bad_data``: BAD_DATA pieces (bad prefix, CRC, unknown id); ``truncated``: datagrams that
    ended inside a packet.
    """

    def __init__(self) -> None:
        self._mav = self._new()
        self.bad_data = 0
        self.truncated = 0
        self.errors = 0

    @staticmethod
    def _new() -> mavlink2.MAVLink:
        mav = mavlink2.MAVLink(None)
        mav.robust_parsing = True
        return mav

    def parse(self, datagram: bytes) -> list[Any]:
        try:
            msgs = self._mav.parse_buffer(datagram) or []
        except Exception as exc:  # robust parsing should not raise; never let it through
            self.errors += 1
            log.debug("parser raised %r", exc)
            msgs = []
        if self._mav.buf_len() > 0:
            self.truncated += 1
            self._mav = self._new()  # public API only: a fresh parser drops the partial packet
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad_data += 1
            else:
                good.append(m)
        return good


# ---- service ------------------------------------------------------------------------------


class MavlinkSourceConfig(BaseModel):
    """``[localisation_mavlink]`` config section (CLI flags override)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    listen_mavlink: str = Field(
        default="udpin:0.0.0.0:14550", description="pymavlink connection string"
    )
    origin: tuple[float, float, float] | None = Field(
        default=None, description="lat deg, lon deg, alt m AMSL of our NED frame's origin"
    )
    vehicles: dict[int, str] = Field(default_factory=dict, description="MAVLink sysid -> vehicle")
    icao_vehicles: dict[str, str] = Field(
        default_factory=dict, description="ICAO address (hex) -> vehicle"
    )
    local_frames: dict[str, LocalFrame] = Field(default_factory=dict)
    scope: str = Field(default="system", description="first key chunk of the status key")
    no_data_degraded_s: float = Field(
        default=2.0, gt=0.0, description="status DEGRADED when nothing was published this long"
    )
    converter: ConverterSettings = ConverterSettings()
    runtime: RuntimeSettings = RuntimeSettings()

    @field_validator("vehicles")
    @classmethod
    def _vehicles(cls, value: dict[int, str]) -> dict[int, str]:
        for sysid, name in value.items():
            if not 1 <= sysid <= 255:
                raise ValueError(f"sysid {sysid} is not 1..255")
            _vehicle_name(name)
        return value

    @field_validator("icao_vehicles")
    @classmethod
    def _icao(cls, value: dict[str, str]) -> dict[str, str]:
        for icao, name in value.items():
            parse_icao(icao)
            _vehicle_name(name)
        return value

    @field_validator("scope")
    @classmethod
    def _scope(cls, value: str) -> str:
        return check_chunk(value, "scope")

    @field_validator("origin")
    @classmethod
    def _origin(cls, value: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if value is not None:
            lat, lon, alt = value
            if not (-90 < lat < 90 and -180 <= lon <= 180 and math.isfinite(alt)):
                raise ValueError(f"origin {value!r} is not lat,lon,alt")
        return value


def _parse_origin(text: str) -> list[float]:
    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--origin {text!r}: expected LAT,LON,ALT") from None
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"--origin {text!r}: expected LAT,LON,ALT")
    return values


def _parse_pair(text: str, flag: str) -> tuple[str, str]:
    key, sep, name = text.partition("=")
    if not sep or not key or not name:
        raise argparse.ArgumentTypeError(f"{flag} {text!r}: expected KEY=VEHICLE")
    return key.strip(), name.strip()


def _parse_local_frame(text: str) -> tuple[str, dict[str, Any]]:
    name, values = _parse_pair(text, "--local-frame")
    try:
        nums = [float(v) for v in values.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--local-frame {text!r}: expected V=N,E,D[,YAW]"
        ) from None
    if len(nums) not in (3, 4):
        raise argparse.ArgumentTypeError(f"--local-frame {text!r}: expected V=N,E,D[,YAW]")
    frame: dict[str, Any] = {"offset_ned_m": nums[:3]}
    if len(nums) == 4:
        frame["yaw_deg"] = nums[3]
    return name, frame


def build_parser() -> argparse.ArgumentParser:
    parser = service_parser(
        "safefollow service localisation --source mavlink",
        "positions from MAVLink (GLOBAL_POSITION_INT, ODOMETRY, ADSB_VEHICLE)",
    )
    parser.add_argument(
        "--source", choices=["mavlink"], help="(routing by the localisation service)"
    )
    parser.add_argument(
        "--listen-mavlink", metavar="URL", help="pymavlink URL, e.g. udpin:0.0.0.0:14550"
    )
    parser.add_argument(
        "--origin",
        type=_parse_origin,
        metavar="LAT,LON,ALT",
        help="geodetic origin of the NED frame (deg, deg, m AMSL)",
    )
    parser.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="SYSID=VEHICLE",
        type=lambda t: _parse_pair(t, "--map"),
        help="MAVLink sysid to vehicle",
    )
    parser.add_argument(
        "--map-icao",
        action="append",
        default=[],
        metavar="HEX=VEHICLE",
        type=lambda t: _parse_pair(t, "--map-icao"),
        help="ICAO address to vehicle",
    )
    parser.add_argument(
        "--local-frame",
        action="append",
        default=[],
        metavar="V=N,E,D[,YAW]",
        type=_parse_local_frame,
        help="vehicle V's ODOMETRY frame origin in our NED (m) and FRD heading (deg)",
    )
    parser.add_argument("--source-name", help="source chunk of the pose key (default mavlink)")
    parser.add_argument("--max-speed", type=float, help="jump gate: max plausible speed (m/s)")
    parser.add_argument("--adsb-latency", type=float, help="assumed ADSB_VEHICLE age (s)")
    parser.add_argument("--scope", help="status key scope (default system)")
    return parser


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    overrides = runtime_overrides(args)
    if args.listen_mavlink:
        overrides["listen_mavlink"] = args.listen_mavlink
    if args.origin is not None:
        overrides["origin"] = args.origin
    if args.map:
        sysids: dict[int, str] = {}
        for key, name in args.map:
            try:
                sysids[int(key)] = name
            except ValueError:
                raise argparse.ArgumentTypeError(f"--map {key}={name}: sysid not an int") from None
        overrides["vehicles"] = sysids
    if args.map_icao:
        overrides["icao_vehicles"] = dict(args.map_icao)
    if args.local_frame:
        overrides["local_frames"] = dict(args.local_frame)
    if args.scope:
        overrides["scope"] = args.scope
    conv = {
        k: v
        for k, v in (
            ("source", args.source_name),
            ("max_speed_mps", args.max_speed),
            ("adsb_latency_s", args.adsb_latency),
        )
        if v is not None
    }
    if conv:
        overrides["converter"] = conv
    return overrides


def _is_datagram_url(url: str) -> bool:
    return url.split(":", 1)[0] in {"udp", "udpin", "udpout", "udpbcast"}


class _Reader:
    """Pulls (messages, received_unix_s) batches from a pymavlink connection."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.conn = mavutil.mavlink_connection(url, robust_parsing=True, dialect="common")
        self.datagrams = _is_datagram_url(url) and hasattr(self.conn, "port")
        self.parser = DatagramParser()
        self.stream_bad_data = 0

    def read(self, timeout_s: float) -> list[tuple[list[Any], float]]:
        if self.datagrams:
            return self._read_datagrams(timeout_s)
        msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if msg is None:
            return []
        if msg.get_type() == "BAD_DATA":
            self.stream_bad_data += 1
            return []
        return [([msg], float(getattr(msg, "_timestamp", 0.0)) or time.time())]

    def _read_datagrams(self, timeout_s: float) -> list[tuple[list[Any], float]]:
        sock = self.conn.port
        ready, _, _ = select.select([sock], [], [], timeout_s)
        if not ready:
            return []
        out: list[tuple[list[Any], float]] = []
        for _ in range(MAX_RECV_PER_WAKE):
            try:
                data, _addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. ICMP port unreachable reported on udpout
                log.debug("recvfrom: %r", exc)
                break
            received = time.time()
            msgs = self.parser.parse(data)
            if msgs:
                out.append((msgs, received))
        return out

    def counters(self) -> dict[str, int]:
        return {
            "rx.bad_data": self.parser.bad_data + self.stream_bad_data,
            "rx.truncated": self.parser.truncated,
            "rx.parser_error": self.parser.errors,
        }

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception as exc:
            log.debug("close: %r", exc)


def run_mavlink_source(cfg: MavlinkSourceConfig) -> int:
    """Read MAVLink until SIGTERM/SIGINT and publish PoseEstimates; returns the exit code."""
    if cfg.origin is None:
        raise ValueError("origin is required (--origin LAT,LON,ALT or origin = [...])")
    converter = MavlinkPoseConverter.from_config(cfg)
    names = sorted({*converter.vehicles.values(), *converter.icao_vehicles.values()})
    if not names:
        log.warning(
            "no vehicle mapped (--map SYSID=NAME / --map-icao HEX=NAME): nothing to publish"
        )
    with ServiceRuntime(SERVICE_NAME, cfg.runtime, scope=cfg.scope) as rt:
        source = cfg.converter.source
        pubs = {v: rt.publisher(rt.topics.pose(v, source)) for v in names}
        try:
            reader = _Reader(cfg.listen_mavlink)
        except (OSError, ValueError) as exc:  # port taken, bad URL, no such device
            log.error("cannot open MAVLink %r: %s", cfg.listen_mavlink, exc)
            rt.set_state(ServiceState.FAILED, f"cannot open {cfg.listen_mavlink}: {exc}")
            return 1
        ok_detail = f"reading {cfg.listen_mavlink}; vehicles {','.join(names) or '-'}"
        stale_detail = f"no position published for > {cfg.no_data_degraded_s:g} s; " + ok_detail
        try:
            rt.set_state(ServiceState.OK, ok_detail)
            last_gauges = 0.0
            last_published = time.monotonic()
            while not rt.stopping:
                try:
                    batches = reader.read(0.1)
                except Exception as exc:  # a bad read must never kill the source
                    rt.count("rx.read_error")
                    log.warning("read failed: %r", exc)
                    rt.wait(0.1)
                    continue
                for msgs, received in batches:
                    for msg in msgs:
                        rt.count("rx.messages")
                        try:
                            est = converter.convert(msg, received)
                        except Exception as exc:  # a converter bug: count, never crash
                            rt.count("convert_error")
                            log.exception("convert failed on %s: %r", msg.get_type(), exc)
                            continue
                        if est is None:
                            continue
                        pub = pubs[est.vehicle]
                        pub.put(
                            est.model_copy(update={"seq": pub.next_seq(), "sent_at": time.time()})
                        )
                        rt.count(f"published.{est.vehicle}")
                        last_published = time.monotonic()
                now = time.monotonic()
                if now - last_published > cfg.no_data_degraded_s:
                    rt.set_state(ServiceState.DEGRADED, stale_detail)
                elif rt.state is not ServiceState.OK:
                    rt.set_state(ServiceState.OK, ok_detail)
                if now - last_gauges > 0.2:
                    last_gauges = now
                    rt.set_gauges({**dict(converter.counters), **reader.counters()})
        finally:
            reader.close()
            rt.set_gauges({**dict(converter.counters), **reader.counters()})
    return 0


def main_mavlink(argv: Sequence[str]) -> int:
    """``safefollow service localisation --source mavlink ...``."""
    parser = build_parser()
    args = parser.parse_args(list(argv))
    try:
        overrides = _overrides(args)
    except argparse.ArgumentTypeError as exc:
        parser.error(str(exc))
    cfg = load_config(MavlinkSourceConfig, args.config, section=CONFIG_SECTION, overrides=overrides)
    if cfg.origin is None:
        parser.error("--origin LAT,LON,ALT is required (or origin in the config file)")
    try:
        MavlinkPoseConverter.from_config(cfg)  # validate maps before opening anything
    except (ValueError, InvalidKeyError) as exc:
        parser.error(str(exc))
    return run_mavlink_source(cfg)


if __name__ == "__main__":
    from services.runtime.config import ConfigError

    try:
        sys.exit(main_mavlink(sys.argv[1:]))
    except ConfigError as exc:
        sys.stderr.write(f"localisation-mavlink: {exc}\n")
        sys.exit(2)
