"""Target trajectories: stated bounds hold numerically, continuity, scenario shapes, replay."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.sim.scenario_geometry import SCENARIOS, initial_follower_position_ned_m
from services.sim.track_file import write_track_csv
from services.sim.trajectories import Trajectory, make_trajectory

DT_S = 0.005


def _series(traj: Trajectory, dt_s: float = DT_S, t_from_s: float = -0.5, pad_s: float = 0.5):
    ts = np.arange(t_from_s, traj.duration_s + pad_s, dt_s)
    samples = [traj.sample(float(t)) for t in ts]
    p = np.array([s.position_ned_m for s in samples])
    v = np.array([s.velocity_ned_mps for s in samples])
    a = np.array([s.acceleration_ned_mps2 for s in samples])
    return ts, p, v, a


def _assert_bounds(traj: Trajectory, dt_s: float = DT_S) -> None:
    _, _, v, a = _series(traj, dt_s)
    b = traj.bounds
    tol = 1e-6
    assert np.linalg.norm(v, axis=1).max() <= b.speed_mps + tol
    assert np.linalg.norm(a, axis=1).max() <= b.accel_mps2 + tol
    jerk = np.linalg.norm(np.diff(a, axis=0), axis=1) / dt_s
    assert jerk.max() <= b.jerk_mps3 * (1 + 1e-6) + tol
    # No velocity jump anywhere: a step is at most what the acceleration bound allows.
    dv = np.linalg.norm(np.diff(v, axis=0), axis=1)
    assert dv.max() <= b.accel_mps2 * dt_s * (1 + 1e-6) + tol


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_scenario_respects_its_bounds_and_is_continuous(name: str) -> None:
    traj = make_trajectory(name)
    assert traj.name == name
    assert traj.duration_s > 5.0
    _assert_bounds(traj)


@pytest.mark.parametrize("name", ["forward", "backward", "turns", "erratic"])
def test_velocity_is_the_derivative_of_position(name: str) -> None:
    _, p, v, _ = _series(make_trajectory(name), 0.001)
    dp = np.gradient(p, 0.001, axis=0)
    assert np.abs(dp - v)[2:-2].max() < 0.01


@pytest.mark.parametrize("name", SCENARIOS)
def test_starts_at_rest_and_holds_final_state(name: str) -> None:
    traj = make_trajectory(name)
    start = traj.sample(0.0)
    before = traj.sample(-3.0)
    assert np.allclose(before.position_ned_m, start.position_ned_m)
    assert np.allclose(before.velocity_ned_mps, start.velocity_ned_mps)
    # The built-in recording is noisy and smoothed: its first state is only nearly at rest.
    assert np.linalg.norm(start.velocity_ned_mps) < (0.5 if name == "replay" else 1e-12)
    end = traj.sample(traj.duration_s)
    after = traj.sample(traj.duration_s + 10.0)
    assert np.allclose(after.position_ned_m, end.position_ned_m)
    assert np.allclose(after.velocity_ned_mps, end.velocity_ned_mps)
    assert np.linalg.norm(end.velocity_ned_mps) < (0.2 if name == "replay" else 1e-3)


@pytest.mark.parametrize("name", ["forward", "backward", "turns"])
def test_geometry_target_5m_north_of_follower_at_10m(name: str) -> None:
    traj = make_trajectory(name)
    follower = initial_follower_position_ned_m(name)
    assert np.allclose(follower, [0.0, 0.0, -10.0])
    assert np.allclose(traj.sample(0.0).position_ned_m, [5.0, 0.0, -10.0])
    _, p, _, _ = _series(traj)
    assert np.allclose(p[:, 2], -10.0)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(min_value=0, max_value=2**31 - 1))
def test_erratic_bounds_hold_for_any_seed(seed: int) -> None:
    traj = make_trajectory("erratic", seed=seed)
    b = traj.bounds
    assert (b.speed_mps, b.accel_mps2, b.jerk_mps3) == (4.0, 3.0, 10.0)
    _assert_bounds(traj, 0.01)
    _, p, v, _ = _series(traj, 0.01)
    altitude_m = -p[:, 2]
    assert altitude_m.min() >= 5.0 and altitude_m.max() <= 15.0
    # It does move about: erratic, not a hover.
    assert np.linalg.norm(v, axis=1).max() > 1.5


def test_erratic_is_deterministic_per_seed_and_differs_between_seeds() -> None:
    a = make_trajectory("erratic", seed=3).sample(12.34)
    b = make_trajectory("erratic", seed=3).sample(12.34)
    c = make_trajectory("erratic", seed=4).sample(12.34)
    assert np.array_equal(a.position_ned_m, b.position_ned_m)
    assert not np.allclose(a.position_ned_m, c.position_ned_m)


def test_forward_brakes_to_a_stop_about_4_5_s() -> None:
    traj = make_trajectory("forward")
    ts, _, v, a = _series(traj)
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() >= 3.0
    assert traj.sample(4.0).velocity_ned_mps[0] > 0.5  # still moving half a second before
    stopped = ts[np.flatnonzero(speed > 1e-6)[-1]]
    assert 4.3 <= stopped <= 4.7
    assert np.all(v[:, 0] >= -1e-12)  # only ever moves north
    # Hard braking: the deceleration is stronger than the acceleration phase.
    assert -a[:, 0].min() > a[:, 0].max()


def test_backward_flies_at_the_follower_start() -> None:
    traj = make_trajectory("backward")
    follower = initial_follower_position_ned_m("backward")
    assert np.linalg.norm(traj.sample(1.5).velocity_ned_mps) < 1e-9  # hovers first
    for t in np.arange(3.0, 4.3, 0.25):  # reaches the follower's start at 4.5 s
        s = traj.sample(float(t))
        to_follower = follower - s.position_ned_m
        # Heading straight at the follower's start at ~2.5 m/s.
        cos = (
            s.velocity_ned_mps
            @ to_follower
            / (np.linalg.norm(s.velocity_ned_mps) * np.linalg.norm(to_follower))
        )
        assert cos > 0.999
        assert np.linalg.norm(s.velocity_ned_mps) == pytest.approx(2.5)
    assert traj.sample(traj.duration_s).position_ned_m[0] < 0.0  # through and past it


def test_turns_has_several_sharp_turns_some_back_toward_the_follower() -> None:
    traj = make_trajectory("turns")
    follower = initial_follower_position_ned_m("turns")
    _, p, v, _ = _series(traj, 0.05)
    moving = np.linalg.norm(v[:, :2], axis=1) > 2.9
    heading = np.unwrap(np.arctan2(v[moving, 1], v[moving, 0]))
    # Count heading changes between straight legs.
    legs = np.split(heading, np.flatnonzero(np.diff(np.flatnonzero(moving)) > 1) + 1)
    turns = [abs(legs[i + 1][0] - legs[i][-1]) for i in range(len(legs) - 1)]
    assert len(turns) >= 5
    assert max(turns) >= math.radians(140.0)
    toward = np.einsum("ij,ij->i", v, follower - p) > 0.5 * np.linalg.norm(v, axis=1) * (
        np.linalg.norm(follower - p, axis=1)
    )
    assert toward.sum() * 0.05 > 2.0  # seconds spent heading back toward the follower's start
    assert 20.0 <= traj.duration_s <= 35.0


def test_replay_round_trips_a_csv(tmp_path: Path) -> None:
    truth = make_trajectory("turns")
    t = np.arange(0.0, truth.duration_s + 1e-9, 0.05)
    pos = np.array([truth.sample(float(x)).position_ned_m for x in t])
    path = tmp_path / "track.csv"
    write_track_csv(path, t + 100.0, pos)  # recordings need not start at 0
    replay = make_trajectory("replay", path=path)
    assert replay.duration_s == pytest.approx(truth.duration_s, abs=0.05)
    for x in np.arange(1.0, truth.duration_s - 1.0, 0.37):
        r, s = replay.sample(float(x)), truth.sample(float(x))
        assert np.linalg.norm(r.position_ned_m - s.position_ned_m) < 0.1
        assert np.linalg.norm(r.velocity_ned_mps - s.velocity_ned_mps) < 0.5
    _assert_bounds(replay)


def test_replay_rejects_a_malformed_file_naming_file_and_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,north_m,east_m,down_m\n0.0,1,2,-10\n0.1,1,two,-10\n0.2,1,2,-10\n")
    with pytest.raises(ValueError, match=r"bad\.csv:3"):
        make_trajectory("replay", path=bad)
    short = tmp_path / "short.csv"
    short.write_text("t_s,north_m,east_m,down_m\n0.0,1,2,-10\n0.1,1,2\n")
    with pytest.raises(ValueError, match=r"short\.csv:3"):
        make_trajectory("replay", path=short)
    backwards = tmp_path / "backwards.csv"
    backwards.write_text("t_s,north_m,east_m,down_m\n0.0,1,2,-10\n0.2,1,2,-10\n0.1,1,2,-10\n")
    with pytest.raises(ValueError, match=r"backwards\.csv:4"):
        make_trajectory("replay", path=backwards)
    headless = tmp_path / "headless.csv"
    headless.write_text("0.0,1,2,-10\n0.1,1,2,-10\n0.2,1,2,-10\n")
    with pytest.raises(ValueError, match=r"headless\.csv:1"):
        make_trajectory("replay", path=headless)
    nan = tmp_path / "nan.csv"
    nan.write_text("t_s,north_m,east_m,down_m\n0.0,1,2,-10\n0.1,nan,2,-10\n0.2,1,2,-10\n")
    with pytest.raises(ValueError, match=r"nan\.csv:3"):
        make_trajectory("replay", path=nan)


def test_factory_rejects_unknown_names_and_options() -> None:
    with pytest.raises(ValueError):
        make_trajectory("loop-the-loop")
    with pytest.raises(ValueError):
        initial_follower_position_ned_m("loop-the-loop")
    with pytest.raises(TypeError):
        make_trajectory("forward", warp_factor=9)


@pytest.mark.parametrize("name", ["forward", "backward", "turns", "erratic"])
def test_that_every_built_in_scenario_is_inside_the_robust_filters_default_bounds(name: str) -> None:
    from services.safety_filter.config import FilterConfig

    cfg = FilterConfig()
    b = make_trajectory(name).bounds
    assert b.speed_mps <= cfg.v_target_max_mps + 1e-9, b
    assert b.accel_mps2 <= cfg.a_target_max_mps2, b
    assert b.jerk_mps3 <= cfg.j_target_max_mps3, b
