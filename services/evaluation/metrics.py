"""Run metrics (docs/architecture.md "Scenarios and metrics"), computed from recorded truth,
never from a service's own claim. Pure functions over arrays, so the distributed run (from its MCAP
recording) and the lock-step sweep compute them the same way (both import them from here).

Definitions:

- distances are between the two vehicles' *true* positions over the scoring window (while the
  target flies its trajectory);
- ``violation_time_s``: total time with λ < d_min; ``max_penetration_m``: max(d_min − λ, 0);
- ``response_time_s``: mean time from a position being true (the localisation sample's stamp)
  to the safe command computed from it being sent to the autopilot — the delay the paper's
  Table II reports;
- ``filter_active_fraction``: share of published commands the filter changed (any status but
  ``unchanged``);
- ``qp_solve_us``: p50/p99 of the solver time of ticks that ran the solver;
- ``e2e_latency_ms``: p50/p99 of the same delay as ``response_time_s`` (distributed runs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


def percentiles(values: Sequence[float] | np.ndarray, scale: float = 1.0) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
    return {
        "p50": float(np.percentile(v, 50) * scale),
        "p99": float(np.percentile(v, 99) * scale),
        "max": float(v.max() * scale),
        "n": int(v.size),
    }


def interpolate_positions(t_query: np.ndarray, t: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Linear interpolation of an (N,3) position series at ``t_query`` (clamped at the ends)."""
    return np.stack([np.interp(t_query, t, pos[:, k]) for k in range(3)], axis=1)


@dataclass(frozen=True)
class DistanceSeries:
    t_s: np.ndarray
    distance_m: np.ndarray


def distance_series(
    t_follower: np.ndarray, p_follower: np.ndarray, t_target: np.ndarray, p_target: np.ndarray
) -> DistanceSeries:
    """λ(t) on the follower's time base (target interpolated to it)."""
    order = np.argsort(t_target)
    target_at = interpolate_positions(t_follower, t_target[order], p_target[order])
    return DistanceSeries(t_follower, np.linalg.norm(target_at - p_follower, axis=1))


def distance_metrics(series: DistanceSeries, d_min_m: float) -> dict[str, float]:
    t, lam = series.t_s, series.distance_m
    if t.size < 2:
        return {
            "min_distance": math.nan,
            "mean_distance": math.nan,
            "violation_time_s": math.nan,
            "max_penetration_m": math.nan,
            "scored_duration_s": 0.0,
        }
    dt = np.diff(t)
    inside = lam[:-1] < d_min_m
    # Time-weighted mean, so an uneven sample rate does not bias it.
    mean = float(np.sum(0.5 * (lam[1:] + lam[:-1]) * dt) / max(np.sum(dt), 1e-9))
    return {
        "min_distance": float(lam.min()),
        "mean_distance": mean,
        "violation_time_s": float(np.sum(dt[inside])),
        "max_penetration_m": float(max(0.0, d_min_m - lam.min())),
        "scored_duration_s": float(t[-1] - t[0]),
    }


def barrier_row_violation(
    follower_position: np.ndarray,
    target_position: np.ndarray,
    target_velocity: np.ndarray,
    command: np.ndarray,
    alpha_per_s: float,
    d_min_m: float,
    mode: str,
) -> float:
    """How far a command breaks the CBF row ``n·u ≤ n·v_t + α h`` (aware) or ``n·u ≤ α h``
    (paper); ≤ 0 when it holds. Derived here independently of the filter's code."""
    r = np.asarray(target_position, float) - np.asarray(follower_position, float)
    lam = float(np.linalg.norm(r))
    if lam < 1e-6:
        return math.inf
    n = r / lam
    bound = alpha_per_s * (lam - d_min_m)
    if mode != "paper":
        bound += float(n @ np.asarray(target_velocity, float))
    return float(n @ np.asarray(command, float) - bound)


def summarise(values: dict[str, Any]) -> dict[str, Any]:
    """JSON-safe copy (NaN → None)."""

    def fix(v: Any) -> Any:
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [fix(x) for x in v]
        if isinstance(v, np.floating | np.integer):
            return fix(v.item())
        return v

    return fix(values)
