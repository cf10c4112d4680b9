"""Frames for the view: the stack is NED, Foxglove's 3-D panel is z-up, so the scene is drawn in
ENU, ``(n, e, d) → (e, n, −d)``; quaternions in Foxglove's (x, y, z, w) order."""

from __future__ import annotations

import math

import numpy as np

_NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def ned_to_enu(v: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    return _NED_TO_ENU @ np.asarray(v, dtype=float)


def quaternion_from_matrix(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a proper rotation matrix (Shepperd's method, stable near 180°)."""
    m = np.asarray(r, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s)
    n = math.sqrt(sum(c * c for c in q))
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def quaternion_x_to(direction: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) turning +x onto ``direction`` (Foxglove arrows point along +x)."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    w = 1.0 + d[0]
    if w < 1e-9:  # opposite to +x: half a turn about z
        return (0.0, 0.0, 1.0, 0.0)
    q = np.array([0.0, -d[2], d[1], w])
    q /= np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def yaw_quaternion_enu(yaw_ned_rad: float) -> tuple[float, float, float, float]:
    """Heading only (a view, not an attitude display): NED yaw ψ is ENU yaw π/2 − ψ."""
    theta = math.pi / 2 - yaw_ned_rad
    return (0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2))


def ellipsoid_enu(cov_ned_m2: np.ndarray, sigma_k: float) -> tuple[np.ndarray, tuple[float, ...]]:
    """Diameters along the principal axes (m) and the axes' orientation, in ENU."""
    c = _NED_TO_ENU @ np.asarray(cov_ned_m2, dtype=float) @ _NED_TO_ENU.T
    c = 0.5 * (c + c.T)
    eigenvalues, vectors = np.linalg.eigh(c)
    if np.linalg.det(vectors) < 0:  # a reflection is no rotation
        vectors[:, 2] *= -1.0
    # A visible minimum: a 1 mm ellipsoid is not there on screen.
    diameters = np.maximum(2.0 * sigma_k * np.sqrt(np.clip(eigenvalues, 0.0, None)), 0.02)
    return diameters, quaternion_from_matrix(vectors)
