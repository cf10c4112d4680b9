"""Is the target inside the bounds the safety filter was configured with? (pure; truth only)

The robust guarantee (docs/robust-cbf.md) holds for a target whose speed, acceleration and
jerk stay within the filter's configured bounds. A run or a sweep that reports a minimum
distance must therefore also say whether its target kept those bounds, measured on the *true*
target motion, against the *filter's* bounds (not the trajectory's own claim).

Peaks: speed and acceleration are the largest norms of the recorded samples (acceleration by a
finite difference of velocity when it was not recorded); jerk is the largest norm of the change
of acceleration over ``jerk_window_s``, on a uniform grid, so a jittered time base (stamps of a
distributed run) does not turn into spurious jerk.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

# A sample breaks a bound only beyond this relative slack (floating point and grid rounding).
REL_SLACK = 1e-6
JERK_WINDOW_S = 0.05


@dataclass(frozen=True)
class TargetBounds:
    """Upper bounds on |v| (m/s), |a| (m/s²) and |da/dt| (m/s³) of the target."""

    speed_mps: float
    accel_mps2: float
    jerk_mps3: float

    def as_dict(self) -> dict[str, float]:
        return {"speed_mps": self.speed_mps, "accel_mps2": self.accel_mps2,
                "jerk_mps3": self.jerk_mps3}


def _uniform(t_s: np.ndarray, x: np.ndarray, step_s: float) -> np.ndarray:
    grid = np.arange(t_s[0], t_s[-1] + 1e-12, step_s)
    return np.stack([np.interp(grid, t_s, x[:, k]) for k in range(x.shape[1])], axis=1)


def measured_peaks(
    t_s: np.ndarray,
    velocity_ned_mps: np.ndarray,
    acceleration_ned_mps2: np.ndarray | None = None,
    *,
    jerk_window_s: float = JERK_WINDOW_S,
) -> dict[str, float]:
    """Peak speed, acceleration and jerk of a sampled motion (NED; sorted or not)."""
    t = np.asarray(t_s, dtype=float).reshape(-1)
    v = np.asarray(velocity_ned_mps, dtype=float).reshape(len(t), 3)
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    keep = np.concatenate(([True], np.diff(t) > 0))  # one sample per instant
    t, v = t[keep], v[keep]
    if acceleration_ned_mps2 is None:
        a = np.gradient(v, t, axis=0) if len(t) > 1 else np.zeros_like(v)
    else:
        a = np.asarray(acceleration_ned_mps2, dtype=float).reshape(-1, 3)[order][keep]
    speed = float(np.linalg.norm(v, axis=1).max(initial=0.0))
    accel = float(np.linalg.norm(a, axis=1).max(initial=0.0))
    jerk = 0.0
    if len(t) > 1 and t[-1] - t[0] >= jerk_window_s:
        a_u = _uniform(t, a, jerk_window_s)
        if len(a_u) > 1:
            jerk = float((np.linalg.norm(np.diff(a_u, axis=0), axis=1) / jerk_window_s).max())
    return {"speed_mps": speed, "accel_mps2": accel, "jerk_mps3": jerk}


def check_target_bounds(
    t_s: np.ndarray,
    velocity_ned_mps: np.ndarray,
    acceleration_ned_mps2: np.ndarray | None,
    bounds: TargetBounds,
    *,
    jerk_window_s: float = JERK_WINDOW_S,
) -> dict[str, Any]:
    """The target's measured peaks against ``bounds``: the metrics a run and a sweep record.

    ``target_out_of_bounds`` is True when any peak exceeds its bound; ``target_bounds_broken``
    names them; ``target_observed`` holds the measured peaks; ``target_bounds`` the bounds.
    """
    if len(np.asarray(t_s)) == 0:
        peaks = {"speed_mps": math.nan, "accel_mps2": math.nan, "jerk_mps3": math.nan}
        broken: list[str] = []
    else:
        peaks = measured_peaks(
            t_s, velocity_ned_mps, acceleration_ned_mps2, jerk_window_s=jerk_window_s
        )
        limits = bounds.as_dict()
        broken = [
            name.split("_")[0]
            for name in ("speed_mps", "accel_mps2", "jerk_mps3")
            if peaks[name] > limits[name] * (1.0 + REL_SLACK) + 1e-9
        ]
    return {
        "target_out_of_bounds": bool(broken),
        "target_bounds_broken": broken,
        "target_bounds": bounds.as_dict(),
        "target_observed": peaks,
    }
