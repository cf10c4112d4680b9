"""How close and how smooth a follower flew: figures from the truth and the commands sent.

Pure functions over arrays, so the distributed run (from its recording) and the lock-step sweep
score closeness the same way. Safety (``min_distance``, ``violation_time_s``) is scored in
``services.evaluation.metrics``; this module scores what a user of a following drone wants
besides it:

- ``standoff_error_m``: λ − stand-off over the scored window, time-weighted ``mean`` and ``rms``
  (the stand-off is the distance the nominal law asks for);
- ``margin_over_d_min_m``: time-weighted mean of λ − d_min (how much distance safety costs);
- ``vertical_speed_std_mps``: standard deviation of the follower's true vertical speed;
- ``altitude_excursion_m``: the follower's altitude range (max − min) over the window, and
  ``altitude_offset_max_m``, the largest |altitude − target altitude|;
- ``safe_cmd_jump_mps``: |u_k − u_{k−1}| between consecutive safe commands, p50/p99/max;
- ``filter_active_s``: time the filter changed the command (sum of the command periods of ticks
  whose status was not ``unchanged``).
"""

from __future__ import annotations

import math

import numpy as np

from services.evaluation.metrics import percentiles


def _time_weighted_mean(t_s: np.ndarray, x: np.ndarray) -> float:
    dt = np.diff(t_s)
    total = float(np.sum(dt))
    if t_s.size < 2 or total <= 0.0:
        return math.nan
    return float(np.sum(0.5 * (x[1:] + x[:-1]) * dt) / total)


def closeness_metrics(
    t_s: np.ndarray,
    distance_m: np.ndarray,
    standoff_m: float,
    d_min_m: float,
) -> dict[str, object]:
    """Stand-off error and margin over d_min from λ(t) on one time base."""
    t = np.asarray(t_s, float)
    lam = np.asarray(distance_m, float)
    err = lam - standoff_m
    mean_sq = _time_weighted_mean(t, err * err)
    return {
        "standoff_m": float(standoff_m),
        "standoff_error_m": {
            "mean": _time_weighted_mean(t, err),
            "rms": math.sqrt(mean_sq) if math.isfinite(mean_sq) else math.nan,
        },
        "margin_over_d_min_m": _time_weighted_mean(t, lam - d_min_m),
    }


def smoothness_metrics(
    t_follower_s: np.ndarray,
    velocity_follower_ned_mps: np.ndarray,
    position_follower_ned_m: np.ndarray,
    position_target_at_follower_ned_m: np.ndarray,
    t_cmd_s: np.ndarray,
    cmd_velocity_ned_mps: np.ndarray,
    cmd_active: np.ndarray,
) -> dict[str, object]:
    """Vertical motion of the follower and how much the safe command jumps tick to tick.

    ``cmd_active`` is True for commands the filter changed. The follower arrays share one time
    base; the target's position is given on it.
    """
    v = np.asarray(velocity_follower_ned_mps, float).reshape(-1, 3)
    p = np.asarray(position_follower_ned_m, float).reshape(-1, 3)
    pt = np.asarray(position_target_at_follower_ned_m, float).reshape(-1, 3)
    u = np.asarray(cmd_velocity_ned_mps, float).reshape(-1, 3)
    t_cmd = np.asarray(t_cmd_s, float)
    active = np.asarray(cmd_active, bool)
    altitude_m = -p[:, 2]
    jumps = np.linalg.norm(np.diff(u, axis=0), axis=1) if len(u) > 1 else np.array([])
    periods = np.diff(t_cmd) if t_cmd.size > 1 else np.array([])
    return {
        "vertical_speed_std_mps": float(np.std(v[:, 2])) if len(v) else math.nan,
        "altitude_excursion_m": float(np.ptp(altitude_m)) if len(p) else math.nan,
        "altitude_offset_max_m": float(np.max(np.abs(p[:, 2] - pt[:, 2]))) if len(p) else math.nan,
        "safe_cmd_jump_mps": percentiles(jumps),
        "filter_active_s": float(np.sum(periods[active[:-1]])) if periods.size else 0.0,
    }
