"""The follower's planned motion for the robust backup certificate (docs/robust-cbf.md).

A closed-form model of PX4's velocity loop (P, I, drag, acceleration saturation, setpoint
clamp), the τ grid it is evaluated on, the escape directions tried, and ``_Plan``: the
commands still in flight through the dead time, then the candidate for one hold, then the
escape. The compiled certificate (``backup.py``) evaluates the same closed forms."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from services.safety_filter.config import FilterConfig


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


def _geometry_directions(n_ned: np.ndarray) -> np.ndarray:
    """The directions the geometry suggests: −n, level −n, level ⊥ n."""
    extra = [-n_ned]
    nxy = np.array([n_ned[0], n_ned[1], 0.0])
    if float(np.linalg.norm(nxy)) > 1e-3:
        nxy /= np.linalg.norm(nxy)
        extra += [-nxy, np.array([-nxy[1], nxy[0], 0.0]), np.array([nxy[1], -nxy[0], 0.0])]
    return np.array(extra)


def _directions(n_ned: np.ndarray) -> np.ndarray:
    """Fixed directions plus the ones the geometry suggests: −n, level −n, level ⊥ n."""
    return np.vstack([_fixed_directions(), _geometry_directions(n_ned)])


@functools.lru_cache(maxsize=8)
def _fixed_escapes(config: FilterConfig) -> np.ndarray:
    """The fixed directions' backup commands (w·e at the largest w inside the limits)."""
    dirs = _fixed_directions()
    return dirs * _max_speed_along(config, dirs)[:, None]


def _escapes(
    config: FilterConfig, n_ned: np.ndarray, first: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The escape directions tried this tick (``first``, if given, then :func:`_directions`)
    and their backup commands; the fixed ones' commands computed once per configuration."""
    geo = _geometry_directions(n_ned)
    head = geo if first is None else np.vstack([first[None], geo])
    u_head = head * _max_speed_along(config, head)[:, None]
    k = 0 if first is None else 1  # `first` goes before the fixed directions, geo after
    dirs = np.vstack([head[:k], _fixed_directions(), head[k:]])
    ub = np.vstack([u_head[:k], _fixed_escapes(config), u_head[k:]])
    return dirs, ub


_SHAPE_NORM, _SHAPE_BOX, _SHAPE_ROUND = 0, 1, 2


def _max_speed_along(config: FilterConfig, e: np.ndarray) -> np.ndarray:
    """Largest w with w·e inside the input limits (the backup command is w·e), shape (E,)."""
    if config.limit_shape == "norm":
        shape, vxy = _SHAPE_NORM, config.v_xy_max_mps * math.cos(math.pi / config.polygon_sides)
    elif config.limit_shape == "box":
        shape, vxy = _SHAPE_BOX, config.v_xy_max_mps
    else:
        shape, vxy = _SHAPE_ROUND, config.v_xy_max_mps
    return _max_speed_kernel(
        np.ascontiguousarray(e, dtype=float), shape, float(vxy), float(config.v_z_dn_max_mps),
        float(config.v_z_up_max_mps), float(config.backup_speed_xy_mps),
    )


@njit(cache=True, nogil=True)
def _max_speed_kernel(e, shape, vxy, vdn, vup, cap):  # pragma: no cover - compiled
    """Per direction: the xy limit (polygon, box or circle), the z limits and the backup's
    level speed cap, whichever binds first (inf where a limit does not apply)."""
    out = np.empty(e.shape[0])
    for i in range(e.shape[0]):
        exy = np.hypot(e[i, 0], e[i, 1])
        if shape == _SHAPE_BOX:
            m = max(abs(e[i, 0]), abs(e[i, 1]))
            w_xy = vxy / m if m > 1e-9 else math.inf
        else:
            w_xy = vxy / exy if exy > 1e-9 else math.inf
        ez = e[i, 2]
        if ez > 1e-9:
            w_z = vdn / ez
        elif ez < -1e-9:
            w_z = vup / -ez
        else:
            w_z = math.inf
        w_cap = cap / exy if exy > 1e-9 else math.inf
        out[i] = min(min(w_xy, w_cap), w_z)
    return out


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
    thrust = demand * (a_s / np.maximum(dn, 1e-12))  # v̇ = thrust − c_d v
    cdp = max(cd, 1e-9)
    # Written without thrust/c_d (the terminal speed): that form cancels catastrophically as
    # the drag goes to 0 (with c_d 1e-7 it was off by metres).
    dec = -np.expm1(-cdp * ts) / cdp  # ∫₀ᵗˢ e^{−c_d s} ds
    x1 = x0 + v0 * dec + thrust * ((ts - dec) / cdp)
    v1 = v0 * np.exp(-cdp * ts) + thrust * dec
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


@njit(cache=True, nogil=True)
def _dead_time_kernel(
    s0, cmds, lengths_s, inside_s, a, s1, s2, cd
):  # pragma: no cover - compiled
    """The linear loop of :func:`_flow_linear` through the dead time's segments, per axis:
    positions at the grid points ``inside_s`` (each from its segment's start, in closed form)
    and the state (x, v, I) at the end. Segment k holds ``cmds[k]`` over ``lengths_s[k]``."""
    L = lengths_s.shape[0]
    M = inside_s.shape[0]
    x_hist = np.empty((M, 3))
    end = np.empty((3, 3))
    for ax in range(3):
        x, v, i = s0[ax, 0], s0[ax, 1], s0[ax, 2]
        aa, r1, r2 = a[ax], s1[ax], s2[ax]
        t_start = 0.0
        m = 0
        for k in range(L):
            u = cmds[k, ax]
            t_end = t_start + lengths_s[k]
            zv = v - u
            zi = i - cd * u
            c1 = ((aa + r2) * zv - zi) / (r2 - r1)
            c2 = (zi - (aa + r1) * zv) / (r2 - r1)
            while m < M and (inside_s[m] < t_end or k == L - 1):
                dt = inside_s[m] - t_start
                x_hist[m, ax] = (x + u * dt + c1 * (math.exp(r1 * dt) - 1.0) / r1
                                 + c2 * (math.exp(r2 * dt) - 1.0) / r2)
                m += 1
            dt = lengths_s[k]
            e1 = math.exp(r1 * dt)
            e2 = math.exp(r2 * dt)
            x = x + u * dt + c1 * (e1 - 1.0) / r1 + c2 * (e2 - 1.0) / r2
            v = u + c1 * e1 + c2 * e2
            i = cd * u + c1 * (aa + r1) * e1 + c2 * (aa + r2) * e2
            t_start = t_end
        end[ax, 0], end[ax, 1], end[ax, 2] = x, v, i
    return x_hist, end


def dead_time_segments(
    config: FilterConfig,
    v_f: np.ndarray,
    history_ned_mps: Sequence[np.ndarray],
    issued_s: Sequence[float] | None,
    now_s: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """What the vehicle flies through the dead time D: commands (n, 3) and how long each acts
    (n,), from τ = 0 (now) to τ = D. A command issued at t acts from t + D, so the one in force
    at τ = 0 is the last issued by now − D (unknown: "it kept v_f") and each later one takes
    over at τ = t − (now − D). Without issue times (``issued_s`` None), one command per period
    1/rate_hz, the last one a period ago: the fixed-rate clock."""
    c = config
    if issued_s is None or now_s is None:
        n_hist = c.dead_time_ticks
        hist = [np.asarray(h, dtype=float) for h in list(history_ned_mps)[-n_hist:]]
        hist = [v_f.copy()] * (n_hist - len(hist)) + hist
        return np.array(hist).reshape(n_hist, 3), np.full(n_hist, c.dead_time_s / n_hist)
    window_start_s = now_s - c.dead_time_s
    in_force = v_f
    cmds: list[np.ndarray] = []
    starts_s: list[float] = []
    for t_s, u in zip(issued_s, history_ned_mps, strict=True):
        if t_s <= window_start_s + 1e-9:
            in_force = u  # already acting at τ = 0
        elif t_s < now_s - 1e-9:  # the command issued now (or "later") is the candidate's
            cmds.append(u)
            starts_s.append(t_s - window_start_s)
    bounds_s = np.array([0.0, *starts_s, c.dead_time_s])
    return np.array([in_force, *cmds], dtype=float).reshape(-1, 3), np.diff(bounds_s)


@dataclass(frozen=True)
class _PlanConstants:
    """What a plan needs that depends only on the configuration (read-only arrays)."""

    taus: np.ndarray
    inside: np.ndarray  # the grid points inside the dead time
    mask_c: np.ndarray  # the grid points in the candidate's hold
    mask_b: np.ndarray  # the grid points in the backup
    phi_h: np.ndarray  # the hold's linear map (see _segment_map)
    gam_h: np.ndarray
    vel_err: float  # the error ball's growth rate (m/s)
    rho: np.ndarray  # the error ball's radius on the grid


@functools.lru_cache(maxsize=8)
def _plan_constants(config: FilterConfig) -> _PlanConstants:
    c = config
    taus = _tau_grid(c)
    t_c, t_b = c.dead_time_s, c.dead_time_s + c.hold_s
    phi_h, gam_h = _segment_map(c, c.hold_s)
    # Error ball: the velocity estimate's error e_f and the loop's unmodelled acceleration
    # δ (a velocity error of δ/a through the loop), not assumed to decay.
    k_fast = float(np.min(_loop_modes(c)[1]))
    vel_err = c.v_follower_err_mps + c.backup_accel_err_mps2 / k_fast
    arrays = dict(
        taus=taus,
        inside=taus[taus < c.dead_time_s - 1e-12],
        mask_c=(taus >= t_c - 1e-12) & (taus < t_b - 1e-12),
        mask_b=taus >= t_b - 1e-12,
        phi_h=phi_h,
        gam_h=gam_h,
        rho=vel_err * taus,
    )
    for a in arrays.values():
        a.flags.writeable = False  # shared by every plan of this configuration
    return _PlanConstants(vel_err=vel_err, **arrays)


class _Plan:
    """The follower's planned motion: history (dead time), candidate (one hold), backup.

    ``history_ned_mps``: the commands sent before this one, oldest first; ``issued_s`` their
    issue times and ``now_s`` this one's (see :func:`dead_time_segments`; None: one per
    period)."""

    def __init__(
        self,
        config: FilterConfig,
        p_f: np.ndarray,
        v_f: np.ndarray,
        history_ned_mps: Sequence[np.ndarray],
        issued_s: Sequence[float] | None = None,
        now_s: float | None = None,
    ) -> None:
        c = config
        k = _plan_constants(c)
        cmds, lengths_s = dead_time_segments(c, v_f, history_ned_mps, issued_s, now_s)
        # PX4's integrator holds the drag of the current speed (its steady state). The dead
        # time and the candidate's hold use the linear loop (closed-form maps), the backup
        # the saturated one: its first command is the large step.
        s0 = np.stack([p_f, v_f, c.follower_drag_per_s * v_f], axis=1).astype(float)  # (3, 3)
        U = _clamp_setpoint(c, cmds)  # (n, axis)
        n_hist = c.dead_time_ticks
        inside = k.inside
        if lengths_s.shape[0] == n_hist and np.all(
            np.abs(lengths_s - c.dead_time_s / n_hist) < 1e-9
        ):
            # One command per period (the fixed-rate clock): the precomputed operator.
            A, B, W = _history_operator(c, n_hist)
            st = np.einsum("aij,aj->ai", A[-1], s0) + np.einsum("jai,ja->ai", B[-1], U)
            x_b = np.einsum("kai,ai->ka", A[:, :, 0, :], s0) + np.einsum(
                "kja,ja->ka", B[:, :, :, 0], U
            )
            x_hist = W @ x_b  # grid points inside the dead time, from the boundaries
        else:
            # Commands at their own times: segment by segment in closed form (compiled: a
            # 120 Hz track gives 36 segments), each grid point inside from its segment's start.
            _, a, s1, s2 = _loop_modes(c)
            x_hist, st = _dead_time_kernel(
                s0, np.ascontiguousarray(U), lengths_s, inside, a, s1, s2,
                float(c.follower_drag_per_s),
            )
        self._set(c, k, x_hist, st)

    def _set(self, config: FilterConfig, k: _PlanConstants, x_hist: np.ndarray,
             st: np.ndarray) -> None:
        """The plan's fields: the configuration's constants, the positions inside the dead
        time and the state (axis, [x, v, I]) when the candidate starts acting."""
        self.config = config
        self.taus = k.taus
        self.t_c = config.dead_time_s  # the candidate starts acting here
        self.t_b = config.dead_time_s + config.hold_s  # the backup starts acting here
        self.x_hist = x_hist
        self.state_c0 = st
        self.x_c0, self.v_c0, self.i_c0 = st[:, 0], st[:, 1], st[:, 2]
        self._phi_h, self._gam_h = k.phi_h, k.gam_h
        self.mask_c, self.mask_b = k.mask_c, k.mask_b
        self.vel_err, self.rho = k.vel_err, k.rho
        # the certificate kernel's per-tick arguments (backup._kernel_args), built on first use
        self._kernel_args: tuple | None = None

    @classmethod
    def steady(cls, config: FilterConfig, p_f: np.ndarray, u: np.ndarray) -> _Plan:
        """The plan of a follower at ``p_f`` already flying ``u`` as PX4 clamps it: its
        velocity and every command in flight equal to that, so the loop sits at its
        equilibrium (v = u, I = c_d·u) and the dead time is a straight line. The same as
        ``_Plan(config, p_f, clamped u, [])`` (a unit test checks it) without its arithmetic."""
        c = config
        k = _plan_constants(c)
        u = _clamp_setpoint(c, u)  # a follower cannot cruise faster than PX4 lets it
        st = np.stack([p_f + c.dead_time_s * u, u, c.follower_drag_per_s * u], axis=1)
        plan = cls.__new__(cls)
        plan._set(c, k, p_f + k.inside[:, None] * u, st)
        return plan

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
