"""Frames and covariances for the MAVLink converter: pure numpy, no MAVLink, no state."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def rot_ned_from_ecef(lat_deg: float, lon_deg: float) -> np.ndarray:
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


def rot_yaw(yaw_deg: float) -> np.ndarray:
    """FRD (x forward at heading yaw) -> NED."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_from_quaternion(q: Sequence[float]) -> np.ndarray:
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


def diag_cov(sigma_h_m: float, sigma_v_m: float) -> tuple[float, ...]:
    h, v = sigma_h_m**2, sigma_v_m**2
    return (h, 0.0, 0.0, 0.0, h, 0.0, 0.0, 0.0, v)


def cov_tuple(c: np.ndarray) -> tuple[float, ...]:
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


def adsb_velocity_ned(
    heading_cdeg: int, hor_velocity_cmps: int, ver_velocity_cmps: int
) -> np.ndarray:
    """ADSB course over ground (cdeg from north), ground speed (cm/s), climb rate (cm/s, up
    positive) -> NED velocity (m/s)."""
    hdg = math.radians(heading_cdeg * 0.01)
    speed = hor_velocity_cmps * 0.01
    return np.array([speed * math.cos(hdg), speed * math.sin(hdg), -ver_velocity_cmps * 0.01])
