"""Tests for the pure CBF-QP safety filter core."""

from __future__ import annotations

import math

import numpy as np
import piqp
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from services.safety_filter import cbf, qp
from services.safety_filter.cbf import (
    FilterConfig as _FilterConfig,
)
from services.safety_filter.cbf import (
    FilterInputs,
    FilterStatus,
    Obstacle,
    SafetyFilter,
    closed_form_projection,
    constraint_rows,
    limit_rows,
)

TOL = 1e-6


def FilterConfig(**kw: object) -> _FilterConfig:  # noqa: N802
    """The core's own tests: the paper's row and no altitude floor unless a test says so
    (the shipped defaults are robust with a 2 m floor: services/safety_filter/config.py)."""
    return _FilterConfig(**{"mode": "paper", "altitude_floor_m": None, **kw})  # type: ignore[arg-type]

coord = st.floats(-30.0, 30.0, allow_nan=False, allow_infinity=False)
speed = st.floats(-15.0, 15.0, allow_nan=False, allow_infinity=False)
vec_pos = st.tuples(coord, coord, coord).map(lambda t: np.array(t, dtype=float))
vec_vel = st.tuples(speed, speed, speed).map(lambda t: np.array(t, dtype=float))


def make_inputs(
    pf: np.ndarray | list[float],
    pt: np.ndarray | list[float],
    vt: np.ndarray | list[float],
    u: np.ndarray | list[float],
    obstacles: tuple[Obstacle, ...] = (),
) -> FilterInputs:
    return FilterInputs(
        follower_position_ned_m=np.asarray(pf, dtype=float),
        target_position_ned_m=np.asarray(pt, dtype=float),
        target_velocity_ned_mps=np.asarray(vt, dtype=float),
        u_des_ned_mps=np.asarray(u, dtype=float),
        obstacles=obstacles,
    )


def max_violation(rows: list[cbf.ConstraintRow], u: np.ndarray) -> float:
    return max(float(r.a @ u - r.b) for r in rows)


# -- closed form vs piqp ------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(
    pf=vec_pos,
    pt=vec_pos,
    vt=vec_vel,
    u_des=vec_vel,
    mode=st.sampled_from(["paper", "aware"]),
    alpha=st.floats(0.1, 5.0),
)
def test_piqp_matches_closed_form_single_row(
    pf: np.ndarray, pt: np.ndarray, vt: np.ndarray, u_des: np.ndarray, mode: str, alpha: float
) -> None:
    assume(np.linalg.norm(pt - pf) > 0.1)
    config = FilterConfig(mode=mode, alpha_per_s=alpha, limit_shape="none")  # type: ignore[arg-type]
    inputs = make_inputs(pf, pt, vt, u_des)
    rows = constraint_rows(config, inputs)
    assert [r.name for r in rows] == ["cbf:target"]
    expected = closed_form_projection(rows[0].a, rows[0].b, u_des)
    result = SafetyFilter(config).filter(inputs)
    assert result.status in (FilterStatus.UNCHANGED, FilterStatus.FILTERED)
    np.testing.assert_allclose(result.u_safe_ned_mps, expected, atol=TOL, rtol=0)


def test_closed_form_projection_known_values() -> None:
    a = np.array([2.0, 0.0, 0.0])
    np.testing.assert_array_equal(closed_form_projection(a, 2.0, np.array([0.5, 1, 2])), [0.5, 1, 2])
    np.testing.assert_allclose(closed_form_projection(a, 2.0, np.array([3.0, 1, 2])), [1.0, 1, 2])


# -- every row holds -----------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(
    pf=vec_pos,
    pt=vec_pos,
    vt=st.tuples(*(st.floats(-4.0, 4.0),) * 3).map(np.array),
    u_des=st.tuples(*(st.floats(-40.0, 40.0),) * 3).map(np.array),
    mode=st.sampled_from(["paper", "aware"]),
    shape=st.sampled_from(["norm", "box"]),
    alpha=st.floats(0.1, 3.0),
)
def test_output_satisfies_every_row(
    pf: np.ndarray,
    pt: np.ndarray,
    vt: np.ndarray,
    u_des: np.ndarray,
    mode: str,
    shape: str,
    alpha: float,
) -> None:
    assume(np.linalg.norm(pt - pf) > 0.1)
    config = FilterConfig(mode=mode, alpha_per_s=alpha, limit_shape=shape)  # type: ignore[arg-type]
    inputs = make_inputs(pf, pt, vt, u_des)
    rows = constraint_rows(config, inputs)
    result = SafetyFilter(config).filter(inputs)
    u = result.u_safe_ned_mps
    assert u.shape == (3,)
    assert np.all(np.isfinite(u))
    assert result.barrier_satisfied
    barrier = [r for r in rows if r.kind == "barrier"]
    assert max_violation(barrier, u) <= TOL
    if result.status == FilterStatus.RETREAT_INFEASIBLE:
        # Only allowed when the barrier asks for more than the limits give.
        assert max_violation(rows, u) > TOL
    else:
        assert result.status in (FilterStatus.UNCHANGED, FilterStatus.FILTERED)
        assert max_violation(rows, u) <= TOL
        assert math.hypot(u[0], u[1]) <= config.v_xy_max_mps * (math.sqrt(2) if shape == "box" else 1) + TOL
    assert result.cbf_margin == pytest.approx(min(r.slack(u) for r in barrier))


def test_norm_polygon_is_inscribed() -> None:
    config = FilterConfig(limit_shape="norm", polygon_sides=16)
    rows = [r for r in limit_rows(config) if r.name.startswith("limit:xy")]
    assert len(rows) == 16
    f = SafetyFilter(config)
    far = [1000.0, 1000.0, 0.0]  # barrier inactive
    # Vertices lie on the axes: full speed straight north.
    r = f.filter(make_inputs([0, 0, 0], far, [0, 0, 0], [100.0, 0, 0]))
    np.testing.assert_allclose(r.u_safe_ned_mps, [12.0, 0, 0], atol=TOL)
    # Mid-edge direction: conservative by cos(π/16).
    theta = math.pi / 16
    r = f.filter(make_inputs([0, 0, 0], far, [0, 0, 0], [100 * math.cos(theta), 100 * math.sin(theta), 0]))
    assert np.linalg.norm(r.u_safe_ned_mps) == pytest.approx(12.0 * math.cos(math.pi / 16), abs=TOL)
    # Climb and descent limits (NED: climb is negative z).
    r = f.filter(make_inputs([0, 0, 0], far, [0, 0, 0], [0, 0, -10.0]))
    np.testing.assert_allclose(r.u_safe_ned_mps, [0, 0, -3.0], atol=TOL)
    assert "limit:z_up" in r.active_constraints
    r = f.filter(make_inputs([0, 0, 0], far, [0, 0, 0], [0, 0, 10.0]))
    np.testing.assert_allclose(r.u_safe_ned_mps, [0, 0, 1.5], atol=TOL)


# -- unchanged when safe -------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    direction=st.tuples(*(st.floats(-1, 1),) * 3).map(np.array),
    dist=st.floats(3.5, 50.0),
    u_frac=st.tuples(*(st.floats(-0.7, 0.7),) * 3).map(np.array),
    mode=st.sampled_from(["paper", "aware"]),
)
def test_safe_command_returned_exactly(
    direction: np.ndarray, dist: float, u_frac: np.ndarray, mode: str
) -> None:
    assume(np.linalg.norm(direction) > 0.1)
    n = direction / np.linalg.norm(direction)
    pf = np.array([1.0, -2.0, -10.0])
    pt = pf + dist * n
    # Any command with an approach speed below α h (and inside the limits) is safe.
    u_des = u_frac * np.array([8.0, 8.0, 1.4])
    assume(float(n @ u_des) < 1.0 * (dist - 3.0) - 1e-3)
    config = FilterConfig(mode=mode)  # type: ignore[arg-type]
    result = SafetyFilter(config).filter(make_inputs(pf, pt, [0, 0, 0], u_des))
    assert result.status == FilterStatus.UNCHANGED
    assert np.array_equal(result.u_safe_ned_mps, u_des)  # bit-exact
    assert result.solver_iterations == 0
    assert result.solve_time_us == 0.0


def test_unsafe_command_is_filtered_and_reports_active_row() -> None:
    f = SafetyFilter(FilterConfig(mode="paper"))
    r = f.filter(make_inputs([0, 0, 0], [5, 0, 0], [0, 0, 0], [5.0, 1.0, 0]))
    assert r.status == FilterStatus.FILTERED
    np.testing.assert_allclose(r.u_safe_ned_mps, [2.0, 1.0, 0], atol=TOL)
    assert r.active_constraints == ("cbf:target",)
    assert r.h_m == pytest.approx(2.0)
    assert r.cbf_margin == pytest.approx(0.0, abs=TOL)
    assert r.solver_iterations > 0


# -- approaching target ---------------------------------------------------------------------


def simulate_approach(mode: str, alpha: float, speed_mps: float = 2.5) -> np.ndarray:
    dt = 0.01
    f = SafetyFilter(FilterConfig(mode=mode, alpha_per_s=alpha))  # type: ignore[arg-type]
    pf = np.zeros(3)
    pt = np.array([10.0, 0.0, 0.0])
    vt = np.array([-speed_mps, 0.0, 0.0])  # flies straight at the follower
    dists = []
    for _ in range(int(40.0 / dt)):
        r = f.filter(make_inputs(pf, pt, vt, np.zeros(3)))
        assert not r.status.is_retreat
        pf = pf + dt * r.u_safe_ned_mps
        pt = pt + dt * vt
        dists.append(float(np.linalg.norm(pt - pf)))
    return np.array(dists)


@pytest.mark.parametrize("alpha", [1.0, 2.0])
def test_paper_mode_lets_approaching_target_close_in(alpha: float) -> None:
    d = simulate_approach("paper", alpha)
    assert d[-1] == pytest.approx(3.0 - 2.5 / alpha, abs=1e-3)
    assert d.min() < 3.0 - 0.5


@pytest.mark.parametrize("alpha", [1.0, 2.0])
def test_aware_mode_keeps_d_min(alpha: float) -> None:
    d = simulate_approach("aware", alpha)
    assert d.min() >= 3.0 - 1e-6
    assert d[-1] == pytest.approx(3.0, abs=1e-3)


# -- failures ---------------------------------------------------------------------------------

BAD_CASES = {
    "nan_follower": ([np.nan, 0, 0], [5, 0, 0], [0, 0, 0], [1, 0, 0]),
    "nan_target": ([0, 0, 0], [5, np.nan, 0], [0, 0, 0], [1, 0, 0]),
    "inf_target_velocity": ([0, 0, 0], [5, 0, 0], [np.inf, 0, 0], [1, 0, 0]),
    "nan_u_des": ([0, 0, 0], [2, 0, 0], [0, 0, 0], [np.nan, 0, 0]),
    "wrong_shape": ([0, 0, 0], [2, 0, 0], [0, 0, 0], [1.0, 0.0]),
    "none_u_des": ([0, 0, 0], [2, 0, 0], [0, 0, 0], None),
}


@pytest.mark.parametrize("mode", ["paper", "aware"])
@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_gives_finite_retreat(mode: str, case: str) -> None:
    pf, pt, vt, u = BAD_CASES[case]
    inputs = FilterInputs(
        np.array(pf, dtype=float),
        np.array(pt, dtype=float),
        np.array(vt, dtype=float),
        u if u is None else np.array(u, dtype=float),  # type: ignore[arg-type]
    )
    r = SafetyFilter(FilterConfig(mode=mode)).filter(inputs)  # type: ignore[arg-type]
    assert r.status == FilterStatus.RETREAT_BAD_INPUT
    assert r.u_safe_ned_mps.shape == (3,)
    assert np.all(np.isfinite(r.u_safe_ned_mps))
    if case in ("nan_u_des", "wrong_shape", "none_u_des"):
        # Geometry is fine: retreat along −n (target is north, so south) at retreat speed.
        np.testing.assert_allclose(r.u_safe_ned_mps, [-2.0, 0, 0], atol=TOL)
        assert r.barrier_satisfied
    if case == "nan_follower":
        np.testing.assert_array_equal(r.u_safe_ned_mps, [0, 0, 0])


@pytest.mark.parametrize("mode", ["paper", "aware"])
def test_coincident_vehicles_climb(mode: str) -> None:
    p = np.array([3.0, 4.0, -10.0])
    r = SafetyFilter(FilterConfig(mode=mode)).filter(  # type: ignore[arg-type]
        make_inputs(p, p.copy(), [0, 0, 0], [1.0, 0, 0])
    )
    assert r.status == FilterStatus.RETREAT_COINCIDENT
    assert np.all(np.isfinite(r.u_safe_ned_mps))
    assert r.u_safe_ned_mps[2] < -1.0  # climbing (NED z down)
    assert r.barrier_satisfied


def test_target_faster_than_limits_is_infeasible_but_safe() -> None:
    config = FilterConfig(mode="aware")
    inputs = make_inputs([0, 0, 0], [4, 0, 0], [-20.0, 0, 0], [4.0, 0, 0])
    r = SafetyFilter(config).filter(inputs)
    assert r.status == FilterStatus.RETREAT_INFEASIBLE
    assert r.barrier_satisfied
    assert np.all(np.isfinite(r.u_safe_ned_mps))
    # Safety wins over the limits: the slowest safe retreat, beyond v_xy_max.
    np.testing.assert_allclose(r.u_safe_ned_mps, [-19.0, 0, 0], atol=TOL)


def test_pinched_between_two_vehicles_reports_unsatisfiable() -> None:
    config = FilterConfig(mode="aware")
    obs = Obstacle(np.array([-1.0, 0, 0]), np.array([5.0, 0, 0]), name="chaser")
    inputs = make_inputs([0, 0, 0], [1, 0, 0], [-5.0, 0, 0], [0, 0, 0], (obs,))
    r = SafetyFilter(config).filter(inputs)
    assert r.status.is_retreat
    assert np.all(np.isfinite(r.u_safe_ned_mps))
    assert not r.barrier_satisfied


class _FailingSolver:
    """Stands in for piqp.DenseSolver: either raises or reports a numerics failure."""

    def __init__(self, raise_exc: bool) -> None:
        self.raise_exc = raise_exc
        self.settings = piqp.DenseSolver().settings

    def setup(self, *args: object, **kwargs: object) -> None:
        if self.raise_exc:
            raise RuntimeError("boom")

    def update(self, *args: object, **kwargs: object) -> None:
        pass

    def solve(self) -> object:
        return piqp.PIQP_NUMERICS

    @property
    def result(self) -> object:
        return piqp.DenseSolver().result


@pytest.mark.parametrize("raise_exc", [True, False])
def test_solver_failure_retreats(monkeypatch: pytest.MonkeyPatch, raise_exc: bool) -> None:
    monkeypatch.setattr(qp, "_new_solver", lambda: _FailingSolver(raise_exc))
    f = SafetyFilter(FilterConfig(mode="paper"))
    r = f.filter(make_inputs([0, 0, 0], [0, 4, 0], [0, 0, 0], [0, 8.0, 0]))
    assert r.status == FilterStatus.RETREAT_SOLVER_ERROR
    np.testing.assert_allclose(r.u_safe_ned_mps, [0, -2.0, 0], atol=TOL)  # −n, target is east
    assert r.barrier_satisfied


def test_a_failure_repeating_every_tick_logs_its_traceback_once_a_period(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(qp, "_new_solver", lambda: _FailingSolver(True))
    f = SafetyFilter(FilterConfig(mode="paper"))
    inputs = make_inputs([0, 0, 0], [0, 4, 0], [0, 0, 0], [0, 8.0, 0])
    with caplog.at_level("ERROR", logger="services.safety_filter.cbf"):
        results = [f.filter(inputs) for _ in range(50)]
    assert all(r.status == FilterStatus.RETREAT_SOLVER_ERROR for r in results)  # each retreats
    failures = [r for r in caplog.records if r.getMessage().startswith("safety filter failed")]
    assert len(failures) == 1 and failures[0].exc_info is not None
    # A period later the next one is logged, saying how many were not.
    f._failure_log = {k: (-math.inf, n) for k, (_, n) in f._failure_log.items()}
    with caplog.at_level("ERROR", logger="services.safety_filter.cbf"):
        f.filter(inputs)
    assert caplog.records[-1].getMessage().endswith("(49 more since the last report)")


# -- warm start ---------------------------------------------------------------------------------


def test_warm_started_solver_matches_fresh() -> None:
    rng = np.random.default_rng(7)
    config = FilterConfig(mode="aware")
    warm = SafetyFilter(config)
    n_checked = 0
    for k in range(300):
        pf = rng.uniform(-10, 10, 3)
        pt = pf + rng.uniform(-6, 6, 3)
        obstacles: tuple[Obstacle, ...] = ()
        if k >= 200:  # row count changes: forces one re-setup
            obstacles = (Obstacle(pf + rng.uniform(-6, 6, 3), rng.uniform(-2, 2, 3), name="o1"),)
        inputs = make_inputs(pf, pt, rng.uniform(-3, 3, 3), rng.uniform(-15, 15, 3), obstacles)
        a = warm.filter(inputs)
        b = SafetyFilter(config).filter(inputs)
        assert a.status == b.status
        np.testing.assert_allclose(a.u_safe_ned_mps, b.u_safe_ned_mps, atol=TOL)
        n_checked += a.status == FilterStatus.FILTERED
    assert n_checked > 50
    assert warm.setup_count == 2  # update() re-used the solver whenever the shape was unchanged


def test_obstacle_rows_are_respected() -> None:
    config = FilterConfig(mode="aware")
    obs = Obstacle(np.array([0.0, 4.0, 0]), np.array([0.0, -1.0, 0]), name="intruder")
    inputs = make_inputs([0, 0, 0], [6, 0, 0], [0, 0, 0], [6.0, 6.0, 0], (obs,))
    rows = constraint_rows(config, inputs)
    assert [r.name for r in rows if r.kind == "barrier"] == ["cbf:target", "cbf:intruder"]
    r = SafetyFilter(config).filter(inputs)
    assert r.status == FilterStatus.FILTERED
    assert max_violation(rows, r.u_safe_ned_mps) <= TOL
    assert "cbf:intruder" in r.active_constraints


# -- config --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "quoted"),
    [
        ({"mode": "robustish"}, "'robustish'"),
        ({"alpha_per_s": -1.0}, "-1.0"),
        ({"d_min_m": float("nan")}, "nan"),
        ({"v_xy_max_mps": 0.0}, "0.0"),
        ({"limit_shape": "circle"}, "'circle'"),
        ({"polygon_sides": 2}, "2"),
        ({"retreat_speed_mps": -0.5}, "-0.5"),
    ],
)
def test_config_validation_quotes_bad_value(kwargs: dict[str, object], quoted: str) -> None:
    with pytest.raises(ValueError, match=quoted):
        FilterConfig(**kwargs)  # type: ignore[arg-type]
