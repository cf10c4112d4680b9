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

Mode ``robust`` (derivation, assumptions and proof sketch: docs/robust-cbf.md). The follower
is not an integrator: PX4's loop gives n·a_f = K n·(u − v_f) + δ (|δ| ≤ δ_max), after a dead
time T_d, with v_f known only to ±e_f; the target accelerates at most A; its estimate has
covariance Σ and age τ_a. With the worst-case closing speed and the estimate's margin

    c̄ = n·(v_f − v_t) + e_f + k_v σ_v,n + A τ_a,    m = k_p σ_p,n + ½ A τ_a²,
    φ(c) = T_d c₊ + c₊²/(2 a_b),    h_r = λ − d_min − m − φ(c̄)

(distance left after the dead time and a braking at a_b), ḣ_r ≥ −γ h_r gives one row linear
in u per vehicle:

    n·u ≤ min( n·v_f + ((γ h_r − c̄)/φ'(c̄) − δ_max − A)/K ,  n·v_t + α (λ − d_min) )

(the second term keeps robust never looser than aware). The altitude floor and the geofence
faces are rows of the same form for a static plane (A = 0, no covariance); in paper/aware
mode they are ``a·u ≤ α·gap``. All of them are kind "barrier" (safety).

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

import functools
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal

import numpy as np
import piqp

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


def _robust_barrier_row(
    config: FilterConfig,
    name: str,
    follower_ned_m: np.ndarray,
    follower_velocity_ned_mps: np.ndarray,
    other_ned_m: np.ndarray,
    other_velocity_ned_mps: np.ndarray,
    covariance: np.ndarray,
    age_s: float,
    d_min_m: float,
) -> tuple[ConstraintRow, float, bool]:
    n, t, coincident = robust_terms(
        config,
        follower_ned_m,
        follower_velocity_ned_mps,
        other_ned_m,
        other_velocity_ned_mps,
        covariance,
        age_s,
        d_min_m,
    )
    b = min(t.b_brake_mps, t.b_aware_mps)
    h = float(np.linalg.norm(other_ned_m - follower_ned_m)) - d_min_m
    return ConstraintRow(name=f"cbf:{name}", a=n, b=b, kind="barrier"), h, coincident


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
        row, h_target, coincident = _robust_barrier_row(
            config,
            "target",
            pf,
            vf,
            pt,
            vt,
            _cov6(getattr(inputs, "target_covariance", None)),
            _age(getattr(inputs, "target_age_s", 0.0)),
            config.d_min_m,
        )
    else:
        row, h_target, coincident = _barrier_row(config, "target", pf, pt, vt, config.d_min_m)
    rows = [row]
    for obs in inputs.obstacles:
        po, vo = _vec3(obs.position_ned_m), _vec3(obs.velocity_ned_mps)
        if po is None or vo is None:
            raise ValueError(f"obstacle {obs.name!r} position/velocity must be finite 3-vectors")
        d_min = config.d_min_m if obs.d_min_m is None else obs.d_min_m
        if robust:
            assert vf is not None
            row, _, c = _robust_barrier_row(
                config,
                obs.name,
                pf,
                vf,
                po,
                vo,
                _cov6(getattr(obs, "covariance", None)),
                _age(getattr(obs, "age_s", 0.0)),
                d_min,
            )
        else:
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
