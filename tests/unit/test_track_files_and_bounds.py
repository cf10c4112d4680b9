"""Track files (``--track FILE.csv``): written at full precision, read back bit for bit, a bad
file refused with its line; the target's bounds measured on the truth against the filter's
configured bounds; the filter's live bounds monitor flags a target that breaks them and widens
the acceleration bound it plans with."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from schemas import TrackState
from services.evaluation.bounds import TargetBounds, check_target_bounds, measured_peaks
from services.safety_filter.config import FilterConfig
from services.safety_filter.node import BoundsMonitor
from services.sim import trajectories
from services.sim.track_file import read_track_csv, write_track_csv
from services.sim.trajectories import make_trajectory

pytestmark = pytest.mark.fast

BOUNDS = TargetBounds(4.0, 3.5, 10.0)


def _sampled(traj: trajectories.Trajectory, rate_hz: float) -> tuple[np.ndarray, ...]:
    t = np.arange(0.0, traj.duration_s, 1.0 / rate_hz)
    s = [traj.sample(float(x)) for x in t]
    return (
        t,
        np.array([x.position_ned_m for x in s]),
        np.array([x.velocity_ned_mps for x in s]),
        np.array([x.acceleration_ned_mps2 for x in s]),
    )


def test_that_a_written_track_reads_back_bit_for_bit(tmp_path: Path) -> None:
    t, p, _v, _a = _sampled(make_trajectory("erratic", seed=4), 100.0)
    p = p + 1e-7 * np.sin(np.arange(p.size)).reshape(p.shape)  # digits beyond 4 decimals
    path = tmp_path / "track.csv"
    write_track_csv(path, t, p)
    t2, p2 = read_track_csv(path)
    assert np.array_equal(t, t2) and np.array_equal(p, p2)


def test_that_a_100hz_track_replays_inside_the_bounds_it_was_written_with(tmp_path: Path) -> None:
    src = make_trajectory("erratic", seed=2)
    t, p, _v, _a = _sampled(src, 100.0)
    path = tmp_path / "erratic.csv"
    write_track_csv(path, t, p)
    replay = make_trajectory("replay", path=path)
    _t, _p, v, a = _sampled(replay, 200.0)
    peaks = measured_peaks(_t, v, a)
    # 4 decimals gave 30-37 m/s³ here; full precision keeps the source's 10 m/s³
    assert peaks["jerk_mps3"] <= src.bounds.jerk_mps3 * 1.05, peaks
    assert peaks["speed_mps"] <= src.bounds.speed_mps * 1.01, peaks


@pytest.mark.parametrize(
    ("body", "line", "what"),
    [
        ("t_s,north_m,east_m,down_m\n0,0,0,-10\n0.1,0,x,-10\n0.2,0,0,-10\n", 3, "not a number"),
        ("t_s,north_m,east_m,down_m\n0,0,0,-10\n0.1,0,0\n0.2,0,0,-10\n", 3, "expected 4 fields"),
        ("t_s,north_m,east_m,down_m\n0,0,0,-10\n0.1,0,0,-10\n0.1,0,0,-10\n", 4, "time 0.1 does not"),
        ("t_s,north_m,east_m,down_m\n0,0,0,-10\n0.1,nan,0,-10\n0.2,0,0,-10\n", 3, "non-finite"),
        ("time,n,e,d\n0,0,0,-10\n", 1, "header must be"),
    ],
)
def test_that_a_bad_track_file_names_its_line(
    tmp_path: Path, body: str, line: int, what: str
) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(body)
    with pytest.raises(ValueError, match=f"bad.csv:{line}: {what}"):
        read_track_csv(path)


def test_that_a_missing_track_file_is_a_value_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cannot be read"):
        read_track_csv(tmp_path / "nope.csv")


def test_that_a_built_in_scenario_is_inside_the_filter_bounds() -> None:
    t, _p, v, a = _sampled(make_trajectory("erratic", seed=1), 100.0)
    out = check_target_bounds(t, v, a, BOUNDS)
    assert out["target_out_of_bounds"] is False and out["target_bounds_broken"] == []
    assert out["target_observed"]["speed_mps"] <= 4.0


def test_that_a_fast_circle_is_out_of_the_filter_bounds_with_its_peaks() -> None:
    # 6 m/s on a 6 m radius: |a| = v²/r = 6 m/s², |j| = v³/r² = 6 m/s³
    t = np.arange(0.0, 10.0, 0.01)
    w = 1.0
    v = 6.0 * np.stack([-np.sin(w * t), np.cos(w * t), 0 * t], axis=1)
    a = 6.0 * np.stack([-np.cos(w * t), -np.sin(w * t), 0 * t], axis=1)
    out = check_target_bounds(t, v, a, BOUNDS)
    assert out["target_out_of_bounds"] is True
    assert out["target_bounds_broken"] == ["speed", "accel"]
    assert out["target_observed"]["speed_mps"] == pytest.approx(6.0, rel=1e-6)
    assert out["target_observed"]["accel_mps2"] == pytest.approx(6.0, rel=1e-6)
    assert out["target_observed"]["jerk_mps3"] == pytest.approx(6.0, rel=0.01)


def test_that_jittered_stamps_do_not_make_jerk() -> None:
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 10.0, 0.01) + rng.uniform(-0.004, 0.004, 1000)
    a = np.tile([1.0, 0.0, 0.0], (1000, 1))  # constant acceleration, zero jerk
    v = np.outer(np.sort(t), [1.0, 0.0, 0.0])
    assert measured_peaks(np.sort(t), v, a)["jerk_mps3"] < 1e-9


def _track(stamp: float, v: tuple[float, float, float], seq: int, sigma_v: float) -> TrackState:
    cov = np.diag([0.01] * 3 + [sigma_v**2] * 3).reshape(-1)
    return TrackState(
        stamp=stamp, seq=seq, follower="f", target="t", source="mocap",
        position_ned_m=(0.0, 0.0, -10.0), velocity_ned_mps=v, covariance=tuple(cov),
        newest_measurement_stamp=stamp, measurement_age_s=0.0, oldest_input_stamp=stamp,
    )


def _feed(monitor: BoundsMonitor, speeds: list[float], sigma_v: float, t0: float = 100.0) -> float:
    """Feed tracks at 50 Hz; the acceleration bound the barrier then plans with."""
    used = monitor.config.a_target_max_mps2
    for i, s in enumerate(speeds):
        _v, used = monitor.update(t0 + 0.02 * i, _track(t0 + 0.02 * i, (s, 0.0, 0.0), i, sigma_v))
    return used


def test_that_the_monitor_trusts_a_target_inside_its_bounds() -> None:
    m = BoundsMonitor(FilterConfig())
    # 3.9 m/s, 3 m/s² (inside 4 m/s, 3.5 m/s²)
    used = _feed(m, [min(3.9, 3.0 * 0.02 * i) for i in range(200)], sigma_v=0.05)
    assert not m.out_of_bounds and m.out_of_bounds_ticks == 0
    assert used == 3.5


def test_that_the_monitor_flags_a_fast_target_and_widens_the_acceleration_bound() -> None:
    m = BoundsMonitor(FilterConfig())
    # 6 m/s² up to 6 m/s: both bounds broken, far beyond 3 sigma of 0.05 m/s
    used = _feed(m, [min(6.0, 6.0 * 0.02 * i) for i in range(100)], sigma_v=0.05)
    assert m.out_of_bounds_ticks > 0
    assert m.v_seen_mps > 4.0 and m.a_seen_mps2 > 3.5
    assert used >= 1.5 * 3.5 and used >= m.a_seen_mps2
    assert m.v_used_mps >= 1.5 * 4.0  # the speed bound is widened too


def test_that_the_monitor_does_not_flag_noise_it_cannot_be_sure_of() -> None:
    m = BoundsMonitor(FilterConfig())
    # 4.5 m/s, but the estimate is only good to 1 m/s: 4.5 − 3·1 < 4
    _feed(m, [4.5] * 100, sigma_v=1.0)
    assert not m.out_of_bounds and m.out_of_bounds_ticks == 0


def test_that_a_widened_bound_expires_after_the_hold() -> None:
    cfg = FilterConfig(bounds_hold_s=1.0)
    m = BoundsMonitor(cfg)
    _feed(m, [min(6.0, 6.0 * 0.02 * i) for i in range(100)], sigma_v=0.05)
    assert m.a_used_mps2 > 3.5
    calm = _feed(m, [3.0] * 200, sigma_v=0.05, t0=200.0)  # 4 s inside the bounds
    assert calm == 3.5 and m.v_used_mps == 4.0



def test_that_the_node_reports_a_breach_and_plans_with_the_widened_bounds() -> None:
    from schemas import VehicleState, VelocityCommand
    from services.safety_filter.node import FilterNode

    node = FilterNode(FilterConfig())
    out = None
    for i in range(100):
        t = 100.0 + 0.02 * i
        speed = min(6.0, 6.0 * 0.02 * i)  # 6 m/s², up to 6 m/s: outside 3.5 m/s², 4 m/s
        track = _track(t, (speed, 0.0, 0.0), i, 0.05)
        track = track.model_copy(update={"position_ned_m": (20.0 + 0.1 * i, 0.0, -10.0)})
        follower = VehicleState(
            stamp=t, seq=i, vehicle="f", source="autopilot", position_ned_m=(0.0, 0.0, -10.0),
            velocity_ned_mps=(0.0, 0.0, 0.0),
        )
        desired = VelocityCommand(
            stamp=t, follower="f", velocity_ned_mps=(1.0, 0.0, 0.0), law="follow", input_stamp=t
        )
        out = node.step(t, track, follower, desired)
    assert out is not None and out.target_out_of_bounds is True
    p = node.parameters()
    assert p.target_out_of_bounds and p.out_of_bounds_ticks > 0
    assert p.a_target_max_mps2 == 3.5 and p.a_target_used_mps2 >= 1.5 * 3.5  # configured kept
    assert p.v_target_used_mps >= 6.0 * 0.9 and out.a_target_used_mps2 == p.a_target_used_mps2
    assert node.filter.config.a_target_max_mps2 == p.a_target_used_mps2
