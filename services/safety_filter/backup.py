"""The robust backup certificate and its numba kernel.

The 3-D robust barrier (docs/robust-cbf.md, "Backup certificate"). A command u is safe when
the plan "the commands already sent during the dead time, then u for one hold, then flee at
full speed along some direction e" keeps the follower's reachable positions at least d_min
from the target's reachable set for all future time. The flight model, the target's reachable
set and the error bounds are closed forms, evaluated on a τ grid for every e at once.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from services.safety_filter.config import FilterConfig
from services.safety_filter.filter_types import ConstraintRow, FilterInputs, _age, _cov6, _vec3
from services.safety_filter.flight_plan import _clamp_setpoint, _loop_modes, _Plan

_GRID_TOL_M = 0.1  # L may dip between grid points by at most this much (see the doc)


@dataclass(frozen=True)
class BackupCertificate:
    """One evaluation of the backup certificate for a set of (candidate, direction) pairs."""

    value_m: np.ndarray  # (P,) min over τ and vehicles of the distance left over d_min
    tau_s: np.ndarray  # (P,) where that minimum is
    vehicle: np.ndarray  # (P,) which vehicle (0 = target) it is for


@dataclass(frozen=True)
class _Other:
    """Another vehicle's estimate as the certificate needs it (all at the tick).

    Its reachable set at τ is convex: the k-sigma ellipsoids of the position and velocity
    estimates (the latter scaled by τ) plus balls for the track's age and the acceleration
    bound. The certificate measures the follower's distance to it with the set's support
    function along the line of sight, ``k_p·√(nᵀΣ_p n) + τ·k_v·√(nᵀΣ_v n) + ...``: a lower
    bound of the true distance for any unit n (docs/robust-cbf.md, "The margins")."""

    name: str
    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    pos_cov_k2_m2: np.ndarray  # (3, 3) k_p²·Σ_p: the position ellipsoid's shape
    vel_cov_k2_m2ps2: np.ndarray  # (3, 3) k_v²·Σ_v
    pos_ksigma_max_m: float  # k_p σ_p in the worst direction (no line of sight)
    vel_ksigma_max_mps: float  # k_v σ_v in the worst direction
    isotropic: bool  # both ellipsoids are balls: σ along n is the largest σ
    age_pos_m: float  # ½ A age²: how far the target may have moved off its prediction
    age_vel_mps: float  # A age
    d_min_m: float

    @property
    def margin_m(self) -> float:
        """The position margin in the worst direction: k_p σ_p,max + ½ A age²."""
        return self.pos_ksigma_max_m + self.age_pos_m

    @property
    def vel_err_mps(self) -> float:
        """The velocity error in the worst direction: k_v σ_v,max + A age."""
        return self.vel_ksigma_max_mps + self.age_vel_mps

    def margin_along_m(self, n_ned: np.ndarray) -> float:
        """The position margin along the unit vector n: k_p √(nᵀΣ_p n) + ½ A age²."""
        return _sigma_along(self.pos_cov_k2_m2, n_ned) + self.age_pos_m


def _largest_sigma(cov: np.ndarray) -> float:
    return math.sqrt(max(0.0, float(np.linalg.eigvalsh(cov)[-1])))


class _Others(tuple[_Other, ...]):
    """The vehicles of one tick (target first), with their arrays packed once for the kernel
    (the certificate is evaluated about ten times a tick on the same estimates)."""

    @functools.cached_property
    def packed(self) -> tuple[np.ndarray, ...]:
        return _pack(self)


def _pack(others: Sequence[_Other]) -> tuple[np.ndarray, ...]:
    V = len(others)
    return (
        np.array([o.position_ned_m for o in others], dtype=float).reshape(V, 3),
        np.array([o.velocity_ned_mps for o in others], dtype=float).reshape(V, 3),
        np.array([o.pos_cov_k2_m2 for o in others], dtype=float).reshape(V, 3, 3),
        np.array([o.vel_cov_k2_m2ps2 for o in others], dtype=float).reshape(V, 3, 3),
        np.array([o.pos_ksigma_max_m for o in others], dtype=float),
        np.array([o.vel_ksigma_max_mps for o in others], dtype=float),
        np.array([o.isotropic for o in others], dtype=np.bool_),
        np.array([o.age_pos_m for o in others], dtype=float),
        np.array([o.age_vel_mps for o in others], dtype=float),
        np.array([o.d_min_m for o in others], dtype=float),
    )


def _sigma_along(cov: np.ndarray, n_ned: np.ndarray) -> float:
    n = np.asarray(n_ned, dtype=float)
    nn = float(n @ n)
    if nn < 1e-18:  # no direction: the worst one
        return _largest_sigma(cov)
    return math.sqrt(max(0.0, float(n @ cov @ n) / nn))


# The certificate's arithmetic compiled (numba, as the vehicle model): the same closed forms
# as ``_flow`` / ``_Plan.positions`` / ``_gap_to_sets`` (a unit test checks they agree), one
# pass per (candidate, escape) pair without temporaries. ``cache=True``: compiled once.
_JIT = njit(cache=True, nogil=True)


@_JIT
def _quad(m, o, x):  # pragma: no cover - compiled
    """xᵀ M[o] x for a symmetric 3x3 M[o]."""
    return (
        x[0] * x[0] * m[o, 0, 0] + x[1] * x[1] * m[o, 1, 1] + x[2] * x[2] * m[o, 2, 2]
        + 2.0 * (x[0] * x[1] * m[o, 0, 1] + x[0] * x[2] * m[o, 0, 2] + x[1] * x[2] * m[o, 1, 2])
    )


@_JIT
def _cert_kernel(
    taus, n_h, x_hist, x_c0, v_c0, state_c0, phi_h, gam_h,
    cands, backs,
    K, a, s1, s2, cd, a_s, a_min, vxy, vup, vdn, t_c, t_b,
    op, ov, opc, ovc, osp, osv, oiso, oap, oav, od,
    acc_t, speed_t, rho, vel_err, grid_tol, floor_z, has_floor,
    want, x_out, l_out, c_out, value, ti_out, veh_out,
):  # pragma: no cover - compiled
    P = cands.shape[0]
    T = taus.shape[0]
    V = op.shape[0]
    # scratch vectors, allocated once per call (not per pair)
    uc, ub, xb, vb, ib = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    dem, x, v_end, cv, ev = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    thrust, x1s, c1s, c2s = np.empty(3), np.empty(3), np.empty(3), np.empty(3)
    for p in range(P):
        for src, dst in ((cands, uc), (backs, ub)):
            dst[0] = src[p, 0]
            dst[1] = src[p, 1]
            dst[2] = src[p, 2]
            sxy = math.sqrt(dst[0] * dst[0] + dst[1] * dst[1])
            if sxy > vxy:
                dst[0] *= vxy / sxy
                dst[1] *= vxy / sxy
            dst[2] = min(max(dst[2], -vup), vdn)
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
        dn = 0.0
        for ax in range(3):
            dem[ax] = K[ax] * (ub[ax] - vb[ax]) + ib[ax]
            dn += dem[ax] * dem[ax]
        dn = math.sqrt(dn)
        t_sat = max(dn - a_s, 0.0) / (a_min * a_s)
        cdp = max(cd, 1e-9)
        for ax in range(3):
            v_end[ax] = 0.0  # set by the escape's last point; 0 (not certified) if never
        best = math.inf
        bt = 0
        bv = 0
        zmax = -math.inf
        # The backup in closed form (as flight_plan._flow: no terminal speed thrust/c_d, which
        # cancels as the drag goes to 0): the saturated phase for ts = min(t, t_sat), then the
        # linear loop for tl = t − ts. Past t_sat everything but exp(s·tl) is the same at every
        # τ, so it is computed once (the same expressions: the values are bit-for-bit those of
        # evaluating them at every τ), and exp(s·tl) once for x and y when their loops agree.
        for ax in range(3):
            thrust[ax] = dem[ax] * (a_s / dn) if dn > 1e-12 else 0.0
            ed = math.exp(-cdp * t_sat)
            dec = -math.expm1(-cdp * t_sat) / cdp
            x1s[ax] = xb[ax] + vb[ax] * dec + thrust[ax] * ((t_sat - dec) / cdp)
            v1 = vb[ax] * ed + thrust[ax] * dec
            zv = v1 - ub[ax]
            zi = ib[ax] - cd * ub[ax]
            d = s2[ax] - s1[ax]
            c1s[ax] = ((a[ax] + s2[ax]) * zv - zi) / d
            c2s[ax] = (zi - (a[ax] + s1[ax]) * zv) / d
        xy_same = s1[0] == s1[1] and s2[0] == s2[1]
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
                if t >= t_sat:  # ts = t_sat, tl = t − t_sat ≥ 0
                    tl = max(t - t_sat, 0.0)
                    e1x = math.exp(s1[0] * tl)
                    e2x = math.exp(s2[0] * tl)
                    for ax in range(3):
                        if ax == 0 or (ax == 1 and xy_same):
                            e1, e2 = e1x, e2x
                        else:
                            e1 = math.exp(s1[ax] * tl)
                            e2 = math.exp(s2[ax] * tl)
                        x[ax] = (x1s[ax] + ub[ax] * tl + c1s[ax] * (e1 - 1.0) / s1[ax]
                                 + c2s[ax] * (e2 - 1.0) / s2[ax])
                        v_end[ax] = ub[ax] + c1s[ax] * e1 + c2s[ax] * e2
                else:  # still saturated: ts = t, tl = 0, exp(s·0) = 1
                    ts = t
                    tl = 0.0
                    em1 = 0.0  # exp(s·0) − 1
                    ed = math.exp(-cdp * ts)
                    dec = -math.expm1(-cdp * ts) / cdp
                    for ax in range(3):
                        x1 = xb[ax] + vb[ax] * dec + thrust[ax] * ((ts - dec) / cdp)
                        v1 = vb[ax] * ed + thrust[ax] * dec
                        zv = v1 - ub[ax]
                        zi = ib[ax] - cd * ub[ax]
                        d = s2[ax] - s1[ax]
                        c1 = ((a[ax] + s2[ax]) * zv - zi) / d
                        c2 = (zi - (a[ax] + s1[ax]) * zv) / d
                        x[ax] = (x1 + ub[ax] * tl + c1 * em1 / s1[ax]
                                 + c2 * em1 / s2[ax])
                        v_end[ax] = ub[ax] + c1 + c2
            if want:
                for ax in range(3):
                    x_out[p, k, ax] = x[ax]
            zmax = max(zmax, x[2])
            for o in range(V):
                # the sets' support functions along the line of sight (σ along n), the
                # largest σ where there is no line of sight
                for ax in range(3):
                    cv[ax] = op[o, ax] + ov[o, ax] * tau - x[ax]
                    ev[ax] = op[o, ax] - x[ax]
                d1 = math.sqrt(cv[0] * cv[0] + cv[1] * cv[1] + cv[2] * cv[2])
                d2 = math.sqrt(ev[0] * ev[0] + ev[1] * ev[1] + ev[2] * ev[2])
                sp1 = osp[o]
                sv1 = osv[o]
                sp2 = osp[o]
                if not oiso[o]:
                    if d1 > 1e-9:
                        sp1 = math.sqrt(max(_quad(opc, o, cv), 0.0)) / d1
                        sv1 = math.sqrt(max(_quad(ovc, o, cv), 0.0)) / d1
                    if d2 > 1e-9:
                        sp2 = math.sqrt(max(_quad(opc, o, ev), 0.0)) / d2
                l1 = d1 - (sp1 + oap[o] + (sv1 + oav[o]) * tau + 0.5 * acc_t * tau * tau)
                l2 = d2 - (sp2 + oap[o] + speed_t * tau)
                use2 = l2 > l1
                gap = (l2 if use2 else l1) - rho[k] - od[o] - grid_tol
                if want:
                    l_out[p, o, k] = gap
                    for ax in range(3):
                        c_out[p, o, k, ax] = op[o, ax] + (0.0 if use2 else ov[o, ax] * tau)
                if gap != gap:  # NaN (an overflowing covariance): never a pass
                    gap = -math.inf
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


@_JIT
def _sym_block(cov):  # pragma: no cover - compiled
    """(Σ+Σᵀ)/2 (halves first: no overflow near the float limit); whether it is diagonal; if
    so its diagonal sorted and the block with negative diagonal entries clipped to 0."""
    sym = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            sym[i, j] = 0.5 * cov[i, j] + 0.5 * cov[j, i]
    diag = sym[0, 1] == 0.0 and sym[0, 2] == 0.0 and sym[1, 2] == 0.0
    w = np.sort(np.array([sym[0, 0], sym[1, 1], sym[2, 2]]))
    out = np.zeros((3, 3))
    for i in range(3):
        d = sym[i, i]
        out[i, i] = d if d >= 0.0 else 0.0  # as np.maximum(d, 0.0)
    return sym, diag, w, out


def _psd(cov: np.ndarray, what: str) -> tuple[np.ndarray, float, bool]:
    """The block with round-off negative eigenvalues clipped to 0, so √(nᵀΣn) is defined for
    every n; its largest σ; whether it is a ball (all σ equal). ValueError if it is not a
    covariance: a clearly negative direction would get no margin at all."""
    # axis-aligned (the tracker's per-axis model): the eigenvalues are the sorted diagonal
    sym, diag, w, out = _sym_block(np.ascontiguousarray(cov, dtype=float))
    if not diag:
        w, q = np.linalg.eigh(sym)
    lo, hi = float(w[0]), float(w[-1])
    if not (math.isfinite(lo) and math.isfinite(float(w[1])) and math.isfinite(hi)):
        raise ValueError(f"{what} covariance has non-finite eigenvalues {w}")
    if lo < -1e-9 * max(1.0, abs(hi)):
        raise ValueError(f"{what} covariance is not positive semi-definite: eigenvalues {w}")
    lo, hi = max(lo, 0.0), max(hi, 0.0)
    if not diag:
        w = np.maximum(w, 0.0)
        out = np.ascontiguousarray((q * w) @ q.T)
    iso = hi - lo <= 1e-12 * hi
    return out, math.sqrt(hi), iso


def _others_for_backup(config: FilterConfig, inputs: FilterInputs) -> _Others:
    """Target first, then obstacles, with their estimates' k-sigma ellipsoids and age terms."""
    a_t = config.a_target_max_mps2

    def one(name: str, p: object, v: object, cov: object, age: object, d: float) -> _Other:
        pp, vv = _vec3(p), _vec3(v)
        if pp is None or vv is None:
            raise ValueError(f"{name} position/velocity must be finite 3-vectors")
        c6 = _cov6(cov)
        a = _age(age)
        kp, kv = config.k_sigma_pos, config.k_sigma_vel
        sp, sp_max, iso_p = _psd(c6[:3, :3], f"{name} position")
        sv, sv_max, iso_v = _psd(c6[3:, 3:], f"{name} velocity")
        return _Other(
            name,
            pp,
            vv,
            kp * kp * sp,
            kv * kv * sv,
            kp * sp_max,
            kv * sv_max,
            iso_p and iso_v,
            0.5 * a_t * a * a,
            a_t * a,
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
    return _Others(others)


def _support(cov: np.ndarray, d: np.ndarray) -> np.ndarray:
    """√(nᵀΣn) for n = d/|d| along the last axis (the largest σ where d = 0)."""
    norm = np.linalg.norm(d, axis=-1)
    q = np.sqrt(np.maximum(np.einsum("...i,ij,...j->...", d, cov, d), 0.0))
    return np.where(norm > 1e-9, q / np.maximum(norm, 1e-9), _largest_sigma(cov))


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
        d1 = c1 - x_f  # (P, T, 3)
        d2 = o.position_ned_m - x_f
        r1 = (
            _support(o.pos_cov_k2_m2, d1) + o.age_pos_m
            + (_support(o.vel_cov_k2_m2ps2, d1) + o.age_vel_mps) * t
            + 0.5 * A * t * t
        )
        r2 = _support(o.pos_cov_k2_m2, d2) + o.age_pos_m + S * t
        l1 = np.linalg.norm(d1, axis=-1) - r1
        l2 = np.linalg.norm(d2, axis=-1) - r2
        use2 = l2 > l1
        Ls.append(np.maximum(l1, l2) - plan.rho - o.d_min_m - _GRID_TOL_M)
        which.append(use2)
        centres.append(np.where(use2[..., None], o.position_ned_m, c1))
    return np.stack(Ls, 1), np.stack(which, 1), np.stack(centres, 1)


def _kernel_args(
    plan: _Plan, others: _Others, floor_z_ned_m: float | None
) -> tuple[tuple, tuple]:
    """The kernel's arguments that do not change within a tick (before and after the
    candidates), built once per (plan, vehicles, floor) from the plan's configuration: the
    certificate is evaluated several times a tick, and building these cost more than a small
    evaluation itself."""
    cached = plan._kernel_args
    if cached is not None and cached[0] is others and cached[1] == floor_z_ned_m:
        return cached[2], cached[3]
    c = plan.config
    K, a, s1, s2 = _loop_modes(c)
    pre = (
        plan.taus, plan.x_hist.shape[0], plan.x_hist,
        np.ascontiguousarray(plan.x_c0), np.ascontiguousarray(plan.v_c0), plan.state_c0,
        plan._phi_h, plan._gam_h,
    )
    post = (
        K, a, s1, s2, float(c.follower_drag_per_s), float(c.follower_accel_max_mps2),
        float(np.min(K)), float(c.v_xy_max_mps), float(c.v_z_up_max_mps),
        float(c.v_z_dn_max_mps), float(plan.t_c), float(plan.t_b),
        *others.packed,
        float(c.a_target_max_mps2), float(c.v_target_max_mps), plan.rho, float(plan.vel_err),
        _GRID_TOL_M, 0.0 if floor_z_ned_m is None else float(floor_z_ned_m),
        floor_z_ned_m is not None,
    )
    plan._kernel_args = (others, floor_z_ned_m, pre, post)
    return pre, post


_NO_DETAIL = (np.empty((1, 1, 3)), np.empty((1, 1, 1)), np.empty((1, 1, 1, 3)))


def _repeated(u: np.ndarray, n: int) -> np.ndarray:
    """(n, 3): the command u in every row (as ``np.tile(u, (n, 1))``, without its overhead)."""
    out = np.empty((n, 3))
    out[:] = u
    return out


def backup_certificate(
    config: FilterConfig,
    plan: _Plan,
    others: _Others,
    u_cand: np.ndarray,
    u_backup: np.ndarray,
    floor_z_ned_m: float | None,
    *,
    detail: bool = False,
) -> tuple[BackupCertificate, tuple[np.ndarray, np.ndarray, np.ndarray] | None]:
    """Certificate value per (candidate, backup) pair; −inf where the backup is not safe for
    ever (too slow to outrun the target, or descending into the altitude floor). ``detail``:
    also the plan's positions (P, T, 3), the gaps L (P, V, T) and the sets' centres."""
    pre, post = _kernel_args(plan, others, floor_z_ned_m)  # the plan's configuration
    P = u_cand.shape[0]
    if detail:
        T = plan.taus.shape[0]
        V = len(others)
        outs = (np.empty((P, T, 3)), np.empty((P, V, T)), np.empty((P, V, T, 3)))
    else:
        outs = _NO_DETAIL  # not written without detail
    value = np.empty(P)
    ti = np.empty(P, dtype=np.int64)
    veh = np.empty(P, dtype=np.int64)
    _cert_kernel(
        *pre,
        np.ascontiguousarray(u_cand, dtype=float), np.ascontiguousarray(u_backup, dtype=float),
        *post,
        detail, *outs, value, ti, veh,
    )
    cert = BackupCertificate(value, plan.taus[ti], veh)
    return cert, (outs if detail else None)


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
    L = np.where(np.isnan(L), -np.inf, L)  # as the kernel: NaN is never a pass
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
_FD_STEP_EYE = _FD_STEP_MPS * np.eye(3)


def certificate_and_rows(
    config: FilterConfig,
    plan: _Plan,
    others: _Others,
    u0: np.ndarray,
    u_backup: np.ndarray,
    floor_z_ned_m: float | None,
) -> tuple[float, list[ConstraintRow]]:
    """The certificate of (u0, backup) and its rows ``cbf:<name>``, one per vehicle: the gap at
    the vehicle's critical τ linearised in u at u0 (``a·u ≤ b``, |a| = 1, slack in m/s of
    command). n̂·(c − x_f(u)) is a lower bound of |c − x_f(u)| for any unit n̂, so a command on
    the rows' side keeps the bound up to the plan's curvature in u; the filter re-checks the
    certificate itself on what it returns. Sensitivity: one finite difference per axis."""
    cands = np.empty((4, 3))
    cands[:] = u0
    cands[1:] += _FD_STEP_EYE
    cert, detail = backup_certificate(
        config, plan, others, cands, _repeated(u_backup, 4), floor_z_ned_m, detail=True
    )
    assert detail is not None
    x_f, L, centres = detail
    rows: list[ConstraintRow] = []
    for k, o in enumerate(others):
        ti = int(np.argmin(L[0, k]))
        x0 = x_f[0, ti]
        gap = centres[0, k, ti] - x0
        n_hat = gap / max(math.sqrt(float(gap @ gap)), 1e-9)
        J = (x_f[1:, ti] - x0) / _FD_STEP_MPS  # row i: ∂x_f/∂u_i
        a = J @ n_hat  # ∂(n̂·x_f)/∂u
        na = math.sqrt(float(a @ a))
        lk = float(L[0, k, ti])
        if na < 1e-3:  # the critical τ is inside the dead time: no command changes it
            d = o.position_ned_m - plan.x_c0
            a, na = d / max(math.sqrt(float(d @ d)), 1e-9), 1e-3
        else:
            a = a / na
        rows.append(ConstraintRow(f"cbf:{o.name}", a, float(a @ u0) + lk / na, "barrier"))
    return float(cert.value_m[0]), rows
