"""Nominal following law: paper law exactness, follow-law convergence and limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from services.tracker.nominal import NominalConfig, apply_speed_limits, nominal_command

coord = st.floats(min_value=-100.0, max_value=100.0, allow_nan=False)
speed = st.floats(min_value=-4.0, max_value=4.0, allow_nan=False)
vec = st.tuples(coord, coord, coord).map(np.array)
vel = st.tuples(speed, speed, speed).map(np.array)
Z3 = np.zeros(3)


@settings(max_examples=200, deadline=None)
@given(p_f=vec, p_t=vec, v_f=vel, v_t=vel, gain=st.floats(min_value=0.1, max_value=3.0))
def test_paper_law_is_gain_times_r_exactly(
    p_f: np.ndarray, p_t: np.ndarray, v_f: np.ndarray, v_t: np.ndarray, gain: float
) -> None:
    cfg = NominalConfig(law="paper", v_max_gain_1ps=gain, apply_limits=False)
    cmd = nominal_command(cfg, p_f, v_f, p_t, v_t)
    assert cmd.valid and not cmd.saturated
    np.testing.assert_array_equal(cmd.velocity_ned_mps, gain * (p_t - p_f))
    assert cmd.distance_m == pytest.approx(float(np.linalg.norm(p_t - p_f)))


def test_paper_law_within_limits_is_unchanged_by_them() -> None:
    cfg = NominalConfig(law="paper")
    r = np.array([2.0, -1.0, 0.5])
    cmd = nominal_command(cfg, Z3, Z3, r, Z3)
    np.testing.assert_array_equal(cmd.velocity_ned_mps, r)
    assert not cmd.saturated


@settings(max_examples=300, deadline=None)
@given(
    p_f=vec,
    p_t=vec,
    v_f=vel,
    v_t=st.tuples(coord, coord, coord).map(np.array),
    law=st.sampled_from(["paper", "follow"]),
    vxy=st.floats(min_value=0.5, max_value=15.0),
    vup=st.floats(min_value=0.5, max_value=5.0),
    vdn=st.floats(min_value=0.5, max_value=5.0),
)
def test_limits_always_hold_and_output_is_finite(
    p_f: np.ndarray,
    p_t: np.ndarray,
    v_f: np.ndarray,
    v_t: np.ndarray,
    law: str,
    vxy: float,
    vup: float,
    vdn: float,
) -> None:
    cfg = NominalConfig(law=law, v_xy_max_mps=vxy, v_up_max_mps=vup, v_down_max_mps=vdn)  # type: ignore[arg-type]
    cmd = nominal_command(cfg, p_f, v_f, p_t, v_t)
    u = cmd.velocity_ned_mps
    assert cmd.valid
    assert np.all(np.isfinite(u))
    assert math.hypot(u[0], u[1]) <= vxy * (1 + 1e-12)
    assert -vup <= u[2] <= vdn


def test_default_limits_are_px4_like() -> None:
    cfg = NominalConfig()
    u, sat = apply_speed_limits(np.array([30.0, 40.0, -10.0]), cfg)
    assert sat
    np.testing.assert_allclose(u, [3.0, 4.0, -3.0])  # 5 m/s horizontal, direction kept; up 3
    u, _ = apply_speed_limits(np.array([0.0, 0.0, 10.0]), cfg)
    assert u[2] == 1.5  # down 1.5 m/s


def _simulate(cfg: NominalConfig, p_f: np.ndarray, p_t0: np.ndarray, v_t: np.ndarray,
              duration_s: float = 30.0, dt_s: float = 0.02) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Single-integrator follower p_f' = u against a constant-velocity target."""
    p_f = p_f.astype(float).copy()
    dist = []
    p_t = p_t0.astype(float).copy()
    for _ in range(int(duration_s / dt_s)):
        cmd = nominal_command(cfg, p_f, Z3, p_t, v_t)
        assert cmd.valid
        p_f += dt_s * cmd.velocity_ned_mps
        p_t += dt_s * v_t
        dist.append(float(np.linalg.norm(p_t - p_f)))
    return np.array(dist), p_t - p_f


@settings(max_examples=60, deadline=None)
@given(
    start=st.tuples(coord, coord, st.floats(min_value=-20.0, max_value=20.0)).map(np.array),
    v_t=st.tuples(
        st.floats(min_value=-2.5, max_value=2.5),
        st.floats(min_value=-2.5, max_value=2.5),
        st.floats(min_value=-1.0, max_value=1.0),
    ).map(np.array),
    d_follow=st.floats(min_value=3.0, max_value=10.0),
    path_gain=st.sampled_from([0.0, 0.3, 1.0]),
)
def test_follow_law_converges_to_stand_off(
    start: np.ndarray, v_t: np.ndarray, d_follow: float, path_gain: float
) -> None:
    assume(np.linalg.norm(start) > 0.5)
    cfg = NominalConfig(law="follow", d_follow_m=d_follow, path_gain_1ps=path_gain)
    dist, _ = _simulate(cfg, start, Z3, v_t, duration_s=60.0)
    assert abs(dist[-1] - d_follow) < 0.05, (dist[-1], d_follow)


def test_follow_law_with_path_term_settles_behind_the_target() -> None:
    cfg = NominalConfig(law="follow", path_gain_1ps=0.5)
    v_t = np.array([0.0, 2.0, 0.0])  # target flies east
    # follower starts north of it: to follow its path it must swing round to the west side
    dist, r = _simulate(cfg, np.array([6.0, 0.0, 0.0]), Z3, v_t, duration_s=40.0)
    assert abs(dist[-1] - cfg.d_follow_m) < 0.05
    np.testing.assert_allclose(r / np.linalg.norm(r), [0.0, 1.0, 0.0], atol=0.05)
    # without it the follower just keeps its bearing
    _, r0 = _simulate(cfg.model_copy(update={"path_gain_1ps": 0.0}), np.array([6.0, 0, 0]), Z3, v_t)
    assert abs(r0[0] / np.linalg.norm(r0)) > 0.5


def test_follow_law_feed_forward_matches_target_velocity_at_stand_off() -> None:
    cfg = NominalConfig(law="follow", path_gain_1ps=0.0)
    v_t = np.array([1.0, 0.5, 0.0])
    p_t = np.array([cfg.d_follow_m, 0.0, 0.0])
    cmd = nominal_command(cfg, Z3, Z3, p_t, v_t)
    np.testing.assert_allclose(cmd.velocity_ned_mps, v_t)
    assert cmd.distance_error_m == pytest.approx(0.0)


@pytest.mark.parametrize("law", ["paper", "follow"])
@pytest.mark.parametrize(
    "bad",
    [
        (np.array([np.nan, 0, 0]), Z3, Z3, Z3),
        (Z3, np.array([0, np.inf, 0]), Z3, Z3),
        (Z3, Z3, np.array([0, 0, -np.inf]), Z3),
        (Z3, Z3, Z3, np.array([np.nan] * 3)),
        (np.zeros(2), Z3, Z3, Z3),
    ],
)
def test_bad_inputs_give_zero_velocity_and_invalid(law: str, bad: tuple) -> None:
    cmd = nominal_command(NominalConfig(law=law), *bad)  # type: ignore[arg-type]
    assert not cmd.valid
    assert cmd.reason
    np.testing.assert_array_equal(cmd.velocity_ned_mps, Z3)


def test_coincident_positions_are_finite() -> None:
    cmd = nominal_command(NominalConfig(law="follow"), Z3, Z3, Z3, np.array([1.0, 0, 0]))
    assert cmd.valid and np.all(np.isfinite(cmd.velocity_ned_mps))


def test_config_validation_quotes_values() -> None:
    with pytest.raises(ValidationError, match=r"2\.5.*3\.0"):
        NominalConfig(d_follow_m=2.5, d_min_m=3.0)
    with pytest.raises(ValidationError, match="bogus"):
        NominalConfig(law="bogus")  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="-1"):
        NominalConfig(v_xy_max_mps=-1)
    assert NominalConfig().law == "follow" and NominalConfig().d_follow_m == 4.0


def _cov(sigma_z_m: float, sigma_vz_mps: float) -> np.ndarray:
    return np.diag([0.5**2, 0.5**2, sigma_z_m**2, 1.0, 1.0, sigma_vz_mps**2])


def test_follow_law_matches_altitude_without_the_distance_error_in_it() -> None:
    # Target 2 m below and 9 m ahead, 5 m beyond the stand-off: the 3-D law drove 5·n_z =
    # 1.1 m/s down from the distance error alone; the altitude channel asks k_alt·2 m.
    cfg = NominalConfig(law="follow", path_gain_1ps=0.0)
    p_t = np.array([math.sqrt(81.0 - 4.0), 0.0, 2.0])
    cmd = nominal_command(cfg, Z3, Z3, p_t, Z3)
    assert cmd.velocity_ned_mps[2] == pytest.approx(cfg.altitude_gain_1ps * 2.0)
    old = nominal_command(cfg.model_copy(update={"altitude_gain_1ps": None}), Z3, Z3, p_t, Z3)
    assert old.velocity_ned_mps[2] == pytest.approx(5.0 * 2.0 / 9.0)
    np.testing.assert_allclose(cmd.velocity_ned_mps[:2], old.velocity_ned_mps[:2])


@pytest.mark.parametrize(
    ("dz_m", "vz_mps", "want_mps"),
    [
        (0.8, 0.0, 0.0),  # inside the track's 1 σ_z: no vertical command
        (2.5, 0.0, 0.5 * 1.5),  # beyond it: only the part outside the band
        (-2.5, 0.0, -0.5 * 1.5),
        (0.0, 1.5, 0.0),  # a vertical speed inside the track's σ_vz is not fed forward
        (0.0, 3.0, 1.0),
    ],
)
def test_the_vertical_dead_zone_is_the_tracks_own_sigma(
    dz_m: float, vz_mps: float, want_mps: float
) -> None:
    cfg = NominalConfig(law="follow", path_gain_1ps=0.0)
    p_t = np.array([cfg.d_follow_m, 0.0, dz_m])
    cmd = nominal_command(cfg, Z3, Z3, p_t, np.array([0.0, 0.0, vz_mps]), _cov(1.0, 2.0))
    assert cmd.velocity_ned_mps[2] == pytest.approx(want_mps)
    # without a covariance there is no dead zone
    bare = nominal_command(cfg, Z3, Z3, p_t, np.array([0.0, 0.0, vz_mps]))
    want_bare = np.clip(vz_mps + cfg.altitude_gain_1ps * dz_m, -cfg.v_up_max_mps, cfg.v_down_max_mps)
    assert bare.velocity_ned_mps[2] == pytest.approx(want_bare)


@pytest.mark.parametrize("bad", [np.full((6, 6), np.nan), np.zeros(5), "x"])
def test_a_bad_covariance_only_drops_the_dead_zone(bad: object) -> None:
    cfg = NominalConfig(law="follow")
    cmd = nominal_command(cfg, Z3, Z3, np.array([5.0, 0.0, 1.0]), Z3, bad)  # type: ignore[arg-type]
    assert cmd.valid and np.all(np.isfinite(cmd.velocity_ned_mps))
    assert cmd.velocity_ned_mps[2] == pytest.approx(cfg.altitude_gain_1ps * 1.0)


def test_a_target_overhead_inside_the_stand_off_is_backed_away_from() -> None:
    # 3.5 m straight above (0.2 m off), stand-off 4 m: the altitude channel must not climb
    # toward it (it asked 1.3 m/s up before the stand-off sphere was respected)
    cfg = NominalConfig(law="follow")
    cmd = nominal_command(cfg, Z3, Z3, np.array([0.2, 0.0, -3.5]), Z3, _cov(0.9, 1.7))
    assert cmd.velocity_ned_mps[2] > 0.0  # down, away
    assert float(cmd.velocity_ned_mps @ np.array([0.2, 0.0, -3.5])) < 0.0


@settings(max_examples=200, deadline=None)
@given(
    r=st.tuples(*[st.floats(-6.0, 6.0, allow_nan=False)] * 3).map(np.array),
    sigma=st.floats(0.0, 2.0),
)
def test_inside_the_stand_off_the_follow_law_never_closes_on_a_still_target(
    r: np.ndarray, sigma: float
) -> None:
    cfg = NominalConfig(law="follow")
    lam = float(np.linalg.norm(r))
    assume(0.1 < lam < cfg.d_follow_m)
    cmd = nominal_command(cfg, Z3, Z3, r, Z3, _cov(sigma, sigma))
    assert float(cmd.velocity_ned_mps @ r) <= 1e-9
