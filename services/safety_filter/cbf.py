r"""Pure CBF-QP safety filter core (no I/O): keeps the follower at least ``d_min`` from others.

Derivation (NED frame: x north, y east, z down; SI units)
---------------------------------------------------------
Follower position ``p_f``, target position ``p_t``, follower modelled as a single integrator
``ṗ_f = u`` where ``u`` is the commanded follower velocity (m/s, NED).

    r = p_t − p_f,   λ = |r|,   n = r / λ,   h = λ − d_min   (h ≥ 0 is the safe set)

Gradient of h with respect to the *follower* position (the state we control):

    ∂λ/∂p_f = −r/λ = −n         ⇒   ∂h/∂p_f = −n,   ∂h/∂p_t = +n

The paper writes ∇h = +r/λ (wrong sign for the follower) and L_g h = (r/λ)·[1 1 1]ᵀ, which
collapses the three input channels into one scalar (wrong: g(x) is the 3×3 identity for a
velocity-commanded integrator, so L_g h = −nᵀ, a row vector).

Mode ``paper`` (target treated as fixed, ṗ_t = 0, as in the paper):

    ḣ = −n·u ≥ −α h        ⇔   n·u ≤ α h

Mode ``aware`` (target velocity v_t known):

    ḣ = n·(v_t − u) ≥ −α h  ⇔   n·u ≤ n·v_t + α h

With the paper's row, a target flying at the follower at speed s is "not seen": the follower
only retreats at α|h|, so the pair settles where α(d_min − λ) = s, i.e. λ = d_min − s/α.
The aware row makes h decay no faster than e^{−αt}, so h stays ≥ 0.

Mode ``robust`` (derivation, assumptions, what it covers and what it flags:
docs/robust-cbf.md). A backup control barrier function in 3-D: a command u is kept when, after
the commands still in flight through the dead time and u for one hold, a flight at full speed
along some escape direction e (PX4's asymmetric limits: 12 m/s level, 3 up, 1.5 down) keeps
the follower's error ball clear of the target's reachable set (speed ≤ S, acceleration ≤ A,
from the track with its covariance and age) by d_min for ever:

    C(u) = max_e min_τ [ dist(x_f(τ; u, e) ± ρ(τ), target set(τ)) − d_min ]  ≥ 0

x_f is a closed-form model of PX4's velocity loop (P, I, drag, acceleration saturation). If
C(u_des) < 0 the QP is solved on C's rows linearised at u_des (one ``cbf:<name>`` per vehicle,
kept only if C of the solution is ≥ 0), else the largest step from the best certified escape
toward u_des is taken; with no certified escape the best one is flown and the result says
``barrier_satisfied=False``. The altitude floor and the geofence faces are rows of the braking
form for a static plane (A = 0, no covariance); in paper/aware mode they are ``a·u ≤ α·gap``.
All of them are kind "barrier" (safety).

Every constraint is a row ``a·u ≤ b`` with a name:

* ``cbf:target`` (and ``cbf:<name>`` for each extra obstacle): ``a = n``, ``b = α h`` (+ ``n·v``
  in aware mode). One barrier row per vehicle, so more vehicles (or an altitude floor or a
  geofence later) are just more rows.
* ``limit:xy:<k>``: horizontal speed. ``limit_shape="norm"`` uses the regular N-gon INSCRIBED in
  the circle |u_xy| = v_xy_max (vertices on the circle, one on the north and east axes when
  N % 4 == 0), so a command never exceeds the true norm limit; it is conservative by at most a
  factor cos(π/N) (0.981 for N = 16, i.e. 11.77 m/s instead of 12 m/s mid-edge).
  ``limit_shape="box"`` uses |u_x| ≤ v_xy_max, |u_y| ≤ v_xy_max (``limit:xy:north`` …), which
  allows √2·v_xy_max on diagonals (the paper's per-axis v_max; PX4 would then saturate).
  ``limit_shape="none"`` drops all input limits (for the closed-form cross-check).
* ``limit:z_up``: −u_z ≤ v_z_up_max (climb is negative u_z in NED);
  ``limit:z_dn``: u_z ≤ v_z_dn_max.

The QP ``min |u − u_des|² s.t. rows`` is solved with piqp's dense interior-point solver.

Failure policy (a defined result, never an exception, never an unfiltered command):

* u_des already satisfies every row: returned exactly unchanged, solver not called (UNCHANGED).
* QP solved: FILTERED.
* QP infeasible (e.g. the target approaches faster than the limits allow a retreat): safety
  wins over tracking and over the limits' shape. The limits are dropped and the minimum-norm
  point of the barrier half-spaces is returned (the slowest command that is still safe;
  RETREAT_INFEASIBLE).
* Non-finite or malformed inputs (RETREAT_BAD_INPUT) or a solver error/exception
  (RETREAT_SOLVER_ERROR): retreat along −n of the most critical vehicle at
  ``retreat_speed_mps``, scaled down into the limits; zero velocity when no direction is
  defined (e.g. own position unknown).
* Coincident vehicles (λ < ``coincident_tol_m``): n is undefined; we use n = +z (treat the
  other vehicle as directly below), so the barrier commands a climb. Chosen because it is
  deterministic, does not depend on (noisy) velocity estimates and moves away from the ground.
  Reported as RETREAT_COINCIDENT.
* Every output is checked against the barrier rows last; if it violates one by more than
  ``barrier_tol`` the minimum-norm safe point replaces it, and if no command satisfies all
  barrier rows at once (vehicles pinching from opposite sides) the result says
  ``barrier_satisfied=False``.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

import numpy as np
import piqp
from numba import njit

# The one configuration (its defaults and validation): services/safety_filter/config.py.
from services.safety_filter.config import FilterConfig, FilterMode, LimitShape  # noqa: F401 (re-exported)

_log = logging.getLogger(__name__)

RowKind = Literal["barrier", "limit"]
# Direction used as n when the vehicles coincide: "other vehicle directly below" -> climb.
_COINCIDENT_N_NED = np.array([0.0, 0.0, 1.0])
# u_des counts as satisfying a row up to this slack (m/s); far below the 1e-6 check.
_UNCHANGED_TOL = 1e-12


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


class FilterStatus(StrEnum):
    UNCHANGED = "unchanged"
    FILTERED = "filtered"
    RETREAT_COINCIDENT = "retreat_coincident"
    RETREAT_INFEASIBLE = "retreat_infeasible"
    RETREAT_SOLVER_ERROR = "retreat_solver_error"
    RETREAT_BAD_INPUT = "retreat_bad_input"

    @property
    def is_retreat(self) -> bool:
        return self.value.startswith("retreat")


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

    @property
    def cbf_margin(self) -> float:
        return self.cbf_margin_mps


def closed_form_projection(a: np.ndarray, b: float, u_des: np.ndarray) -> np.ndarray:
    """The paper's single half-space projection: u = u_des − max(0, a·u_des − b)/|a|² · a."""
    a = np.asarray(a, dtype=float)
    u_des = np.asarray(u_des, dtype=float)
    aa = float(a @ a)
    excess = float(a @ u_des) - b
    if aa == 0.0:
        if b >= 0.0:
            return u_des.copy()
        raise ValueError(f"row 0·u <= {b!r} has no solution")
    return u_des - max(0.0, excess) / aa * a


def _barrier_row(
    config: FilterConfig,
    name: str,
    follower_ned_m: np.ndarray,
    other_ned_m: np.ndarray,
    other_velocity_ned_mps: np.ndarray,
    d_min_m: float,
) -> tuple[ConstraintRow, float, bool]:
    """Barrier row for one other vehicle; returns (row, h_m, coincident)."""
    r = other_ned_m - follower_ned_m
    lam = float(np.linalg.norm(r))
    coincident = lam < config.coincident_tol_m
    n = _COINCIDENT_N_NED.copy() if coincident else r / lam
    h = lam - d_min_m
    b = config.alpha_per_s * h
    if config.mode == "aware":
        b += float(n @ other_velocity_ned_mps)
    return ConstraintRow(name=f"cbf:{name}", a=n, b=b, kind="barrier"), h, coincident


def barrier_rows(config: FilterConfig, inputs: FilterInputs) -> list[ConstraintRow]:
    """One barrier row per vehicle (target first). Inputs must be finite (else ValueError)."""
    rows, _, _ = _barrier_rows_detail(config, inputs)
    return rows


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
    return 0.5 * (c + c.T)


def _age(x: object) -> float:
    if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x) or x < 0.0:
        raise ValueError(f"age must be a finite number >= 0, got {x!r}")
    return float(x)


@dataclass(frozen=True)
class RobustTerms:
    """The pieces of one robust barrier (docs/robust-cbf.md), for diagnostics and tests."""

    margin_m: float  # m = k_p σ_p,n + ½ A age²: distance the estimate may be off by
    closing_mps: float  # c̄ = n·(v_f − v_t) + e_f + k_v σ_v,n + A·age (worst-case closing)
    stopping_m: float  # φ(c̄) = T_d c̄₊ + c̄₊²/(2 a_b)
    h_m: float  # h_r = λ − d_min − m − φ(c̄)
    b_brake_mps: float  # n·u ≤ n·v_f + (γ h_r − c̄)/(K φ') − (δ + A)/K
    b_aware_mps: float  # n·u ≤ n·v_t + α (λ − d_min): robust is never looser than aware


def _stopping(config: FilterConfig, closing_mps: float) -> tuple[float, float]:
    """φ(c) = T_d c₊ + c₊²/(2 a_b) and φ'(c) (right derivative: T_d at c ≤ 0)."""
    cp = max(closing_mps, 0.0)
    phi = config.dead_time_s * cp + cp * cp / (2.0 * config.a_brake_mps2)
    return phi, config.dead_time_s + cp / config.a_brake_mps2


def _robust_b(
    config: FilterConfig,
    n: np.ndarray,
    v_f: np.ndarray,
    h_m: float,
    closing_mps: float,
    accel_err_mps2: float,
) -> float:
    """Right side of ``n·u ≤ b`` from ḣ ≥ −γh on n·a_f = K n·(u − v_f) + δ (see module doc)."""
    _, dphi = _stopping(config, closing_mps)
    k = config.follower_gain_per_s  # dphi ≥ T_d > 0 (validated)
    return (
        float(n @ v_f)
        + ((config.robust_alpha_per_s * h_m - closing_mps) / dphi - accel_err_mps2) / k
    )


def robust_terms(
    config: FilterConfig,
    follower_ned_m: np.ndarray,
    follower_velocity_ned_mps: np.ndarray,
    other_ned_m: np.ndarray,
    other_velocity_ned_mps: np.ndarray,
    covariance: np.ndarray,
    age_s: float,
    d_min_m: float,
) -> tuple[np.ndarray, RobustTerms, bool]:
    """Direction n, the robust barrier's terms and whether the vehicles coincide."""
    r = other_ned_m - follower_ned_m
    lam = float(np.linalg.norm(r))
    coincident = lam < config.coincident_tol_m
    n = _COINCIDENT_N_NED.copy() if coincident else r / lam
    a_t = config.a_target_max_mps2
    sig_p = math.sqrt(max(0.0, float(n @ covariance[:3, :3] @ n)))
    sig_v = math.sqrt(max(0.0, float(n @ covariance[3:, 3:] @ n)))
    margin = config.k_sigma_pos * sig_p + 0.5 * a_t * age_s * age_s
    closing = (
        float(n @ (follower_velocity_ned_mps - other_velocity_ned_mps))
        + config.v_follower_err_mps
        + config.k_sigma_vel * sig_v
        + a_t * age_s
    )
    phi, _ = _stopping(config, closing)
    h = lam - d_min_m - margin - phi
    # δ: the loop's own error plus K·e_f (PX4 acts on the true velocity, we only see v̂_f).
    accel_err = config.follower_accel_err_mps2 + a_t
    b_brake = _robust_b(config, n, follower_velocity_ned_mps, h, closing, accel_err)
    b_aware = float(n @ other_velocity_ned_mps) + config.alpha_per_s * (lam - d_min_m)
    return n, RobustTerms(margin, closing, phi, h, b_brake, b_aware), coincident


# --------------------------------------------------------------------------- robust: backup
# The 3-D robust barrier (docs/robust-cbf.md, "Backup certificate"). A command u is safe when
# the plan "the commands already sent during the dead time, then u for one hold, then flee at
# full speed along some direction e" keeps the follower's reachable positions at least d_min
# from the target's reachable set for all future time. The flight model, the target's reachable
# set and the error bounds are closed forms, evaluated on a τ grid for every e at once.

_GRID_TOL_M = 0.1  # L may dip between grid points by at most this much (see the doc)


@dataclass(frozen=True)
class BackupCertificate:
    """One evaluation of the backup certificate for a set of (candidate, direction) pairs."""

    value_m: np.ndarray  # (P,) min over τ and vehicles of the distance left over d_min
    tau_s: np.ndarray  # (P,) where that minimum is
    vehicle: np.ndarray  # (P,) which vehicle (0 = target) it is for


@dataclass(frozen=True)
class _Other:
    """Another vehicle's estimate as the certificate needs it (all at the tick)."""

    name: str
    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    margin_m: float  # m = k_p σ_p + ½ A age² (the largest σ over all directions)
    vel_err_mps: float  # e_v = k_v σ_v + A age
    d_min_m: float


def _tau_grid(config: FilterConfig) -> np.ndarray:
    """τ ≥ 0: fine steps over the first 2 s (where the minima are), coarser to the horizon."""
    return _tau_grid_cached(config.backup_step_s, config.backup_horizon_s)


@functools.lru_cache(maxsize=8)
def _tau_grid_cached(step_s: float, horizon_s: float) -> np.ndarray:
    fine_end = min(2.0, horizon_s)
    fine = np.arange(0.0, fine_end + 1e-9, step_s)
    coarse = np.arange(fine[-1] + 2.5 * step_s, horizon_s + 1e-9, 2.5 * step_s)
    return np.concatenate([fine, coarse])


@functools.lru_cache(maxsize=8)
def _fixed_directions() -> np.ndarray:
    """Escape directions tried every tick: level ring, rings 20° up and down, straight up."""
    dirs = []
    for elev_deg, count in ((0.0, 12), (-20.0, 6), (20.0, 6)):  # NED: negative z is up
        el = math.radians(elev_deg)
        for k in range(count):
            az = 2.0 * math.pi * k / count
            dirs.append((math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)))
    dirs.append((0.0, 0.0, -1.0))
    return np.array(dirs)


def _directions(n_ned: np.ndarray) -> np.ndarray:
    """Fixed directions plus the ones the geometry suggests: −n, level −n, level ⊥ n."""
    extra = [-n_ned]
    nxy = np.array([n_ned[0], n_ned[1], 0.0])
    if float(np.linalg.norm(nxy)) > 1e-3:
        nxy /= np.linalg.norm(nxy)
        extra += [-nxy, np.array([-nxy[1], nxy[0], 0.0]), np.array([nxy[1], -nxy[0], 0.0])]
    return np.vstack([_fixed_directions(), np.array(extra)])


def _max_speed_along(config: FilterConfig, e: np.ndarray) -> np.ndarray:
    """Largest w with w·e inside the input limits (the backup command is w·e), shape (E,)."""
    exy = np.hypot(e[:, 0], e[:, 1])
    if config.limit_shape == "norm":
        vxy = config.v_xy_max_mps * math.cos(math.pi / config.polygon_sides)
        w_xy = np.where(exy > 1e-9, vxy / np.maximum(exy, 1e-9), np.inf)
    elif config.limit_shape == "box":
        m = np.maximum(np.abs(e[:, 0]), np.abs(e[:, 1]))
        w_xy = np.where(m > 1e-9, config.v_xy_max_mps / np.maximum(m, 1e-9), np.inf)
    else:
        w_xy = np.where(exy > 1e-9, config.v_xy_max_mps / np.maximum(exy, 1e-9), np.inf)
    ez = e[:, 2]
    w_z = np.where(
        ez > 1e-9,
        config.v_z_dn_max_mps / np.maximum(ez, 1e-9),
        np.where(ez < -1e-9, config.v_z_up_max_mps / np.maximum(-ez, 1e-9), np.inf),
    )
    w_cap = np.where(exy > 1e-9, config.backup_speed_xy_mps / np.maximum(exy, 1e-9), np.inf)
    return np.minimum(np.minimum(w_xy, w_cap), w_z)


def _clamp_setpoint(config: FilterConfig, u: np.ndarray) -> np.ndarray:
    """What PX4 does to a velocity setpoint: xy norm and z limits (shape (..., 3))."""
    u = np.array(u, dtype=float)
    sxy = np.hypot(u[..., 0], u[..., 1])
    scale = np.where(sxy > config.v_xy_max_mps, config.v_xy_max_mps / np.maximum(sxy, 1e-12), 1.0)
    u[..., 0] *= scale
    u[..., 1] *= scale
    u[..., 2] = np.clip(u[..., 2], -config.v_z_up_max_mps, config.v_z_dn_max_mps)
    return u


def _loop_modes(config: FilterConfig) -> tuple[np.ndarray, ...]:
    """Per-axis PX4 velocity loop with drag: v̇ = K(u − v) + I − c_d v, İ = k_i(u − v).

    Returns (K, a = K + c_d, s1, s2) with s1 < s2 < 0 the eigenvalues of the error dynamics
    ż = [[−a, 1], [−k_i, 0]] z, z = (v − u, I − c_d u)."""
    return _loop_modes_cached(
        config.follower_gain_per_s,
        config.follower_gain_z_per_s,
        config.follower_integral_per_s2,
        config.follower_integral_z_per_s2,
        config.follower_drag_per_s,
    )


@functools.lru_cache(maxsize=8)
def _loop_modes_cached(
    k_xy: float, k_z: float, i_xy: float, i_z: float, cd: float
) -> tuple[np.ndarray, ...]:
    K = np.array([k_xy, k_xy, k_z])
    ki = np.array([i_xy, i_xy, i_z])
    a = K + cd
    disc = np.sqrt(np.maximum(a * a - 4.0 * ki, 0.0))
    s1 = (-a - disc) / 2.0
    s2 = np.minimum((-a + disc) / 2.0, -1e-6)  # k_i = 0: the slow mode is a pure integrator
    s1 = np.where(np.abs(s1 - s2) < 1e-9, s1 - 1e-6, s1)
    return K, a, s1, s2


def _flow(
    config: FilterConfig,
    x0: np.ndarray,
    v0: np.ndarray,
    i0: np.ndarray,
    u: np.ndarray,
    t: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and integrator after t ≥ 0 at a fixed setpoint u (broadcasting;
    t has the leading shape). First a saturated phase if the demanded acceleration exceeds
    ``follower_accel_max_mps2`` (constant |a| along the demand, integrator frozen, as PX4's
    anti-windup does), then the linear loop in closed form."""
    K = _loop_modes(config)[0]
    cd = config.follower_drag_per_s
    a_s = config.follower_accel_max_mps2
    u = _clamp_setpoint(config, u)
    t = np.asarray(t, dtype=float)[..., None]
    # The controller's demand (thrust) saturates; drag acts on top of it, unsaturated.
    demand = K * (u - v0) + i0
    dn = np.linalg.norm(demand, axis=-1, keepdims=True)
    # |demand| shrinks at about K·a_s while saturated; the slowest axis bounds the phase.
    t_sat = np.maximum(dn - a_s, 0.0) / (float(np.min(K)) * a_s)
    ts = np.minimum(t, t_sat)
    v_inf = demand * (a_s / np.maximum(dn, 1e-12)) / max(cd, 1e-9)  # v̇ = thrust − c_d v
    dec = (1.0 - np.exp(-max(cd, 1e-9) * ts)) / max(cd, 1e-9)
    x1 = x0 + v_inf * ts + (v0 - v_inf) * dec
    v1 = v_inf + (v0 - v_inf) * np.exp(-max(cd, 1e-9) * ts)
    # Then the linear loop from where the saturated phase left it.
    return _flow_linear(config, x1, v1, i0, u, np.maximum(t - t_sat, 0.0)[..., 0])


@functools.lru_cache(maxsize=16)
def _segment_map(config: FilterConfig, length_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The unsaturated loop over ``length_s`` at a fixed setpoint, per axis: the state
    s = (x, v, I) maps as s' = Φ s + Γ u (Φ: (3 axes, 3, 3), Γ: (3 axes, 3)). Exact for the
    linear loop of :func:`_flow` (used for the dead time and the one-hold candidate)."""
    phi = np.empty((3, 3, 3))
    gam = np.empty((3, 3))
    for ax in range(3):
        for col in range(4):  # x, v, I basis states, then the unit input
            s0 = np.zeros(3)
            uu = np.zeros(3)
            if col < 3:
                s0[col] = 1.0
            else:
                uu[ax] = 1.0
            x0 = np.zeros(3)
            v0 = np.zeros(3)
            i0 = np.zeros(3)
            x0[ax], v0[ax], i0[ax] = s0
            x, v, i = _flow_linear(config, x0, v0, i0, uu, np.array(length_s))
            out = np.array([x[ax], v[ax], i[ax]])
            if col < 3:
                phi[ax, :, col] = out
            else:
                gam[ax] = out
    return phi, gam


def _flow_linear(
    config: FilterConfig,
    x0: np.ndarray,
    v0: np.ndarray,
    i0: np.ndarray,
    u: np.ndarray,
    t: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The linear loop's closed form (no saturation, no setpoint clamp)."""
    _, a, s1, s2 = _loop_modes(config)
    cd = config.follower_drag_per_s
    tl = np.asarray(t, dtype=float)[..., None]
    zv, zi = v0 - u, i0 - cd * u
    c1 = ((a + s2) * zv - zi) / (s2 - s1)
    c2 = (zi - (a + s1) * zv) / (s2 - s1)
    e1, e2 = np.exp(s1 * tl), np.exp(s2 * tl)
    x = x0 + u * tl + c1 * (e1 - 1.0) / s1 + c2 * (e2 - 1.0) / s2
    v = u + c1 * e1 + c2 * e2
    i = cd * u + c1 * (a + s1) * e1 + c2 * (a + s2) * e2
    return x, v, i


@functools.lru_cache(maxsize=8)
def _history_operator(
    config: FilterConfig, n_hist: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The dead time as linear maps: the state at boundary k (k·seg) is A[k] s0 + Σ_j B[k, j]
    u_j (A: (n+1, axis, 3, 3), B: (n+1, n, axis, 3)); W interpolates the grid points inside."""
    seg = config.dead_time_s / n_hist
    phi, gam = _segment_map(config, seg)
    A = np.empty((n_hist + 1, 3, 3, 3))
    B = np.zeros((n_hist + 1, n_hist, 3, 3))
    A[0] = np.broadcast_to(np.eye(3), (3, 3, 3))
    for k in range(1, n_hist + 1):
        A[k] = np.einsum("aij,ajk->aik", phi, A[k - 1])
        B[k, : k - 1] = np.einsum("aij,naj->nai", phi, B[k - 1, : k - 1])
        B[k, k - 1] = gam
    taus = _tau_grid(config)
    inside = taus[taus < config.dead_time_s - 1e-12]
    t_bound = np.arange(n_hist + 1) * seg
    W = np.stack([np.interp(inside, t_bound, np.eye(n_hist + 1)[i]) for i in range(n_hist + 1)], 1)
    return A, B, W


class _Plan:
    """The follower's planned motion: history (dead time), candidate (one hold), backup."""

    def __init__(
        self,
        config: FilterConfig,
        p_f: np.ndarray,
        v_f: np.ndarray,
        history_ned_mps: Sequence[np.ndarray],
    ) -> None:
        self.config = config
        c = config
        self.taus = _tau_grid(c)
        self.t_c = c.dead_time_s  # the candidate starts acting here
        self.t_b = c.dead_time_s + c.hold_s  # the backup starts acting here
        n_hist = max(1, round(c.dead_time_s / c.tick_s))
        hist = [np.asarray(h, dtype=float) for h in list(history_ned_mps)[-n_hist:]]
        hist = [v_f.copy()] * (n_hist - len(hist)) + hist  # unknown past: "it kept v_f"
        # PX4's integrator holds the drag of the current speed (its steady state). The dead
        # time and the candidate's hold use the linear loop (precomputed maps), the backup
        # the saturated one: its first command is the large step.
        A, B, W = _history_operator(c, n_hist)
        s0 = np.stack([p_f, v_f, c.follower_drag_per_s * v_f], axis=1).astype(float)  # (3, 3)
        U = _clamp_setpoint(c, np.array(hist))  # (n_hist, axis)
        st = np.einsum("aij,aj->ai", A[-1], s0) + np.einsum("jai,ja->ai", B[-1], U)
        x_b = np.einsum("kai,ai->ka", A[:, :, 0, :], s0) + np.einsum(
            "kja,ja->ka", B[:, :, :, 0], U
        )
        self.x_hist = W @ x_b  # grid points inside the dead time, from the boundaries
        self.state_c0 = st  # (axis, [x, v, I]) when the candidate starts acting
        self.x_c0, self.v_c0, self.i_c0 = st[:, 0], st[:, 1], st[:, 2]
        self._phi_h, self._gam_h = _segment_map(c, c.hold_s)
        self.mask_c = (self.taus >= self.t_c - 1e-12) & (self.taus < self.t_b - 1e-12)
        self.mask_b = self.taus >= self.t_b - 1e-12
        # Error ball: the velocity estimate's error e_f and the loop's unmodelled acceleration
        # δ (a velocity error of δ/a through the loop), not assumed to decay.
        k_fast = float(np.min(_loop_modes(c)[1]))
        self.vel_err = c.v_follower_err_mps + c.backup_accel_err_mps2 / k_fast
        self.rho = self.vel_err * self.taus

    def positions(self, u_cand: np.ndarray, u_backup: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Follower positions (P, T, 3) on the grid and its velocity at the horizon (P, 3)."""
        c = self.config
        P = u_cand.shape[0]
        T = self.taus.shape[0]
        out = np.empty((P, T, 3))
        n_h = self.x_hist.shape[0]
        out[:, :n_h] = self.x_hist
        # The candidate's hold: the linear map to t_b (P, axis, state), positions inside it
        # along the velocity at t_c (the hold is short: the error is below ½·a·hold²).
        st_b = (
            np.einsum("aij,aj->ai", self._phi_h, self.state_c0)[None]
            + self._gam_h[None] * _clamp_setpoint(c, u_cand)[:, :, None]
        )
        tc = self.taus[self.mask_c] - self.t_c
        if tc.size:
            out[:, self.mask_c] = self.x_c0 + self.v_c0 * tc[:, None]
        x_b0, v_b0, i_b0 = st_b[:, :, 0], st_b[:, :, 1], st_b[:, :, 2]
        tb = self.taus[self.mask_b] - self.t_b
        xs, vs, _ = _flow(
            c,
            x_b0[:, None, :],
            v_b0[:, None, :],
            i_b0[:, None, :],
            u_backup[:, None, :],
            np.tile(tb, (P, 1)),
        )
        out[:, self.mask_b] = xs
        return out, vs[:, -1, :]


# The certificate's arithmetic compiled (numba, as the vehicle model): the same closed forms
# as ``_flow`` / ``_Plan.positions`` / ``_gap_to_sets`` (a unit test checks they agree), one
# pass per (candidate, escape) pair without temporaries. ``cache=True``: compiled once.
_JIT = njit(cache=True, nogil=True)


@_JIT
def _cert_kernel(
    taus, n_h, x_hist, x_c0, v_c0, state_c0, phi_h, gam_h,
    cands, backs,
    K, a, s1, s2, cd, a_s, a_min, vxy, vup, vdn, t_c, t_b,
    op, ov, om, oe, od,
    acc_t, speed_t, rho, vel_err, grid_tol, floor_z, has_floor,
    want, x_out, l_out, c_out, value, ti_out, veh_out,
):  # pragma: no cover - compiled
    P = cands.shape[0]
    T = taus.shape[0]
    V = op.shape[0]
    for p in range(P):
        uc = np.empty(3)
        ub = np.empty(3)
        for src, dst in ((cands, uc), (backs, ub)):
            dst[0] = src[p, 0]
            dst[1] = src[p, 1]
            dst[2] = src[p, 2]
            sxy = math.sqrt(dst[0] * dst[0] + dst[1] * dst[1])
            if sxy > vxy:
                dst[0] *= vxy / sxy
                dst[1] *= vxy / sxy
            dst[2] = min(max(dst[2], -vup), vdn)
        xb = np.empty(3)
        vb = np.empty(3)
        ib = np.empty(3)
        for ax in range(3):
            for r in range(3):
                s = gam_h[ax, r] * uc[ax]
                for q in range(3):
                    s += phi_h[ax, r, q] * state_c0[ax, q]
                if r == 0:
                    xb[ax] = s
                elif r == 1:
                    vb[ax] = s
                else:
                    ib[ax] = s
        # saturated phase of the backup's first step
        dem = np.empty(3)
        dn = 0.0
        for ax in range(3):
            dem[ax] = K[ax] * (ub[ax] - vb[ax]) + ib[ax]
            dn += dem[ax] * dem[ax]
        dn = math.sqrt(dn)
        t_sat = max(dn - a_s, 0.0) / (a_min * a_s)
        cdp = max(cd, 1e-9)
        best = math.inf
        bt = 0
        bv = 0
        zmax = -math.inf
        x = np.empty(3)
        v_end = np.empty(3)
        for k in range(T):
            tau = taus[k]
            if k < n_h:
                for ax in range(3):
                    x[ax] = x_hist[k, ax]
            elif tau < t_b - 1e-12:
                for ax in range(3):
                    x[ax] = x_c0[ax] + v_c0[ax] * (tau - t_c)
            else:
                t = tau - t_b
                ts = min(t, t_sat)
                tl = max(t - t_sat, 0.0)
                for ax in range(3):
                    v_inf = (dem[ax] * (a_s / dn) if dn > 1e-12 else 0.0) / cdp
                    ed = math.exp(-cdp * ts)
                    x1 = xb[ax] + v_inf * ts + (vb[ax] - v_inf) * (1.0 - ed) / cdp
                    v1 = v_inf + (vb[ax] - v_inf) * ed
                    zv = v1 - ub[ax]
                    zi = ib[ax] - cd * ub[ax]
                    d = s2[ax] - s1[ax]
                    c1 = ((a[ax] + s2[ax]) * zv - zi) / d
                    c2 = (zi - (a[ax] + s1[ax]) * zv) / d
                    e1 = math.exp(s1[ax] * tl)
                    e2 = math.exp(s2[ax] * tl)
                    x[ax] = x1 + ub[ax] * tl + c1 * (e1 - 1.0) / s1[ax] + c2 * (e2 - 1.0) / s2[ax]
                    v_end[ax] = ub[ax] + c1 * e1 + c2 * e2
            if want:
                for ax in range(3):
                    x_out[p, k, ax] = x[ax]
            zmax = max(zmax, x[2])
            for o in range(V):
                d1 = 0.0
                d2 = 0.0
                for ax in range(3):
                    c = op[o, ax] + ov[o, ax] * tau - x[ax]
                    d1 += c * c
                    e = op[o, ax] - x[ax]
                    d2 += e * e
                l1 = math.sqrt(d1) - (om[o] + oe[o] * tau + 0.5 * acc_t * tau * tau)
                l2 = math.sqrt(d2) - (om[o] + speed_t * tau)
                use2 = l2 > l1
                gap = (l2 if use2 else l1) - rho[k] - od[o] - grid_tol
                if want:
                    l_out[p, o, k] = gap
                    for ax in range(3):
                        c_out[p, o, k, ax] = op[o, ax] + (0.0 if use2 else ov[o, ax] * tau)
                if gap < best:
                    best = gap
                    bt = k
                    bv = o
        ok = True
        for o in range(V):
            dd = 0.0
            for ax in range(3):
                dd += (x[ax] - op[o, ax]) ** 2
            dd = max(math.sqrt(dd), 1e-9)
            along = 0.0
            for ax in range(3):
                along += (x[ax] - op[o, ax]) / dd * v_end[ax]
            if along < vel_err + speed_t + 1e-3:
                ok = False
        if has_floor and (zmax > floor_z or ub[2] > 1e-9):
            ok = False
        value[p] = best if ok else -math.inf
        ti_out[p] = bt
        veh_out[p] = bv


def _others_for_backup(config: FilterConfig, inputs: FilterInputs) -> list[_Other]:
    """Target first, then obstacles, with their margins (the covariance's largest σ)."""
    a_t = config.a_target_max_mps2

    def one(name: str, p: object, v: object, cov: object, age: object, d: float) -> _Other:
        pp, vv = _vec3(p), _vec3(v)
        if pp is None or vv is None:
            raise ValueError(f"{name} position/velocity must be finite 3-vectors")
        c6 = _cov6(cov)
        a = _age(age)
        # The worst direction is not known in advance: the largest eigenvalue bounds every n.
        sp = math.sqrt(max(0.0, float(np.linalg.eigvalsh(c6[:3, :3])[-1])))
        sv = math.sqrt(max(0.0, float(np.linalg.eigvalsh(c6[3:, 3:])[-1])))
        return _Other(
            name,
            pp,
            vv,
            config.k_sigma_pos * sp + 0.5 * a_t * a * a,
            config.k_sigma_vel * sv + a_t * a,
            d,
        )

    others = [
        one(
            "target",
            inputs.target_position_ned_m,
            inputs.target_velocity_ned_mps,
            getattr(inputs, "target_covariance", None),
            getattr(inputs, "target_age_s", 0.0),
            config.d_min_m,
        )
    ]
    for obs in inputs.obstacles:
        d = config.d_min_m if obs.d_min_m is None else obs.d_min_m
        others.append(
            one(
                obs.name,
                obs.position_ned_m,
                obs.velocity_ned_mps,
                getattr(obs, "covariance", None),
                getattr(obs, "age_s", 0.0),
                d,
            )
        )
    return others


def _gap_to_sets(
    config: FilterConfig, plan: _Plan, others: Sequence[_Other], x_f: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """L (P, V, T): distance from the follower's error ball to each vehicle's reachable set,
    less d_min; plus which ball is the tighter bound (0: accel-bounded, 1: speed-bounded) and
    its centre (P, V, T, 3) for the linearised rows."""
    t = plan.taus
    A, S = config.a_target_max_mps2, config.v_target_max_mps
    Ls, which, centres = [], [], []
    for o in others:
        c1 = o.position_ned_m + o.velocity_ned_mps * t[:, None]  # (T, 3)
        r1 = o.margin_m + o.vel_err_mps * t + 0.5 * A * t * t
        r2 = o.margin_m + S * t
        l1 = np.linalg.norm(c1 - x_f, axis=-1) - r1
        l2 = np.linalg.norm(o.position_ned_m - x_f, axis=-1) - r2
        use2 = l2 > l1
        Ls.append(np.maximum(l1, l2) - plan.rho - o.d_min_m - _GRID_TOL_M)
        which.append(use2)
        centres.append(np.where(use2[..., None], o.position_ned_m, c1))
    return np.stack(Ls, 1), np.stack(which, 1), np.stack(centres, 1)


def backup_certificate(
    config: FilterConfig,
    plan: _Plan,
    others: Sequence[_Other],
    u_cand: np.ndarray,
    u_backup: np.ndarray,
    floor_z_ned_m: float | None,
    *,
    detail: bool = False,
) -> tuple[BackupCertificate, tuple[np.ndarray, np.ndarray, np.ndarray] | None]:
    """Certificate value per (candidate, backup) pair; −inf where the backup is not safe for
    ever (too slow to outrun the target, or descending into the altitude floor). ``detail``:
    also the plan's positions (P, T, 3), the gaps L (P, V, T) and the sets' centres."""
    c = config
    P = u_cand.shape[0]
    T = plan.taus.shape[0]
    V = len(others)
    K, a, s1, s2 = _loop_modes(c)
    op = np.array([o.position_ned_m for o in others], dtype=float)
    ov = np.array([o.velocity_ned_mps for o in others], dtype=float)
    om = np.array([o.margin_m for o in others], dtype=float)
    oe = np.array([o.vel_err_mps for o in others], dtype=float)
    od = np.array([o.d_min_m for o in others], dtype=float)
    x_out = np.empty((P, T, 3) if detail else (1, 1, 3))
    l_out = np.empty((P, V, T) if detail else (1, 1, 1))
    c_out = np.empty((P, V, T, 3) if detail else (1, 1, 1, 3))
    value = np.empty(P)
    ti = np.empty(P, dtype=np.int64)
    veh = np.empty(P, dtype=np.int64)
    _cert_kernel(
        plan.taus, plan.x_hist.shape[0], plan.x_hist, plan.x_c0, plan.v_c0, plan.state_c0,
        plan._phi_h, plan._gam_h,
        np.ascontiguousarray(u_cand, dtype=float), np.ascontiguousarray(u_backup, dtype=float),
        K, a, s1, s2, float(c.follower_drag_per_s), float(c.follower_accel_max_mps2),
        float(np.min(K)), float(c.v_xy_max_mps), float(c.v_z_up_max_mps),
        float(c.v_z_dn_max_mps), float(plan.t_c), float(plan.t_b),
        op, ov, om, oe, od,
        float(c.a_target_max_mps2), float(c.v_target_max_mps), plan.rho, float(plan.vel_err),
        _GRID_TOL_M, 0.0 if floor_z_ned_m is None else float(floor_z_ned_m),
        floor_z_ned_m is not None,
        detail, x_out, l_out, c_out, value, ti, veh,
    )
    cert = BackupCertificate(value, plan.taus[ti], veh)
    return cert, ((x_out, l_out, c_out) if detail else None)


def backup_certificate_reference(
    config: FilterConfig,
    plan: _Plan,
    others: Sequence[_Other],
    u_cand: np.ndarray,
    u_backup: np.ndarray,
    floor_z_ned_m: float | None,
) -> np.ndarray:
    """The same certificate in plain numpy (slow; the kernel's cross-check in the tests)."""
    x_f, v_end = plan.positions(u_cand, u_backup)
    L, _, _ = _gap_to_sets(config, plan, others, x_f)
    value = L.reshape(u_cand.shape[0], -1).min(axis=1)
    ok = np.ones(u_cand.shape[0], dtype=bool)
    for o in others:
        away = x_f[:, -1, :] - o.position_ned_m
        unit = away / np.maximum(np.linalg.norm(away, axis=-1), 1e-9)[:, None]
        ok &= np.einsum("pi,pi->p", unit, v_end) >= plan.vel_err + config.v_target_max_mps + 1e-3
    if floor_z_ned_m is not None:
        ub_z = _clamp_setpoint(config, u_backup)[:, 2]
        ok &= (np.max(x_f[:, :, 2], axis=1) <= floor_z_ned_m) & (ub_z <= 1e-9)
    return np.where(ok, value, -np.inf)


_FD_STEP_MPS = 0.1  # finite-difference step for the rows' sensitivity to u


def certificate_and_rows(
    config: FilterConfig,
    plan: _Plan,
    others: Sequence[_Other],
    u0: np.ndarray,
    u_backup: np.ndarray,
    floor_z_ned_m: float | None,
) -> tuple[float, list[ConstraintRow]]:
    """The certificate of (u0, backup) and its rows ``cbf:<name>``, one per vehicle: the gap at
    the vehicle's critical τ linearised in u at u0 (``a·u ≤ b``, |a| = 1, slack in m/s of
    command). n̂·(c − x_f(u)) is a lower bound of |c − x_f(u)| for any unit n̂, so a command on
    the rows' side keeps the bound up to the plan's curvature in u; the filter re-checks the
    certificate itself on what it returns. Sensitivity: one finite difference per axis."""
    cands = np.vstack([u0[None, :], u0[None, :] + _FD_STEP_MPS * np.eye(3)])
    cert, detail = backup_certificate(
        config, plan, others, cands, np.tile(u_backup, (4, 1)), floor_z_ned_m, detail=True
    )
    assert detail is not None
    x_f, L, centres = detail
    rows: list[ConstraintRow] = []
    for k, o in enumerate(others):
        ti = int(np.argmin(L[0, k]))
        gap = centres[0, k, ti] - x_f[0, ti]
        n_hat = gap / max(float(np.linalg.norm(gap)), 1e-9)
        J = (x_f[1:, ti] - x_f[0, ti]) / _FD_STEP_MPS  # row i: ∂x_f/∂u_i
        a = J @ n_hat  # ∂(n̂·x_f)/∂u
        na = float(np.linalg.norm(a))
        lk = float(L[0, k, ti])
        if na < 1e-3:  # the critical τ is inside the dead time: no command changes it
            d = o.position_ned_m - plan.x_c0
            a, na = d / max(float(np.linalg.norm(d)), 1e-9), 1e-3
        else:
            a = a / na
        rows.append(ConstraintRow(f"cbf:{o.name}", a, float(a @ u0) + lk / na, "barrier"))
    return float(cert.value_m[0]), rows


def _wall_row(
    config: FilterConfig, name: str, a: np.ndarray, gap_m: float, v_f: np.ndarray | None
) -> ConstraintRow:
    """Barrier for a fixed plane: ``gap_m`` = distance left along unit ``a`` (≥ 0 safe).

    paper/aware: a·u ≤ α·gap. robust: the braking barrier of a static obstacle (no target
    acceleration, no estimate covariance), i.e. the same form with A = 0, σ = 0, age = 0.
    """
    if config.mode != "robust" or v_f is None:
        return ConstraintRow(name, a, config.alpha_per_s * gap_m, "barrier")
    closing = float(a @ v_f) + config.v_follower_err_mps
    phi, _ = _stopping(config, closing)
    h = gap_m - phi
    b_brake = _robust_b(config, a, v_f, h, closing, config.follower_accel_err_mps2)
    return ConstraintRow(name, a, min(b_brake, config.alpha_per_s * gap_m), "barrier")


def safety_plane_rows(
    config: FilterConfig, follower_ned_m: np.ndarray, follower_velocity_ned_mps: np.ndarray | None
) -> list[ConstraintRow]:
    """Altitude floor and geofence rows (kind "barrier": they are safety, not input shape)."""
    rows: list[ConstraintRow] = []
    pf, vf = follower_ned_m, follower_velocity_ned_mps
    if config.altitude_floor_m is not None:
        # Altitude −z ≥ floor ⇔ gap = −z − floor ≥ 0; moving down (+z) closes it.
        gap = -float(pf[2]) - config.altitude_floor_m
        rows.append(_wall_row(config, "floor", np.array([0.0, 0.0, 1.0]), gap, vf))
    if config.geofence_ned_m is not None:
        lo = np.asarray(config.geofence_ned_m[0], dtype=float)
        hi = np.asarray(config.geofence_ned_m[1], dtype=float)
        for i, axis in enumerate("xyz"):
            e = np.zeros(3)
            e[i] = 1.0
            rows.append(_wall_row(config, f"fence:{axis}_max", e, float(hi[i] - pf[i]), vf))
            rows.append(_wall_row(config, f"fence:{axis}_min", -e, float(pf[i] - lo[i]), vf))
    return rows


def _backup_rows_detail(
    config: FilterConfig,
    inputs: FilterInputs,
    pf: np.ndarray,
    vf: np.ndarray,
    u_des: np.ndarray,
    history: Sequence[np.ndarray] = (),
) -> tuple[list[ConstraintRow], float, bool]:
    """Robust rows of a filter with no past (``history`` empty): the certificate's rows at
    u_des for the escape that certifies u_des best (else the best escape), then the planes."""
    others = _others_for_backup(config, inputs)
    r = others[0].position_ned_m - pf
    lam = float(np.linalg.norm(r))
    coincident = lam < config.coincident_tol_m
    n = _COINCIDENT_N_NED.copy() if coincident else r / lam
    floor_z = None if config.altitude_floor_m is None else -float(config.altitude_floor_m)
    plan = _Plan(config, pf, vf, history)
    dirs = _directions(n)
    ub = dirs * _max_speed_along(config, dirs)[:, None]
    cert, _ = backup_certificate(
        config, plan, others, np.tile(u_des, (ub.shape[0], 1)), ub, floor_z
    )
    v = cert.value_m
    if not np.any(np.isfinite(v)):
        v = backup_certificate(config, plan, others, ub, ub, floor_z)[0].value_m
    j = int(np.argmax(np.where(np.isfinite(v), v, -1e9)))
    _, rows = certificate_and_rows(config, plan, others, u_des, ub[j], floor_z)
    rows.extend(safety_plane_rows(config, pf, vf))
    return rows, lam - config.d_min_m, coincident


def _barrier_rows_detail(
    config: FilterConfig, inputs: FilterInputs
) -> tuple[list[ConstraintRow], float, bool]:
    pf = _vec3(inputs.follower_position_ned_m)
    pt = _vec3(inputs.target_position_ned_m)
    vt = _vec3(inputs.target_velocity_ned_mps)
    if pf is None or pt is None or vt is None:
        raise ValueError("follower/target position and target velocity must be finite 3-vectors")
    raw_vf = getattr(inputs, "follower_velocity_ned_mps", None)
    vf = None if raw_vf is None else _vec3(raw_vf)
    if raw_vf is not None and vf is None:
        raise ValueError("follower velocity must be a finite 3-vector")
    robust = config.mode == "robust"
    if robust and vf is None:
        raise ValueError("robust mode needs the follower velocity")
    if robust:
        assert vf is not None
        u_des = _vec3(inputs.u_des_ned_mps)
        if u_des is None:
            raise ValueError("u_des must be a finite 3-vector")
        return _backup_rows_detail(config, inputs, pf, vf, u_des)
    row, h_target, coincident = _barrier_row(config, "target", pf, pt, vt, config.d_min_m)
    rows = [row]
    for obs in inputs.obstacles:
        po, vo = _vec3(obs.position_ned_m), _vec3(obs.velocity_ned_mps)
        if po is None or vo is None:
            raise ValueError(f"obstacle {obs.name!r} position/velocity must be finite 3-vectors")
        d_min = config.d_min_m if obs.d_min_m is None else obs.d_min_m
        row, _, c = _barrier_row(config, obs.name, pf, po, vo, d_min)
        rows.append(row)
        coincident = coincident or c
    rows.extend(safety_plane_rows(config, pf, vf))
    return rows, h_target, coincident


def limit_rows(config: FilterConfig) -> list[ConstraintRow]:
    """Input-limit rows for the configured shape (empty for ``limit_shape="none"``)."""
    # The rows depend on the (frozen, hashable) config only: build them once per config.
    return list(_limit_rows_cached(config))


@functools.lru_cache(maxsize=32)
def _limit_rows_cached(config: FilterConfig) -> tuple[ConstraintRow, ...]:
    return tuple(_build_limit_rows(config))


def _build_limit_rows(config: FilterConfig) -> list[ConstraintRow]:
    if config.limit_shape == "none":
        return []
    rows: list[ConstraintRow] = []
    v = config.v_xy_max_mps
    if config.limit_shape == "norm":
        sides = config.polygon_sides
        # Edge normals offset by π/N put the vertices (on the circle) at multiples of 2π/N.
        b = v * math.cos(math.pi / sides)
        for k in range(sides):
            theta = 2.0 * math.pi * k / sides + math.pi / sides
            a = np.array([math.cos(theta), math.sin(theta), 0.0])
            rows.append(ConstraintRow(f"limit:xy:{k}", a, b, "limit"))
    else:
        for label, a in (
            ("north", (1.0, 0.0, 0.0)),
            ("south", (-1.0, 0.0, 0.0)),
            ("east", (0.0, 1.0, 0.0)),
            ("west", (0.0, -1.0, 0.0)),
        ):
            rows.append(ConstraintRow(f"limit:xy:{label}", np.array(a), v, "limit"))
    up, dn = config.v_z_up_max_mps, config.v_z_dn_max_mps
    rows.append(ConstraintRow("limit:z_up", np.array([0.0, 0.0, -1.0]), up, "limit"))
    rows.append(ConstraintRow("limit:z_dn", np.array([0.0, 0.0, 1.0]), dn, "limit"))
    return rows


def constraint_rows(config: FilterConfig, inputs: FilterInputs) -> list[ConstraintRow]:
    """All rows ``a·u ≤ b`` (barrier rows first, then input limits). Pure."""
    return barrier_rows(config, inputs) + limit_rows(config)


def _stack(rows: Sequence[ConstraintRow]) -> tuple[np.ndarray, np.ndarray]:
    G = np.asfortranarray(np.array([r.a for r in rows], dtype=float).reshape(len(rows), 3))
    h = np.array([r.b for r in rows], dtype=float)
    return G, h


def _max_violation(rows: Sequence[ConstraintRow], u: np.ndarray) -> float:
    if not rows:
        return 0.0
    G, h = _stack(rows)
    return float(np.max(G @ u - h))


def _polish(G: np.ndarray, h: np.ndarray, u_des: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Snap the interior-point solution onto its active set (exact projection).

    The IPM answer is only eps-accurate (~1e-9 m/s off-axis noise). On a head-on approach that
    noise seeds a real transverse saddle of the radial barrier and the follower drifts sideways,
    so we solve the equality-constrained projection on the active rows and keep it if it is a
    KKT point (feasible, multipliers ≥ 0, close to x); otherwise x is returned unchanged.
    """
    slack = h - G @ x
    active = slack <= 1e-7 * max(1.0, float(np.max(np.abs(h))))
    if not np.any(active):
        return x
    A, b = G[active], h[active]
    try:
        mult, *_ = np.linalg.lstsq(A @ A.T, A @ u_des - b, rcond=None)
    except np.linalg.LinAlgError:
        return x
    u = u_des - A.T @ mult
    ok = (
        bool(np.all(np.isfinite(u)))
        and float(np.max(G @ u - h)) <= 1e-12 * max(1.0, float(np.max(np.abs(h))))
        and bool(np.all(mult >= -1e-9))
        and float(np.max(np.abs(u - x))) <= 1e-5
    )
    return u if ok else x


def _new_solver() -> piqp.DenseSolver:
    solver = piqp.DenseSolver()
    solver.settings.verbose = False
    return solver


class SafetyFilter:
    """Stateful wrapper: one piqp solver, re-used via ``update`` while the row count is fixed."""

    def __init__(self, config: FilterConfig) -> None:
        self._config = config
        self._limit_rows = limit_rows(config)
        self._P = np.asfortranarray(np.eye(3))  # ½uᵀPu + cᵀu with c = −u_des ≡ ½|u − u_des|²
        self._solver: piqp.DenseSolver | None = None
        self._solver_rows = -1
        self.setup_count = 0  # how often the main solver was (re)built; for tests/telemetry
        # robust: the commands sent during the last dead time, one per tick (the plan replays
        # them: they are what the vehicle will still do before a new command acts).
        n_hist = max(1, round(config.dead_time_s / config.tick_s))
        self._history: deque[np.ndarray] = deque(maxlen=n_hist)
        self._last_escape: np.ndarray | None = None

    @property
    def config(self) -> FilterConfig:
        return self._config

    def reset(self) -> None:
        """Forget the solver (next call does a fresh setup)."""
        self._solver = None
        self._solver_rows = -1

    # -- public entry point ---------------------------------------------------------------
    def filter(self, inputs: FilterInputs) -> FilterResult:
        """Return the safe command; never raises."""
        try:
            return self._filter(inputs)
        except Exception:  # a bug or a solver exception must not leave the vehicle unfiltered
            _log.exception("safety filter failed; retreating")
            self.reset()
            try:
                return self._retreat_from_inputs(inputs, FilterStatus.RETREAT_SOLVER_ERROR)
            except Exception:
                _log.exception("retreat computation failed; commanding zero velocity")
                return FilterResult(
                    u_safe_ned_mps=np.zeros(3),
                    h_m=math.nan,
                    status=FilterStatus.RETREAT_SOLVER_ERROR,
                    active_constraints=(),
                    solve_time_us=0.0,
                    solver_iterations=0,
                    cbf_margin_mps=math.nan,
                    barrier_satisfied=False,
                )

    __call__ = filter

    # -- internals ------------------------------------------------------------------------
    def _filter(self, inputs: FilterInputs) -> FilterResult:
        u_des = _vec3(inputs.u_des_ned_mps)
        if self._config.mode == "robust":
            if u_des is None:
                return self._retreat_from_inputs(inputs, FilterStatus.RETREAT_BAD_INPUT)
            try:
                return self._filter_backup(inputs, u_des)
            except ValueError:
                _log.warning("safety filter: non-finite or malformed input; retreating")
                return self._retreat_from_inputs(inputs, FilterStatus.RETREAT_BAD_INPUT)
        try:
            barriers, h_m, coincident = _barrier_rows_detail(self._config, inputs)
        except ValueError:
            barriers = None
        if barriers is None or u_des is None:
            _log.warning("safety filter: non-finite or malformed input; retreating")
            return self._retreat_from_inputs(inputs, FilterStatus.RETREAT_BAD_INPUT)

        rows = barriers + self._limit_rows
        G, h = _stack(rows)
        ok_status = FilterStatus.RETREAT_COINCIDENT if coincident else None
        if np.all(G @ u_des - h <= _UNCHANGED_TOL):
            return self._result(u_des, h_m, ok_status or FilterStatus.UNCHANGED, rows, 0.0, 0, True)

        t0 = time.perf_counter()
        status, x, iters = self._solve(G, h, u_des)
        solve_us = (time.perf_counter() - t0) * 1e6

        if status == piqp.PIQP_SOLVED and x is not None:
            tol = self._config.barrier_tol
            if _max_violation(rows, x) <= tol:
                return self._result(
                    x, h_m, ok_status or FilterStatus.FILTERED, rows, solve_us, iters, True
                )
            _log.warning("piqp reported solved but the solution violates a row; retreating")
            status = piqp.PIQP_NUMERICS

        if status == piqp.PIQP_PRIMAL_INFEASIBLE:
            t1 = time.perf_counter()
            u, ok, it2 = self._min_norm_safe(barriers)
            solve_us += (time.perf_counter() - t1) * 1e6
            if u is not None:
                return self._result(
                    u, h_m, FilterStatus.RETREAT_INFEASIBLE, rows, solve_us, iters + it2, ok
                )
            # No barrier-only solution either: fall through to the plain retreat.
            return self._retreat(
                barriers, h_m, FilterStatus.RETREAT_INFEASIBLE, solve_us, iters + it2
            )

        _log.warning("piqp status %s; retreating", status)
        return self._retreat(barriers, h_m, FilterStatus.RETREAT_SOLVER_ERROR, solve_us, iters)

    # -- robust mode: the backup certificate ------------------------------------------------
    def _filter_backup(self, inputs: FilterInputs, u_des: np.ndarray) -> FilterResult:
        """Robust mode (docs/robust-cbf.md, "Backup certificate"). Keep u_des if, after it,
        a flight along some escape direction stays clear of every vehicle's reachable set for
        ever; else the QP on the certificate's rows linearised at u_des; else the largest step
        from the best certified escape toward u_des; else that escape (uncertified: reported).
        Every returned command's certificate is evaluated exactly, never assumed."""
        c = self._config
        t0 = time.perf_counter()
        pf = _vec3(inputs.follower_position_ned_m)
        vf = _vec3(getattr(inputs, "follower_velocity_ned_mps", None))
        if pf is None or vf is None:
            raise ValueError("robust mode needs finite follower position and velocity")
        others = _others_for_backup(c, inputs)
        r = others[0].position_ned_m - pf
        lam = float(np.linalg.norm(r))
        coincident = lam < c.coincident_tol_m
        n = _COINCIDENT_N_NED.copy() if coincident else r / lam
        h_m = lam - c.d_min_m
        planes = safety_plane_rows(c, pf, vf)
        floor_z = None if c.altitude_floor_m is None else -float(c.altitude_floor_m)
        plan = _Plan(c, pf, vf, self._history)
        dirs = _directions(n)
        if self._last_escape is not None:  # last tick's escape first: usually still good
            dirs = np.vstack([self._last_escape[None], dirs])
        ub = dirs * _max_speed_along(c, dirs)[:, None]
        fixed = planes + self._limit_rows
        iters = 0

        def cert_all(u: np.ndarray) -> np.ndarray:
            cert, _ = backup_certificate(
                c, plan, others, np.tile(u, (ub.shape[0], 1)), ub, floor_z
            )
            return cert.value_m

        def done(
            u: np.ndarray,
            j: int,
            status: FilterStatus,
            value: float,
            rows_t: list[ConstraintRow],
        ) -> FilterResult:
            ok = math.isfinite(value) and value >= 0.0
            self._history.append(np.array(u, dtype=float))
            self._last_escape = dirs[j].copy() if ok else None
            us = (time.perf_counter() - t0) * 1e6
            if coincident and status in (FilterStatus.UNCHANGED, FilterStatus.FILTERED):
                status = FilterStatus.RETREAT_COINCIDENT
            res = self._result(u, h_m, status, rows_t + fixed, us, iters, ok)
            flags: tuple[str, ...] = ()
            if c.geofence_ned_m is not None and ok:
                # The escape is a straight flight: its guarantee ends where it meets the fence.
                _, det = backup_certificate(
                    c, plan, others, u[None], ub[j][None], floor_z, detail=True
                )
                assert det is not None
                lo, hi = (np.asarray(x, dtype=float) for x in c.geofence_ned_m)
                x_end = det[0][0, -1]
                if np.any(x_end < lo) or np.any(x_end > hi):
                    flags = ("backup:leaves_fence",)
            return dataclasses.replace(
                res, certificate_m=value, active_constraints=res.active_constraints + flags
            )

        def try_qp(j: int) -> FilterResult | None:
            """QP on the rows of escape j linearised at u_des; kept if its certificate holds."""
            nonlocal iters
            _, rows_lin = certificate_and_rows(c, plan, others, u_des, ub[j], floor_z)
            G, h = _stack(rows_lin + fixed)
            status, x, it = self._solve(G, h, u_des)
            iters += it
            if status != piqp.PIQP_SOLVED or x is None:
                return None
            v_x, rows_x = certificate_and_rows(c, plan, others, x, ub[j], floor_z)
            if v_x >= 0.0:
                return done(x, j, FilterStatus.FILTERED, v_x, rows_x)
            return None

        fixed_ok = _max_violation(fixed, u_des) <= _UNCHANGED_TOL
        if self._last_escape is not None:
            v0, rows0 = certificate_and_rows(c, plan, others, u_des, ub[0], floor_z)
            if v0 >= 0.0 and fixed_ok:
                return done(u_des, 0, FilterStatus.UNCHANGED, v0, rows0)
        v_des = cert_all(u_des)
        j_des = int(np.argmax(v_des))
        if v_des[j_des] >= 0.0 and fixed_ok:
            v, rows_j = certificate_and_rows(c, plan, others, u_des, ub[j_des], floor_z)
            return done(u_des, j_des, FilterStatus.UNCHANGED, v, rows_j)
        if math.isfinite(v_des[j_des]):
            res = try_qp(j_des)
            if res is not None:
                return res
        cert_b, _ = backup_certificate(c, plan, others, ub, ub, floor_z)
        vb = cert_b.value_m
        jb = int(np.argmax(np.where(np.isfinite(vb), vb, -1e9)))
        if jb != j_des and math.isfinite(vb[jb]):
            res = try_qp(jb)
            if res is not None:
                return res
        if not (math.isfinite(vb[jb]) and vb[jb] >= 0.0):
            # No escape is certified from here (outside the certified set): flee along the
            # best one anyway; the result says the barrier is not satisfied.
            v, rows_b = certificate_and_rows(c, plan, others, ub[jb], ub[jb], floor_z)
            return done(ub[jb], jb, FilterStatus.RETREAT_INFEASIBLE, v, rows_b)
        # Largest step from the certified escape toward u_des (bounded into the limits) that
        # keeps it certified: the closed-form interpolation of backup CBFs, by bisection.
        target_u = self._bounded(u_des)
        lo, hi = 0.0, 1.0
        for _ in range(6):
            mid = 0.5 * (lo + hi)
            cand = ub[jb] + mid * (target_u - ub[jb])
            cert_m, _ = backup_certificate(c, plan, others, cand[None], ub[jb][None], floor_z)
            if cert_m.value_m[0] >= 0.0 and _max_violation(planes, cand) <= c.barrier_tol:
                lo = mid
            else:
                hi = mid
        u = ub[jb] + lo * (target_u - ub[jb])
        v, rows_u = certificate_and_rows(c, plan, others, u, ub[jb], floor_z)
        st = FilterStatus.FILTERED if lo > 0.0 else FilterStatus.RETREAT_INFEASIBLE
        return done(u, jb, st, v, rows_u)

    def _solve(
        self, G: np.ndarray, h: np.ndarray, u_des: np.ndarray
    ) -> tuple[object, np.ndarray | None, int]:
        c = -u_des
        if self._solver is None or self._solver_rows != G.shape[0]:
            # piqp 0.7 `update` with a different shape only prints an error and keeps stale
            # data, so the row count is tracked here and a new setup is done on change.
            self._solver = _new_solver()
            self._solver.setup(self._P, c, None, None, G, None, h)
            self._solver_rows = G.shape[0]
            self.setup_count += 1
        else:
            self._solver.update(c=c, G=G, h_u=h)
        status = self._solver.solve()
        result = self._solver.result
        iters = int(result.info.iter)
        if status != piqp.PIQP_SOLVED:
            # Do not update from a solver left in a failed state.
            self.reset()
            return status, None, iters
        x = np.array(result.x, dtype=float).reshape(3)
        if not np.all(np.isfinite(x)):
            self.reset()
            return piqp.PIQP_NUMERICS, None, iters
        return status, _polish(G, h, u_des, x), iters

    def _min_norm_safe(
        self, barriers: Sequence[ConstraintRow]
    ) -> tuple[np.ndarray | None, bool, int]:
        """Slowest command satisfying all barrier rows (limits dropped): min |u|² s.t. a·u ≤ b."""
        if not barriers:
            return np.zeros(3), True, 0
        if len(barriers) == 1:
            row = barriers[0]
            return closed_form_projection(row.a, row.b, np.zeros(3)), True, 0
        G, h = _stack(barriers)
        solver = _new_solver()  # rare path with its own shape; keep the main solver intact
        solver.setup(self._P, np.zeros(3), None, None, G, None, h)
        status = solver.solve()
        iters = int(solver.result.info.iter)
        if status != piqp.PIQP_SOLVED:
            _log.warning("no command satisfies all barrier rows at once (piqp %s)", status)
            return None, False, iters
        x = np.array(solver.result.x, dtype=float).reshape(3)
        if not np.all(np.isfinite(x)):
            return None, False, iters
        return x, _max_violation(barriers, x) <= self._config.barrier_tol, iters

    def _bounded(self, d: np.ndarray) -> np.ndarray:
        """Scale d down (keeping its direction) until it satisfies the input limits."""
        scale = 1.0
        for row in self._limit_rows:
            ad = float(row.a @ d)
            if ad > row.b > 0.0:
                scale = min(scale, row.b / ad)
        return d * scale

    def _retreat(
        self,
        barriers: Sequence[ConstraintRow],
        h_m: float,
        status: FilterStatus,
        solve_us: float,
        iters: int,
    ) -> FilterResult:
        """Retreat along −n of the most critical barrier; final check against all barriers."""
        if barriers:
            worst = min(barriers, key=lambda r: r.b)  # smallest allowed approach speed
            u = self._bounded(-worst.a * self._config.retreat_speed_mps)
        else:
            u = np.zeros(3)
        ok = _max_violation(barriers, u) <= self._config.barrier_tol
        if not ok:
            alt, alt_ok, it2 = self._min_norm_safe(barriers)
            iters += it2
            if alt is not None and alt_ok:
                u, ok = alt, True
        if not ok:
            _log.warning("retreat command violates a barrier row; no safe command exists")
        rows = list(barriers) + self._limit_rows
        return self._result(u, h_m, status, rows, solve_us, iters, ok)

    def _retreat_from_inputs(self, inputs: FilterInputs, status: FilterStatus) -> FilterResult:
        """Retreat using whatever vehicles have finite positions (velocity taken as 0 if bad)."""
        pf = _vec3(inputs.follower_position_ned_m)
        if pf is None:  # own position unknown: no direction is defined
            return self._result(np.zeros(3), math.nan, status, [], 0.0, 0, False)
        others: list[tuple[str, np.ndarray | None, np.ndarray | None, float]] = [
            (
                "target",
                _vec3(inputs.target_position_ned_m),
                _vec3(inputs.target_velocity_ned_mps),
                self._config.d_min_m,
            )
        ]
        for obs in getattr(inputs, "obstacles", ()) or ():
            d_min = self._config.d_min_m if obs.d_min_m is None else obs.d_min_m
            others.append((obs.name, _vec3(obs.position_ned_m), _vec3(obs.velocity_ned_mps), d_min))
        barriers: list[ConstraintRow] = []
        h_m = math.nan
        for name, p, v, d_min in others:
            if p is None:
                continue
            row, h, _ = _barrier_row(
                self._config, name, pf, p, np.zeros(3) if v is None else v, d_min
            )
            barriers.append(row)
            if name == "target":
                h_m = h
        vf = _vec3(getattr(inputs, "follower_velocity_ned_mps", None))
        barriers.extend(safety_plane_rows(self._config, pf, vf))
        return self._retreat(barriers, h_m, status, 0.0, 0)

    def _result(
        self,
        u: np.ndarray,
        h_m: float,
        status: FilterStatus,
        rows: Sequence[ConstraintRow],
        solve_us: float,
        iters: int,
        barrier_ok: bool,
    ) -> FilterResult:
        tol = self._config.active_tol
        # One matrix product for every row's slack (per-row Python was most of a tick).
        if rows:
            G, h = _stack(rows)
            slack = h - G @ np.asarray(u, dtype=float).reshape(3)
        else:
            slack = np.zeros(0)
        active = tuple(r.name for r, s_ in zip(rows, slack, strict=True) if abs(s_) <= tol)
        margins = [float(s_) for r, s_ in zip(rows, slack, strict=True) if r.kind == "barrier"]
        return FilterResult(
            u_safe_ned_mps=np.array(u, dtype=float).reshape(3),
            h_m=float(h_m),
            status=status,
            active_constraints=active,
            solve_time_us=float(solve_us),
            solver_iterations=int(iters),
            cbf_margin_mps=min(margins) if margins else math.nan,
            barrier_satisfied=bool(barrier_ok),
        )
