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

x_f is a closed-form model of PX4's velocity loop (P, I, drag, acceleration saturation). The
core works from u_ref = u_des + the carried part of its last correction (``correction_carry``,
docs/robust-cbf.md "Smoothness"; u_ref = u_des when nothing is carried). If C(u_ref) < 0 the
QP is solved on C's rows linearised at u_ref (one ``cbf:<name>`` per vehicle, kept only if C of
the solution is ≥ 0), else u_des itself if C(u_des) ≥ 0, else the largest step from the best
certified escape toward u_ref is taken; with no certified escape the best one is flown and
the result says ``barrier_satisfied=False``. The altitude floor and the geofence faces are
rows of the braking form for a static plane (A = 0, no covariance); in paper/aware mode they
are ``a·u ≤ α·gap``.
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
import logging
import math
import sys
import time
from collections import deque
from collections.abc import Sequence

import numpy as np
import piqp

# The one configuration (its defaults and validation): services/safety_filter/config.py. The
# core's parts, one role each (re-exported here: callers import the filter from this module):
# filter_types (inputs, rows, result), rows (barrier, plane and limit rows), flight_plan (the
# follower's planned motion), backup (the robust certificate and its numba kernel), qp (piqp).
from services.safety_filter.backup import (
    BackupCertificate,
    _Other,
    _Others,
    _others_for_backup,
    _repeated,
    backup_certificate,
    backup_certificate_reference,
    certificate_and_rows,
)
from services.safety_filter.config import CarryRelease, FilterConfig, FilterMode, LimitShape
from services.safety_filter.filter_types import (
    _COINCIDENT_N_NED,
    ConstraintRow,
    FilterInputs,
    FilterResult,
    FilterStatus,
    Obstacle,
    RowKind,
    _vec3,
)
from services.safety_filter.flight_plan import _escapes, _Plan
from services.safety_filter.qp import (
    QpSolver,
    _max_violation,
    _stack,
    _violation_of,
    closed_form_projection,
)
from services.safety_filter.rows import (
    RobustTerms,
    _barrier_row,
    _barrier_rows_detail,
    barrier_rows,
    constraint_rows,
    floor_z_ned_m,
    limit_rows,
    robust_terms,
    safety_plane_rows,
)

# How often a failure repeating every tick may log its traceback.
FAILURE_LOG_PERIOD_S = 10.0
_log = logging.getLogger(__name__)

# The robust memory's bound (commands): a dead time at 1 kHz with room to spare.
_HISTORY_MAX = 4096

# u_des counts as satisfying a row up to this slack (m/s); far below the 1e-6 check.
_UNCHANGED_TOL = 1e-12

__all__ = [  # the core's public API (its parts' modules hold the rest)
    "BackupCertificate", "ConstraintRow", "FilterConfig", "FilterInputs", "FilterMode",
    "FilterResult", "FilterStatus", "LimitShape", "Obstacle", "QpSolver", "RobustTerms",
    "RowKind", "SafetyFilter", "backup_certificate", "backup_certificate_reference",
    "barrier_rows", "certificate_and_rows", "closed_form_projection", "constraint_rows",
    "limit_rows", "robust_terms", "safety_plane_rows",
]


# A carried correction smaller than this is none: the command is u_des itself (UNCHANGED).
_CARRY_NEGLIGIBLE_MPS = 1e-3
# CarryRelease.STEADY: bisection steps for the share of a tick's release that stays certified
# once flown, after the whole release failed (each step is one plan and one certificate). 1
# (half or nothing): lock-step, the four scenarios, the jumps as with none (hold or release)
# and more of the distance back with an aggressive law (a chase settles 7.38 m from a hovering
# target; 7.79 with none, 7.11 with 3 steps, 6.81 with DECAY); 3 steps gave back a third of the
# smoothing on GPS for 0.05 m and cost 40 % more of a robust run.
_STEADY_RELEASE_STEPS = 1


class SafetyFilter:
    """Stateful wrapper: one piqp solver, re-used via ``update`` while the row count is fixed."""

    def __init__(self, config: FilterConfig) -> None:
        self._config = config
        self._limit_rows = limit_rows(config)
        self._qp = QpSolver()
        # robust: the commands sent during the last dead time with their issue times (the
        # plan replays them: they are what the vehicle will still do before a new command
        # acts), and the one in force before them. Bounded whatever the trigger's rate.
        self._history: deque[tuple[float, np.ndarray]] = deque(maxlen=_HISTORY_MAX)
        # A failure repeating every tick logs its traceback once per FAILURE_LOG_PERIOD_S:
        # per (what failed, exception type), when it was last logged and how many were not.
        self._failure_log: dict[tuple[str, str], tuple[float, int]] = {}
        self._last_escape: np.ndarray | None = None
        # robust: the last command's correction u_safe − u_des and its issue time
        # (config.correction_carry); the stamp −inf carries nothing
        self._last_correction_ned_mps = np.zeros(3)
        self._last_correction_stamp_s = -math.inf

    @property
    def config(self) -> FilterConfig:
        return self._config

    def reset(self) -> None:
        """Forget the solver (next call does a fresh setup)."""
        self._qp.reset()

    @property
    def setup_count(self) -> int:
        """How often the main solver was (re)built; for tests/telemetry."""
        return self._qp.setup_count

    # -- memory: what the core remembers of the vehicle between ticks ---------------------
    def carry_memory_from(self, other: SafetyFilter) -> None:
        """Take over ``other``'s memory (the commands still in flight through the dead time,
        last tick's escape): it is about the vehicle, not the bound or the limits."""
        self._history = deque(other._history, maxlen=_HISTORY_MAX)
        self._last_escape = None if other._last_escape is None else other._last_escape.copy()
        self._last_correction_ned_mps = other._last_correction_ned_mps.copy()
        self._last_correction_stamp_s = other._last_correction_stamp_s

    def record_flown(self, u_ned_mps: np.ndarray | Sequence[float]) -> None:
        """Replace the last recorded command by the one that actually flew (a replay: what
        flew is the recorded command, whatever the replay made of it). No-op while the
        memory is empty (paper/aware keep none)."""
        if self._history:
            self._history[-1] = (self._history[-1][0], np.asarray(u_ned_mps, dtype=float).copy())

    def prefer_escape(self, escape_ned: np.ndarray | Sequence[float] | None) -> None:
        """Try this backup escape first on the next call, as the live core did after the tick
        that certified with it (``FilterResult.escape_ned``): a replay that starts from the
        recorded escape judges a command exactly as the live core did."""
        if escape_ned is None:
            self._last_escape = None
            return
        d = np.asarray(escape_ned, dtype=float).reshape(3)
        norm = float(np.linalg.norm(d))
        if not (np.all(np.isfinite(d)) and abs(norm - 1.0) < 1e-6):
            raise ValueError(f"escape direction must be a unit vector, got {escape_ned!r}")
        self._last_escape = d.copy()  # as recorded, bit for bit (float64 on the wire)

    def _issue_time(self, stamp_s: float | None) -> float:
        """This command's issue time: the caller's stamp, else one period after the last
        (the fixed-rate clock). A stamp before the last command's (a clock step back, a
        restarted caller) starts the memory afresh: the plan cannot place those commands."""
        if stamp_s is None:
            return self._history[-1][0] + self._config.tick_s if self._history else 0.0
        stamp_s = float(stamp_s)
        if not math.isfinite(stamp_s):
            raise ValueError(f"stamp_s must be finite, got {stamp_s!r}")
        if self._history and stamp_s < self._history[-1][0]:
            self._history.clear()
        return stamp_s

    def _remember(self, now_s: float, u_ned_mps: np.ndarray) -> None:
        """Keep this command, and drop those no plan will need again: the next call is later,
        so a command replaced before now − dead time never acts inside its dead time."""
        self._history.append((now_s, np.array(u_ned_mps, dtype=float)))
        window_start_s = now_s - self._config.dead_time_s
        while len(self._history) > 1 and self._history[1][0] <= window_start_s + 1e-9:
            self._history.popleft()

    # -- public entry point ---------------------------------------------------------------
    def filter(self, inputs: FilterInputs) -> FilterResult:
        """Return the safe command; never raises."""
        try:
            return self._filter(inputs)
        except Exception:  # a bug or a solver exception must not leave the vehicle unfiltered
            self._log_failure("safety filter failed; retreating")
            self.reset()
            try:
                return self._retreat_from_inputs(inputs, FilterStatus.RETREAT_SOLVER_ERROR)
            except Exception:
                self._log_failure("retreat computation failed; commanding zero velocity")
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

    def _log_failure(self, what: str) -> None:
        """Inside an ``except``: the traceback of the first failure of each kind, then at most
        one a period, saying how many were not logged (each still retreats, and the status
        counts them)."""
        key = (what, type(sys.exc_info()[1]).__name__)
        now_mono_s = time.monotonic()
        logged_mono_s, unlogged = self._failure_log.get(key, (-math.inf, 0))
        if now_mono_s - logged_mono_s < FAILURE_LOG_PERIOD_S:
            self._failure_log[key] = (logged_mono_s, unlogged + 1)
            return
        self._failure_log[key] = (now_mono_s, 0)
        suffix = f" ({unlogged} more since the last report)" if unlogged else ""
        _log.exception("%s%s", what, suffix)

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
        status, x, iters = self._qp.solve(G, h, u_des)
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
            u, ok, it2 = self._qp.min_norm_safe(barriers, self._config.barrier_tol)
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
        """Robust mode (docs/robust-cbf.md, "Backup certificate"). Keep u_ref (u_des plus the
        carried correction) if, after it, a flight along some escape direction stays clear of
        every vehicle's reachable set for ever; else the QP on the certificate's rows
        linearised at u_ref; else u_des if it is certified; else the largest step from the
        best certified escape toward u_ref; else that escape (uncertified: reported). Every
        returned command's certificate is evaluated exactly, never assumed. With
        CarryRelease.STEADY the carry is released only as far as the released reference is
        certified for a follower already flying it (this picks u_ref, nothing else)."""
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
        floor_z = floor_z_ned_m(c, pf)
        now_s = self._issue_time(inputs.stamp_s)
        plan = _Plan(c, pf, vf, [u for _, u in self._history], [t for t, _ in self._history],
                     now_s)
        # last tick's escape first: usually still good
        dirs, ub = _escapes(c, n, self._last_escape)
        fixed = planes + self._limit_rows
        iters = 0
        u_ref, carrying, u_held = self._reference(now_s, u_des, pf, others)
        carry_held = False
        if carrying and c.carry_release is CarryRelease.STEADY and not self._steady_certified(
            u_ref, pf, others, ub, floor_z
        ):
            # Release only as much as stays certified once flown: the largest share of this
            # tick's release (bisection; the held reference itself is the fallback).
            lo, hi = 0.0, 1.0
            for _ in range(_STEADY_RELEASE_STEPS):
                mid = 0.5 * (lo + hi)
                if self._steady_certified(u_held + mid * (u_ref - u_held), pf, others, ub,
                                          floor_z):
                    lo = mid
                else:
                    hi = mid
            u_ref, carry_held = u_held + lo * (u_ref - u_held), True
        kept = FilterStatus.FILTERED if carrying else FilterStatus.UNCHANGED

        def cert_all(u: np.ndarray) -> np.ndarray:
            cert, _ = backup_certificate(c, plan, others, _repeated(u, ub.shape[0]), ub, floor_z)
            return cert.value_m

        def done(
            u: np.ndarray,
            j: int,
            status: FilterStatus,
            value: float,
            rows_t: list[ConstraintRow],
        ) -> FilterResult:
            ok = math.isfinite(value) and value >= 0.0
            self._remember(now_s, u)
            self._last_correction_ned_mps = u - u_des
            self._last_correction_stamp_s = now_s
            self._last_escape = dirs[j].copy() if ok else None
            us = (time.perf_counter() - t0) * 1e6
            if coincident and status in (FilterStatus.UNCHANGED, FilterStatus.FILTERED):
                status = FilterStatus.RETREAT_COINCIDENT
            res = self._result(u, h_m, status, rows_t + fixed, us, iters, ok)
            flags: tuple[str, ...] = ()
            if carry_held and status is not FilterStatus.UNCHANGED:  # not the u_des fallback
                flags += ("carry:held",)
            if c.geofence_ned_m is not None and ok:
                # The escape is a straight flight: its guarantee ends where it meets the fence.
                _, det = backup_certificate(
                    c, plan, others, u[None], ub[j][None], floor_z, detail=True
                )
                assert det is not None
                lo, hi = (np.asarray(x, dtype=float) for x in c.geofence_ned_m)
                x_end = det[0][0, -1]
                if np.any(x_end < lo) or np.any(x_end > hi):
                    flags += ("backup:leaves_fence",)
            return dataclasses.replace(
                res,
                certificate_m=value,
                escape_ned=self._last_escape.copy() if ok else None,
                active_constraints=res.active_constraints + flags,
            )

        def try_qp(j: int) -> FilterResult | None:
            """QP on the rows of escape j linearised at u_ref; kept if its certificate holds."""
            nonlocal iters
            _, rows_lin = certificate_and_rows(c, plan, others, u_ref, ub[j], floor_z)
            G, h = _stack(rows_lin + fixed)
            status, x, it = self._qp.solve(G, h, u_ref)
            iters += it
            if status != piqp.PIQP_SOLVED or x is None:
                return None
            v_x, rows_x = certificate_and_rows(c, plan, others, x, ub[j], floor_z)
            if v_x >= 0.0:
                return done(x, j, FilterStatus.FILTERED, v_x, rows_x)
            return None

        fixed_violation, planes_violation = _violation_of(fixed), _violation_of(planes)
        fixed_ok = fixed_violation(u_ref) <= _UNCHANGED_TOL
        if self._last_escape is not None:
            v0, rows0 = certificate_and_rows(c, plan, others, u_ref, ub[0], floor_z)
            if v0 >= 0.0 and fixed_ok:
                return done(u_ref, 0, kept, v0, rows0)
        v_des = cert_all(u_ref)
        j_des = int(np.argmax(v_des))
        if v_des[j_des] >= 0.0 and fixed_ok:
            v, rows_j = certificate_and_rows(c, plan, others, u_ref, ub[j_des], floor_z)
            return done(u_ref, j_des, kept, v, rows_j)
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
        if carrying and fixed_violation(u_des) <= _UNCHANGED_TOL:
            # the carried correction pushed u_ref out of what can be certified near it, but
            # u_des itself may be certified: never fall back further than u_des needs
            v_own = cert_all(u_des)
            j_own = int(np.argmax(v_own))
            if v_own[j_own] >= 0.0:
                v, rows_o = certificate_and_rows(c, plan, others, u_des, ub[j_own], floor_z)
                return done(u_des, j_own, FilterStatus.UNCHANGED, v, rows_o)
        if not (math.isfinite(vb[jb]) and vb[jb] >= 0.0):
            # No escape is certified from here (outside the certified set): flee along the
            # best one anyway; the result says the barrier is not satisfied.
            v, rows_b = certificate_and_rows(c, plan, others, ub[jb], ub[jb], floor_z)
            return done(ub[jb], jb, FilterStatus.RETREAT_INFEASIBLE, v, rows_b)
        # Largest step from the certified escape toward u_ref (bounded into the limits) that
        # keeps it certified: the closed-form interpolation of backup CBFs, by bisection.
        target_u = self._bounded(u_ref)
        lo, hi = 0.0, 1.0
        for _ in range(6):
            mid = 0.5 * (lo + hi)
            cand = ub[jb] + mid * (target_u - ub[jb])
            cert_m, _ = backup_certificate(c, plan, others, cand[None], ub[jb][None], floor_z)
            if cert_m.value_m[0] >= 0.0 and planes_violation(cand) <= c.barrier_tol:
                lo = mid
            else:
                hi = mid
        u = ub[jb] + lo * (target_u - ub[jb])
        v, rows_u = certificate_and_rows(c, plan, others, u, ub[jb], floor_z)
        st = FilterStatus.FILTERED if lo > 0.0 else FilterStatus.RETREAT_INFEASIBLE
        return done(u, jb, st, v, rows_u)

    def _reference(
        self, now_s: float, u_des: np.ndarray, pf: np.ndarray, others: Sequence[_Other],
    ) -> tuple[np.ndarray, bool, np.ndarray]:
        """(u_ref, whether anything is carried, u_held): u_des plus the carried share of the
        last correction, decaying as β per filter period since it was issued (so irregular
        track-triggered ticks carry the same per second); u_held carries all of it (no
        release, for CarryRelease.STEADY). Only the part of it that points away from every
        vehicle in ``others`` (seen from the follower at ``pf``) is carried: the alternation it
        damps is along −n, and a correction made for another geometry (a track that jumped, a
        target that passed overhead) must not steer toward one."""
        beta = self._config.correction_carry
        if beta <= 0.0 or now_s < self._last_correction_stamp_s:  # off, or a clock step back
            return u_des, False, u_des
        periods = (now_s - self._last_correction_stamp_s) / self._config.tick_s  # inf: none yet
        # the away part scales with the correction: take it once, release a share of it
        held_ned_mps = self._away_part(self._last_correction_ned_mps, pf, others)
        carried_ned_mps = beta**periods * held_ned_mps
        if float(np.max(np.abs(carried_ned_mps))) < _CARRY_NEGLIGIBLE_MPS:
            return u_des, False, u_des
        return u_des + carried_ned_mps, True, u_des + held_ned_mps

    def _away_part(
        self, d_ned_mps: np.ndarray, pf: np.ndarray, others: Sequence[_Other]
    ) -> np.ndarray:
        """``d`` less its part toward each vehicle in turn (seen from the follower at pf)."""
        for other in others:
            gap = other.position_ned_m - pf
            norm = float(np.linalg.norm(gap))
            if norm > self._config.coincident_tol_m:
                n = gap / norm
                toward_mps = float(n @ d_ned_mps)
                if toward_mps > 0.0:
                    d_ned_mps = d_ned_mps - toward_mps * n
        return d_ned_mps

    def _steady_certified(
        self, u_ref: np.ndarray, pf: np.ndarray, others: _Others, ub: np.ndarray,
        floor_z: float | None,
    ) -> bool:
        """Whether ``u_ref`` (bounded into the limits, clamped as PX4 does) is certified, with
        some escape of ``ub``, for a follower at pf already flying it: its velocity and every
        command in flight equal to it. It only chooses the reference (CarryRelease.STEADY);
        what the core returns is certified on the true state as always."""
        c = self._config
        u = self._bounded(u_ref)  # the plan and the kernel clamp it as PX4 would
        plan = _Plan.steady(c, pf, u)
        # the first escape (last tick's, when it had one) usually certifies: try it alone
        first, _ = backup_certificate(c, plan, others, u[None], ub[:1], floor_z)
        if first.value_m[0] >= 0.0:
            return True
        cert, _ = backup_certificate(c, plan, others, _repeated(u, ub.shape[0] - 1), ub[1:],
                                     floor_z)
        return bool(np.max(cert.value_m) >= 0.0)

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
            alt, alt_ok, it2 = self._qp.min_norm_safe(barriers, self._config.barrier_tol)
            iters += it2
            if alt is not None and alt_ok:
                u, ok = alt, True
        if not ok:
            _log.warning("retreat command violates a barrier row; no safe command exists")
        rows = list(barriers) + self._limit_rows
        return self._result(u, h_m, status, rows, solve_us, iters, ok)

    def _retreat_from_inputs(self, inputs: FilterInputs, status: FilterStatus) -> FilterResult:
        """Retreat using whatever vehicles have finite positions (velocity taken as 0 if bad)."""
        self._last_correction_stamp_s = -math.inf  # a retreat flew: carry nothing from before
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
