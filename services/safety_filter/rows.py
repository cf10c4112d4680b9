"""The constraint rows ``a·u ≤ b``: barrier rows per vehicle (paper/aware; robust from the
backup certificate), the altitude floor and geofence planes, and the input limits."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.safety_filter.backup import (
    _others_for_backup,
    _repeated,
    backup_certificate,
    certificate_and_rows,
)
from services.safety_filter.config import FilterConfig
from services.safety_filter.filter_types import (
    _COINCIDENT_N_NED,
    ConstraintRow,
    FilterInputs,
    _vec3,
)
from services.safety_filter.flight_plan import _escapes, _Plan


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


# Below the floor (taking off) the backup plan may sag this far under the follower (its own
# vertical velocity when the plan starts); the floor row allows no descent there.
FLOOR_PLAN_SAG_M = 0.2


def floor_z_ned_m(config: FilterConfig, follower_ned_m: np.ndarray) -> float | None:
    """The altitude floor the backup plan keeps, as NED z (None: no floor).

    Above the configured floor it is the floor. Below it, as on the ground before and during
    take-off, it is the follower's own altitude (``FLOOR_PLAN_SAG_M`` lower): every way up
    stays open. (The configured floor above a grounded follower made every plan fail, and the
    filter's retreat a slide along the ground.) No descent is commanded below the floor (its
    row), so this cannot ratchet the floor down.
    """
    if config.altitude_floor_m is None:
        return None
    return max(-float(config.altitude_floor_m), float(follower_ned_m[2]) + FLOOR_PLAN_SAG_M)


def safety_plane_rows(
    config: FilterConfig, follower_ned_m: np.ndarray, follower_velocity_ned_mps: np.ndarray | None
) -> list[ConstraintRow]:
    """Altitude floor and geofence rows (kind "barrier": they are safety, not input shape)."""
    rows: list[ConstraintRow] = []
    pf, vf = follower_ned_m, follower_velocity_ned_mps
    if config.altitude_floor_m is not None:
        # Altitude −z ≥ floor ⇔ gap = −z − floor ≥ 0; moving down (+z) closes it.
        gap = -float(pf[2]) - config.altitude_floor_m
        down = np.array([0.0, 0.0, 1.0])
        if gap < 0.0:
            # Below it (on the ground, taking off): no descent, every way up open. The braking
            # row would demand a climb faster than the limit and make every command infeasible.
            rows.append(ConstraintRow("floor", down, 0.0, "barrier"))
        else:
            rows.append(_wall_row(config, "floor", down, gap, vf))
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
    floor_z = floor_z_ned_m(config, pf)
    plan = _Plan(config, pf, vf, history)
    _, ub = _escapes(config, n)
    cert, _ = backup_certificate(
        config, plan, others, _repeated(u_des, ub.shape[0]), ub, floor_z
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
