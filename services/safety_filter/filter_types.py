"""The filter core's data: its inputs, constraint rows, result and status (NED, SI).

Plus the input checks every part of the core shares (a finite 3-vector, a 6x6 covariance,
an age), so a malformed field is refused the same way wherever it is read.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from schemas.models import FilterStatus  # the one definition: the core reports it as is

RowKind = Literal["barrier", "limit"]
# Direction used as n when the vehicles coincide: "other vehicle directly below" -> climb.
_COINCIDENT_N_NED = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True, eq=False)
class Obstacle:
    """Another vehicle to keep clear of; gets its own barrier row ``cbf:<name>``."""

    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    name: str = "obstacle"
    d_min_m: float | None = None  # None: use FilterConfig.d_min_m
    covariance: np.ndarray | None = None  # robust: 6x6 of [position, velocity]; None = exact
    age_s: float = 0.0  # robust: age of the newest measurement behind the estimate (s)


@dataclass(frozen=True, eq=False)
class FilterInputs:
    """One filter step's inputs (NED; arrays of shape (3,))."""

    follower_position_ned_m: np.ndarray
    target_position_ned_m: np.ndarray
    target_velocity_ned_mps: np.ndarray
    u_des_ned_mps: np.ndarray
    obstacles: Sequence[Obstacle] = ()
    # robust mode (ignored by paper/aware): the follower's reported velocity (required), the
    # target estimate's 6x6 covariance of [position, velocity] (None: treated as exact) and
    # the age of the newest measurement behind it, at the tick (s).
    follower_velocity_ned_mps: np.ndarray | None = None
    target_covariance: np.ndarray | None = None
    target_age_s: float = 0.0
    # robust mode: when this command is computed (s, any clock the caller keeps monotonic);
    # the core plans the commands still in flight by their issue times. None: one period
    # (1/rate_hz) after the previous call, the fixed-rate clock.
    stamp_s: float | None = None


@dataclass(frozen=True, eq=False)
class ConstraintRow:
    """Linear constraint ``a·u ≤ b`` on the follower velocity command u (NED, m/s)."""

    name: str
    a: np.ndarray
    b: float
    kind: RowKind

    def slack(self, u_ned_mps: np.ndarray) -> float:
        """b − a·u (m/s): ≥ 0 when satisfied."""
        return float(self.b - self.a @ u_ned_mps)


@dataclass(frozen=True, eq=False)
class FilterResult:
    u_safe_ned_mps: np.ndarray
    h_m: float  # target barrier value λ − d_min (nan if unknown)
    status: FilterStatus
    active_constraints: tuple[str, ...]
    solve_time_us: float
    solver_iterations: int
    cbf_margin_mps: float  # min over barrier rows of b − a·u (≥ 0 safe; nan if no rows)
    barrier_satisfied: bool
    # robust: the backup certificate (m past d_min the best escape keeps; ≥ 0 certified)
    certificate_m: float = math.nan
    # robust: the unit direction of the backup escape that certified the command (None when
    # none did). The next tick tries it first; a replay must start from it to check alike.
    escape_ned: np.ndarray | None = None

    @property
    def cbf_margin(self) -> float:
        return self.cbf_margin_mps


def _vec3(x: object) -> np.ndarray | None:
    """Float copy of shape (3,), or None if malformed or non-finite."""
    try:
        v = np.array(x, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        return None
    return v


def _cov6(x: object) -> np.ndarray:
    """A finite, symmetric 6x6 covariance (zeros for None); ValueError otherwise."""
    if x is None:
        return np.zeros((6, 6))
    try:
        c = np.array(x, dtype=float).reshape(6, 6)
    except (TypeError, ValueError):
        raise ValueError("covariance must be 6x6") from None
    if not np.all(np.isfinite(c)):
        raise ValueError("covariance must be finite")
    return 0.5 * c + 0.5 * c.T  # halves first: c + cᵀ overflows near the float limit


def _age(x: object) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) or x < 0.0:
        raise ValueError(f"age must be a finite number >= 0, got {x!r}")
    return float(x)
