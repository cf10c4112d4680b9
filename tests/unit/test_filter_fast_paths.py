"""The robust filter's compiled fast paths give bit-for-bit what the numpy code they replaced
gave (issue 15: "results unchanged"). The numpy formulas below are the previous
implementation, kept here only as the reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.safety_filter import backup, flight_plan
from services.safety_filter.config import FilterConfig


def _max_speed_numpy(config: FilterConfig, e: np.ndarray) -> np.ndarray:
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


def _psd_numpy(cov: np.ndarray, what: str) -> tuple[np.ndarray, float, bool]:
    sym = 0.5 * cov + 0.5 * cov.T
    if sym[0, 1] == 0.0 and sym[0, 2] == 0.0 and sym[1, 2] == 0.0:
        w = np.sort(np.diag(sym))
        q = None
    else:
        w, q = np.linalg.eigh(sym)
    if not np.all(np.isfinite(w)):
        raise ValueError(f"{what} covariance has non-finite eigenvalues {w}")
    if w[0] < -1e-9 * max(1.0, abs(float(w[-1]))):
        raise ValueError(f"{what} covariance is not positive semi-definite: eigenvalues {w}")
    w = np.maximum(w, 0.0)
    lo, hi = float(w[0]), float(w[-1])
    out = np.diag(np.maximum(np.diag(sym), 0.0)) if q is None else (q * w) @ q.T
    return np.ascontiguousarray(out), math.sqrt(hi), hi - lo <= 1e-12 * hi


@pytest.mark.parametrize("shape", ["norm", "box", "none"])
def test_escape_speeds_match_the_numpy_formula_bit_for_bit(shape: str) -> None:
    rng = np.random.default_rng(15)
    config = FilterConfig(limit_shape=shape)
    e = rng.normal(size=(12_000, 3))
    e /= np.linalg.norm(e, axis=1)[:, None]
    e[:1000, :2] = 0.0  # straight up or down
    e[1000:2000, 2] = 0.0  # level
    e[2000:2100] *= 1e-10  # below every threshold
    e[2100:2200, 2] = np.where(e[2100:2200, 2] > 0, 1e-9, -1e-9)  # at the z threshold
    assert np.array_equal(_max_speed_numpy(config, e), flight_plan._max_speed_along(config, e))


def test_escape_commands_are_the_directions_at_their_largest_speed() -> None:
    config = FilterConfig()
    n = np.array([0.6, 0.0, -0.8])
    first = np.array([0.0, 1.0, 0.0])
    for head in (None, first):
        dirs, ub = flight_plan._escapes(config, n, head)
        want = flight_plan._directions(n) if head is None else np.vstack(
            [first[None], flight_plan._directions(n)]
        )
        assert np.array_equal(dirs, want)
        assert np.array_equal(ub, want * _max_speed_numpy(config, want)[:, None])


def _random_block(rng: np.random.Generator, kind: int) -> np.ndarray:
    if kind == 0:  # the tracker's per-axis model: diagonal
        return np.diag(rng.uniform(0.0, 4.0, 3))
    if kind == 1:  # a rotated ellipsoid
        a = rng.normal(size=(3, 3))
        return a @ a.T
    if kind == 2:  # rounding-level asymmetry and negative diagonal round-off
        c = np.diag(rng.uniform(0.0, 1.0, 3))
        c[0, 1] += 1e-17
        c[1, 1] = -1e-12
        return c
    if kind == 3:  # clearly not a covariance
        return np.diag([1.0, -0.5, 2.0])
    if kind == 4:  # non-finite
        c = np.eye(3)
        c[rng.integers(3), rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf])
        return c
    return np.full((3, 3), 1e308)  # near the float limit


def test_covariance_blocks_match_the_numpy_code_bit_for_bit() -> None:
    rng = np.random.default_rng(16)
    for i in range(12_000):
        cov = _random_block(rng, i % 6)
        try:
            want = _psd_numpy(cov, "t")
        except ValueError as err:
            with pytest.raises(ValueError) as got:
                backup._psd(cov, "t")
            assert str(got.value) == str(err)
            continue
        out, sigma, iso = backup._psd(cov, "t")
        assert np.array_equal(out, want[0]), cov
        assert sigma == want[1] and iso == want[2]


def test_a_horizon_that_ends_before_the_escape_is_refused() -> None:
    """The certificate judges the escape by its velocity at the horizon: a horizon inside the
    dead time and hold would leave that velocity unset."""
    with pytest.raises(ValueError, match="backup_horizon_s"):
        FilterConfig(mode="robust", dead_time_s=2.0, hold_s=1.0, backup_horizon_s=2.5)
    FilterConfig(mode="robust", dead_time_s=2.0, hold_s=1.0, backup_horizon_s=3.5)


@pytest.mark.parametrize(("rate_hz", "shape"), [(50.0, "norm"), (120.0, "norm"),
                                               (50.0, "box"), (50.0, "none")])
def test_the_steady_plan_is_the_general_plan_of_a_follower_already_flying_its_command(
    rate_hz: float, shape: str,
) -> None:
    """_Plan.steady (CarryRelease.STEADY's check) skips the dead-time arithmetic: a follower
    flying u (as PX4 clamps it) with it in flight sits at the loop's equilibrium. It must be the
    plan the general constructor makes of that state, and its certificate the same, on random
    states, commands past the limits included (a box or no limit rows let them through)."""
    c = FilterConfig(mode="robust", rate_hz=rate_hz, limit_shape=shape)
    rng = np.random.default_rng(7)
    others = backup._others_for_backup(c, _inputs_for_plan(rng))
    ub = flight_plan._escapes(c, np.array([1.0, 0.0, 0.0]), None)[1]
    for _ in range(300):
        pf = rng.normal(size=3) * 10.0
        u = rng.normal(size=3) * 8.0
        flown = flight_plan._clamp_setpoint(c, u)
        general = flight_plan._Plan(c, pf, flown, [])
        steady = flight_plan._Plan.steady(c, pf, u)
        np.testing.assert_allclose(steady.x_hist, general.x_hist, rtol=0, atol=1e-12)
        np.testing.assert_allclose(steady.state_c0, general.state_c0, rtol=0, atol=1e-12)
        cand = backup._repeated(flown, ub.shape[0])
        a = backup.backup_certificate(c, general, others, cand, ub, None)[0].value_m
        b = backup.backup_certificate(c, steady, others, cand, ub, None)[0].value_m
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-9)


def _inputs_for_plan(rng: np.random.Generator) -> object:
    from services.safety_filter.filter_types import FilterInputs

    return FilterInputs(
        np.zeros(3), rng.normal(size=3) * 8.0, rng.normal(size=3), np.zeros(3),
        follower_velocity_ned_mps=np.zeros(3),
    )
