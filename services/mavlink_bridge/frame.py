"""Pure: where the autopilot's local NED frame is on the Earth, from what PX4 reports.

PX4's LOCAL_POSITION_NED is about the estimator's origin (GPS_GLOBAL_ORIGIN, sent on request).
HOME_POSITION (streamed) carries home both as geodetic and as a local position, so home minus
its local position is the same origin: either message fixes the frame; GPS_GLOBAL_ORIGIN wins.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymap3d

from schemas.models import OriginSource


@dataclass(frozen=True)
class Origin:
    latitude_deg: float
    longitude_deg: float
    altitude_amsl_m: float
    source: OriginSource
    home_ned_m: tuple[float, float, float] | None = None


def _valid(lat_deg: float, lon_deg: float, alt_m: float) -> bool:
    return (
        all(math.isfinite(v) for v in (lat_deg, lon_deg, alt_m))
        and -90.0 <= lat_deg <= 90.0
        and -180.0 <= lon_deg <= 180.0
        and -1000.0 <= alt_m <= 20000.0
        and (lat_deg, lon_deg) != (0.0, 0.0)  # PX4 sends zeros before it has an origin
    )


def origin_from_gps_global_origin(lat_e7: int, lon_e7: int, alt_mm: int) -> Origin | None:
    lat, lon, alt = lat_e7 / 1e7, lon_e7 / 1e7, alt_mm / 1000.0
    return Origin(lat, lon, alt, OriginSource.GPS_GLOBAL_ORIGIN) if _valid(lat, lon, alt) else None


def origin_from_home_position(
    lat_e7: int, lon_e7: int, alt_mm: int, x_m: float, y_m: float, z_m: float
) -> Origin | None:
    """The local frame's origin: home moved back by home's own local position."""
    lat, lon, alt = lat_e7 / 1e7, lon_e7 / 1e7, alt_mm / 1000.0
    if not _valid(lat, lon, alt) or not all(math.isfinite(v) for v in (x_m, y_m, z_m)):
        return None
    o_lat, o_lon, o_alt = pymap3d.ned2geodetic(-x_m, -y_m, -z_m, lat, lon, alt)
    if not _valid(float(o_lat), float(o_lon), float(o_alt)):
        return None
    return Origin(
        float(o_lat), float(o_lon), float(o_alt), OriginSource.HOME_POSITION, (x_m, y_m, z_m)
    )
