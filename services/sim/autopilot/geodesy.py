"""Local NED to WGS-84 for the emulated PX4's geodetic messages; angle wrapping."""

from __future__ import annotations

import math

import numpy as np
import pymap3d

_EARTH_RADIUS_M = 6_378_137.0


def ned_to_geodetic(
    lat0_deg: float, lon0_deg: float, alt0_m: float, position_ned_m: np.ndarray
) -> tuple[float, float, float]:
    """Local NED (m) about a home point to (lat deg, lon deg, alt AMSL m) on WGS-84.

    The single place the simulator converts; pymap3d, as the localisation adapters use for
    the inverse, so both sides of a MAVLink position agree exactly.
    """
    n, e, d = (float(v) for v in position_ned_m)
    lat, lon, alt = pymap3d.ned2geodetic(n, e, d, lat0_deg, lon0_deg, alt0_m)
    return float(lat), float(lon), float(alt)


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
