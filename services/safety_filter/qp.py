"""The QP's numerics: rows stacked for piqp, its solver (warm-started while the row count is
fixed), the snap onto the active set, and the minimum-norm safe point (limits dropped)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import numpy as np
import piqp

from services.safety_filter.filter_types import ConstraintRow

_log = logging.getLogger(__name__)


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


def _stack(rows: Sequence[ConstraintRow]) -> tuple[np.ndarray, np.ndarray]:
    G = np.asfortranarray(np.array([r.a for r in rows], dtype=float).reshape(len(rows), 3))
    h = np.array([r.b for r in rows], dtype=float)
    return G, h


def _violation_of(rows: Sequence[ConstraintRow]) -> Callable[[np.ndarray], float]:
    """u ↦ max(a·u − b) over ``rows`` (0 for none), with the rows stacked once: for rows
    checked against several commands in a tick."""
    if not rows:
        return lambda u: 0.0
    G, h = _stack(rows)
    return lambda u: float(np.max(G @ u - h))


def _max_violation(rows: Sequence[ConstraintRow], u: np.ndarray) -> float:
    return _violation_of(rows)(u)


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



class QpSolver:
    """min ½|u − u_des|² s.t. G u ≤ h with piqp's dense interior-point solver; the main
    solver is re-used via ``update`` while the row count is fixed."""

    def __init__(self) -> None:
        self.P = np.asfortranarray(np.eye(3))  # ½uᵀPu + cᵀu with c = −u_des ≡ ½|u − u_des|²
        self.solver: piqp.DenseSolver | None = None
        self._solver_rows = -1
        self.setup_count = 0  # how often the main solver was (re)built; for tests/telemetry

    def reset(self) -> None:
        """Forget the solver (next call does a fresh setup)."""
        self.solver = None
        self._solver_rows = -1

    def solve(
        self, G: np.ndarray, h: np.ndarray, u_des: np.ndarray
    ) -> tuple[object, np.ndarray | None, int]:
        """(piqp status, polished solution or None, iterations)."""
        c = -u_des
        if self.solver is None or self._solver_rows != G.shape[0]:
            # piqp 0.7 `update` with a different shape only prints an error and keeps stale
            # data, so the row count is tracked here and a new setup is done on change.
            self.solver = _new_solver()
            self.solver.setup(self.P, c, None, None, G, None, h)
            self._solver_rows = G.shape[0]
            self.setup_count += 1
        else:
            self.solver.update(c=c, G=G, h_u=h)
        status = self.solver.solve()
        result = self.solver.result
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

    def min_norm_safe(
        self, barriers: Sequence[ConstraintRow], barrier_tol: float
    ) -> tuple[np.ndarray | None, bool, int]:
        """Slowest command satisfying all barrier rows (limits dropped): min |u|² s.t. a·u ≤ b."""
        if not barriers:
            return np.zeros(3), True, 0
        if len(barriers) == 1:
            row = barriers[0]
            return closed_form_projection(row.a, row.b, np.zeros(3)), True, 0
        G, h = _stack(barriers)
        solver = _new_solver()  # rare path with its own shape; keep the main solver intact
        solver.setup(self.P, np.zeros(3), None, None, G, None, h)
        status = solver.solve()
        iters = int(solver.result.info.iter)
        if status != piqp.PIQP_SOLVED:
            _log.warning("no command satisfies all barrier rows at once (piqp %s)", status)
            return None, False, iters
        x = np.array(solver.result.x, dtype=float).reshape(3)
        if not np.all(np.isfinite(x)):
            return None, False, iters
        return x, _max_violation(barriers, x) <= barrier_tol, iters
