"""The robust certificate's margins along the line of sight (docs/robust-cbf.md, "The margins").

The target's reachable set is a sum of k-sigma ellipsoids and balls; the certificate measures
the follower's distance to it with the set's support function along the line of sight,
k·√(nᵀΣn), instead of the largest σ in every direction. These tests check that this is a true
lower bound of the distance (the only thing the proof needs), that the compiled kernel and the
numpy reference agree on anisotropic covariances, and that the certificate sits between the
balls of the smallest and the largest σ.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.safety_filter import backup, flight_plan
from services.safety_filter.cbf import FilterConfig, FilterInputs

pytestmark = pytest.mark.fast

_finite = st.floats(-30.0, 30.0, allow_nan=False, allow_infinity=False)
vec = st.tuples(_finite, _finite, _finite).map(np.array)
vel = st.tuples(*[st.floats(-6.0, 6.0, allow_nan=False)] * 3).map(np.array)
# a covariance: random factor L, Σ = L Lᵀ (any shape and orientation, possibly degenerate)
factor = st.lists(st.floats(-1.5, 1.5, allow_nan=False), min_size=9, max_size=9).map(
    lambda xs: np.array(xs).reshape(3, 3)
)


def _cov6(lp: np.ndarray, lv: np.ndarray) -> np.ndarray:
    c = np.zeros((6, 6))
    c[:3, :3] = lp @ lp.T
    c[3:, 3:] = lv @ lv.T
    return c


def _kernel_and_reference(
    cfg: FilterConfig,
    inputs: FilterInputs,
    history: list[np.ndarray],
    n_ned: np.ndarray,
    floor_z_ned_m: float | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The compiled certificate and the numpy reference of u_des for every escape direction."""
    pf = np.asarray(inputs.follower_position_ned_m, dtype=float)
    vf = np.asarray(inputs.follower_velocity_ned_mps, dtype=float)
    others = backup._others_for_backup(cfg, inputs)
    plan = flight_plan._Plan(cfg, pf, vf, history)
    dirs = flight_plan._directions(n_ned)
    ub = dirs * flight_plan._max_speed_along(cfg, dirs)[:, None]
    cands = np.tile(np.asarray(inputs.u_des_ned_mps, dtype=float), (len(dirs), 1))
    fast, _ = backup.backup_certificate(cfg, plan, others, cands, ub, floor_z_ned_m)
    ref = backup.backup_certificate_reference(cfg, plan, others, cands, ub, floor_z_ned_m)
    return fast.value_m, ref


@settings(max_examples=200, deadline=None)
@given(vec, vec, factor, st.floats(0.5, 4.0))
def test_that_the_support_function_bound_never_exceeds_the_distance_to_the_ellipsoid(
    x: np.ndarray, c: np.ndarray, lp: np.ndarray, k: float
) -> None:
    # Points on the k-sigma ellipsoid's surface are c + k·L·z, |z| = 1; the bound
    # |x − c| − k√(nᵀΣn) (n toward x) must be at most the distance to every one of them.
    cov = lp @ lp.T
    d = x - c
    bound = float(np.linalg.norm(d)) - float(backup._support(k * k * cov, d))
    z = np.random.default_rng(0).normal(size=(2000, 3))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    surface = c + k * z @ lp.T
    assert bound <= float(np.min(np.linalg.norm(surface - x, axis=1))) + 1e-9


@settings(max_examples=60, deadline=None)
@given(vec, vec, vel, vel, vel, vel, factor, factor, st.floats(0.0, 0.5))
def test_that_the_compiled_certificate_equals_the_reference_on_anisotropic_covariances(
    pf: np.ndarray,
    pt: np.ndarray,
    vt: np.ndarray,
    vf: np.ndarray,
    u: np.ndarray,
    hist: np.ndarray,
    lp: np.ndarray,
    lv: np.ndarray,
    age: float,
) -> None:
    inputs = FilterInputs(pf, pt, vt, u, (), vf, _cov6(lp, lv), age)
    fast, ref = _kernel_and_reference(
        FilterConfig(mode="robust"), inputs, [hist] * 7, np.array([0.6, 0.0, -0.8]), -2.0
    )
    assert np.array_equal(np.isinf(fast), np.isinf(ref))
    ok = np.isfinite(ref)
    np.testing.assert_allclose(fast[ok], ref[ok], atol=1e-9)


def _certificate(cfg: FilterConfig, cov6: np.ndarray, pt: np.ndarray) -> np.ndarray:
    pf = np.array([0.0, 0.0, -10.0])
    vf = np.array([1.0, 0.0, 0.0])
    inputs = FilterInputs(pf, pt, np.array([1.0, 0.5, 0.0]), vf, (), vf, cov6, 0.1)
    others = backup._others_for_backup(cfg, inputs)
    plan = flight_plan._Plan(cfg, pf, vf, [])
    dirs = flight_plan._directions((pt - pf) / np.linalg.norm(pt - pf))
    ub = dirs * flight_plan._max_speed_along(cfg, dirs)[:, None]
    cert, _ = backup.backup_certificate(cfg, plan, others, np.tile(vf, (len(dirs), 1)), ub, None)
    return cert.value_m


@pytest.mark.parametrize("pt", [(9.0, 0.0, -10.0), (6.0, 4.0, -14.0), (1.0, 0.0, -20.0)])
def test_that_the_certificate_lies_between_the_balls_of_the_smallest_and_largest_sigma(
    pt: tuple[float, float, float],
) -> None:
    # GPS-like: vertical σ larger than horizontal. The ellipsoid lies inside the ball of its
    # largest σ and contains the ball of its smallest, so the certificate must lie between the
    # two balls' certificates, and, for a target level ahead, well above the largest ball's.
    cfg = FilterConfig(mode="robust", altitude_floor_m=None)
    sh, sz, svh, svz = 0.65, 0.9, 1.5, 1.75
    aniso = np.diag([sh**2, sh**2, sz**2, svh**2, svh**2, svz**2])
    small = np.diag([sh**2] * 3 + [svh**2] * 3)
    large = np.diag([sz**2] * 3 + [svz**2] * 3)
    target = np.array(pt)
    v_a, v_s, v_l = (_certificate(cfg, c, target) for c in (aniso, small, large))
    ok = np.isfinite(v_a)
    assert np.array_equal(ok, np.isfinite(v_s)) and np.array_equal(ok, np.isfinite(v_l))
    assert np.all(v_l[ok] <= v_a[ok] + 1e-9) and np.all(v_a[ok] <= v_s[ok] + 1e-9)
    if pt[2] == -10.0:  # level: the line of sight sees the horizontal σ only
        gain = float(np.max(v_a[ok]) - np.max(v_l[ok]))
        assert gain >= cfg.k_sigma_pos * (sz - sh) - 1e-6


def test_a_rotated_ball_takes_the_isotropic_path_and_agrees_with_the_reference() -> None:
    # Σ = R diag(s²) Rᵀ with equal s: off-diagonal round-off, so the eigen path decides "ball"
    cfg = FilterConfig(mode="robust")
    rot = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
    c6 = np.zeros((6, 6))
    c6[:3, :3] = rot @ np.diag([0.4] * 3) @ rot.T
    c6[3:, 3:] = rot @ np.diag([2.0] * 3) @ rot.T
    pf, vf = np.array([0.0, 0.0, -10.0]), np.array([1.0, 0.0, 0.0])
    inputs = FilterInputs(pf, np.array([8.0, 2.0, -11.0]), vf, vf, (), vf, c6, 0.1)
    others = backup._others_for_backup(cfg, inputs)
    assert others[0].isotropic
    assert others[0].margin_along_m(np.array([0.0, 0.0, 1.0])) == pytest.approx(
        others[0].margin_m
    )
    fast, ref = _kernel_and_reference(cfg, inputs, [], np.array([1.0, 0.0, 0.0]), None)
    ok = np.isfinite(ref)
    np.testing.assert_allclose(fast[ok], ref[ok], atol=1e-9)


@pytest.mark.parametrize(
    "block",
    [np.diag([1.0, -0.5, 1.0]), np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])],
)
def test_a_covariance_with_a_negative_direction_is_refused_and_the_filter_retreats(
    block: np.ndarray,
) -> None:
    # clipping it to 0 would give that direction no margin at all
    from services.safety_filter.cbf import FilterStatus, SafetyFilter

    c6 = np.eye(6) * 0.1
    c6[:3, :3] = block
    pf, vf = np.array([0.0, 0.0, -10.0]), np.zeros(3)
    inputs = FilterInputs(pf, np.array([8.0, 0.0, -10.0]), vf, vf, (), vf, c6, 0.1)
    with pytest.raises(ValueError, match="positive semi-definite"):
        backup._others_for_backup(FilterConfig(mode="robust"), inputs)
    res = SafetyFilter(FilterConfig(mode="robust")).filter(inputs)
    assert res.status is FilterStatus.RETREAT_BAD_INPUT and res.u_safe_ned_mps[0] < 0.0  # away


def test_a_covariance_near_the_float_limit_never_certifies() -> None:
    # 1e308 is finite, but k²·σ² and the quadratic forms overflow: the gap must not pass as NaN
    from services.safety_filter.cbf import SafetyFilter

    c6 = np.diag([1e308, 1.0, 1.0, 1.0, 1.0, 1.0])
    pf, vf = np.array([0.0, 0.0, -10.0]), np.zeros(3)
    inputs = FilterInputs(pf, np.array([30.0, 0.0, -10.0]), vf, vf, (), vf, c6, 0.1)
    cfg = FilterConfig(mode="robust")
    with np.errstate(over="ignore", invalid="ignore"):  # the overflow is the point
        fast, ref = _kernel_and_reference(cfg, inputs, [], np.array([1.0, 0.0, 0.0]), None)
        assert not np.any(fast >= 0.0) and not np.any(ref >= 0.0)
        assert not SafetyFilter(cfg).filter(inputs).barrier_satisfied
