"""The falsifier (``safefollow falsify``): its track family stays inside the bounds, it is
seeded, it finds the paper's and aware's failures within a small budget, and robust survives
that budget. The search runs the real lock-step core (no stand-in objective)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.lockstep import falsify
from services.sim import trajectories

BOUNDS = falsify.Bounds()


@pytest.mark.fast
def test_that_every_track_of_the_family_stays_inside_the_bounds() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        theta = rng.normal(0.0, 2.0, falsify.DIM)
        traj = falsify.build_track(theta, BOUNDS, duration_s=8.0)
        t = np.arange(0.0, traj.duration_s, 0.01)
        s = [traj.sample(float(x)) for x in t]
        v = np.array([x.velocity_ned_mps for x in s])
        a = np.array([x.acceleration_ned_mps2 for x in s])
        assert np.linalg.norm(v, axis=1).max() <= BOUNDS.speed_mps
        assert np.linalg.norm(a, axis=1).max() <= BOUNDS.accel_mps2
        jerk = np.linalg.norm(np.diff(a, axis=0), axis=1) / 0.01
        assert jerk.max() <= BOUNDS.jerk_mps3 * (1 + 1e-9)
        assert np.array([x.position_ned_m[2] for x in s]).max() < 0.0  # above the ground


@pytest.mark.fast
def test_that_the_family_covers_targets_from_above_and_below() -> None:
    follower_z = trajectories.FOLLOWER_START_NED_M[2]
    starts = [falsify.random_track(seed).sample(0.0).position_ned_m[2] for seed in range(40)]
    assert min(starts) < follower_z - 3.0  # well above the follower (NED: more negative)
    assert max(starts) > follower_z + 3.0  # well below it


@pytest.mark.fast
def test_that_the_worst_track_csv_reads_back_at_full_precision(tmp_path: Path) -> None:
    theta = np.linspace(-1.0, 1.0, falsify.DIM)
    spec = falsify.EvalSpec("robust", "mocap", 3.0, 8.0, 0, BOUNDS)
    falsify._write_track(tmp_path / "t.csv", theta, spec)
    t, p = trajectories.read_track_csv(tmp_path / "t.csv")
    traj = falsify.build_track(theta, BOUNDS, duration_s=8.0)
    want = np.array([traj.sample(float(x)).position_ned_m for x in t])
    assert np.array_equal(p, want)


def _search(mode: str, budget: int, seed: int = 0) -> dict[str, object]:
    spec = falsify.EvalSpec(mode, "mocap", 3.0, 8.0, 0, BOUNDS)
    return falsify.falsify(spec, budget, workers=2, seed=seed, popsize=8, progress=False)


@pytest.mark.montecarlo
@pytest.mark.parametrize("mode", ["paper", "aware"])
def test_that_a_small_budget_finds_the_failure_of(mode: str) -> None:
    result = _search(mode, 8)
    assert result["evaluations"] == 8
    assert result["best"]["objective"] < 3.0, result["best"]


@pytest.mark.montecarlo
def test_that_robust_survives_the_same_budget() -> None:
    result = _search("robust", 8)
    assert result["evaluations"] == 8
    assert result["best"]["objective"] >= 3.0, result["best"]


@pytest.mark.montecarlo
def test_that_the_cli_writes_track_plots_and_summary(tmp_path: Path) -> None:
    out = tmp_path / "f"
    argv = ["--mode", "paper", "--budget", "3", "--popsize", "3", "--workers", "1",
            "--duration", "4", "--out", str(out), "--no-progress", "--seed", "5"]
    assert falsify.main(argv) == 0
    summary = json.loads((out / "falsify.json").read_text())
    assert summary["evaluations"] == 3 and summary["complete"]
    for name in ("worst_track.csv", "falsify_progress.png", "falsify_worst.png"):
        assert (out / name).stat().st_size > 0
    # the written track replays to the same worst distance (same seed, same core)
    assert summary["worst_rerun_min_distance_m"] == pytest.approx(
        summary["worst_min_distance_m"], abs=1e-9
    )
    again = falsify.main([*argv[:-2], "--seed", "5", "--out", str(tmp_path / "g")])
    assert again == 0
    summary2 = json.loads((tmp_path / "g" / "falsify.json").read_text())
    assert summary2["worst_theta"] == summary["worst_theta"]  # seeded


@pytest.mark.montecarlo
def test_that_skipping_the_replay_check_changes_nothing_but_the_row_figure() -> None:
    # The searches turn the robust command replay off for speed: the flight must not change.
    spec = falsify.EvalSpec("robust", "mocap", 3.0, 4.0, 0, BOUNDS)
    traj = falsify.build_track(falsify.dive_prior(), BOUNDS, duration_s=spec.duration_s)
    checked = falsify.fly(spec, trajectory=traj, replay_check=True)
    fast = falsify.fly(spec, trajectory=traj)
    assert fast.metrics["min_distance"] == checked.metrics["min_distance"]
    assert np.array_equal(fast.filter_u_safe_ned_mps, checked.filter_u_safe_ned_mps)
    assert np.isfinite(checked.metrics["barrier_row_violation_max_mps"])
    assert np.isnan(fast.metrics["barrier_row_violation_max_mps"])
