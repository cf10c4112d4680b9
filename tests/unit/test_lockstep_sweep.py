"""Lock-step sweep engine: determinism, the paper mode's known failure, metrics wiring, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.lockstep.pool import JobResult
from services.lockstep.scenario import run_scenario
from services.lockstep.sweep import main
from services.lockstep.sweeps import summarise_montecarlo
from services.sim import trajectories

D_MIN_M = 3.0


def test_that_the_same_seed_gives_identical_results() -> None:
    a = run_scenario("erratic", source="mocap", mode="aware", seed=3, duration_s=6.0)
    b = run_scenario("erratic", source="mocap", mode="aware", seed=3, duration_s=6.0)
    assert a.deterministic_metrics() == b.deterministic_metrics()
    np.testing.assert_array_equal(a.follower_position_ned_m, b.follower_position_ned_m)
    np.testing.assert_array_equal(a.setpoint_ned_mps, b.setpoint_ned_mps)
    assert a.filter_status == b.filter_status


def test_that_a_different_seed_gives_a_different_erratic_run() -> None:
    a = run_scenario("erratic", source="mocap", mode="aware", seed=3, duration_s=6.0)
    c = run_scenario("erratic", source="mocap", mode="aware", seed=4, duration_s=6.0)
    assert not np.allclose(a.target_position_ned_m, c.target_position_ned_m)
    assert a.metrics["min_distance"] != c.metrics["min_distance"]


def test_that_lockstep_runs_many_times_faster_than_real_time() -> None:
    r = run_scenario("forward", source="mocap", mode="paper", law="paper", duration_s=6.0)
    # Loose bound against pathological regressions; the CLI prints the real figure. CPU time
    # of this process, so other load on the machine does not make it flaky.
    assert r.metrics["sim_per_cpu"] > 5.0


def test_that_series_and_metrics_are_consistent() -> None:
    r = run_scenario("forward", source="mocap", mode="paper", law="paper", duration_s=6.0)
    m = r.metrics
    assert r.t_s[0] == pytest.approx(0.0) and r.t_s[-1] == pytest.approx(6.0)
    assert r.distance_m[0] == pytest.approx(5.0, abs=1e-6)  # follower starts 5 m behind
    lam = np.linalg.norm(r.target_position_ned_m - r.follower_position_ned_m, axis=1)
    np.testing.assert_allclose(r.distance_m, lam)
    assert m["min_distance"] == pytest.approx(lam.min())
    # Event-driven, as the services: each delivered 120 Hz mocap pose runs the tracker and the
    # filter at once, and the bridge forwards each cmd/safe at once (its 20 Hz is only the
    # keep-alive); the filter's 50 Hz is a deadline, kept relative to its last command.
    assert len(r.setpoint_t_s) == len(r.filter_t_s)
    assert len(r.filter_t_s) > 6.0 * 100
    assert float(np.max(np.diff(r.filter_t_s))) <= 1.0 / 50.0 + 1e-9
    assert m["setpoints_forwarded"] == m["setpoints_total"]  # nothing went stale
    assert 0.0 <= m["filter_active_fraction"] <= 1.0
    assert m["qp_solve_us"]["p50"] > 0.0
    # checked against the filter's bounds (3.5 m/s², 10 m/s³): since 35c69ab the forward
    # target brakes inside them (3.4 m/s², 5.8 m/s³; it used to brake at 6.3 m/s²)
    assert m["target_out_of_bounds"] is False and m["target_bounds_broken"] == []
    stated = trajectories.make_trajectory("forward").bounds.accel_mps2
    assert m["target_observed"]["accel_mps2"] == pytest.approx(stated, rel=1e-2)
    # The filter's output satisfies its own barrier row on the inputs it saw.
    assert m["barrier_row_violation_max_mps"] <= 1e-6
    # Closeness and smoothness, scored by the functions the distributed run uses.
    close, smooth = m["closeness"], m["smoothness"]
    assert close["margin_over_d_min_m"] == pytest.approx(m["mean_distance"] - 3.0, abs=0.05)
    assert close["standoff_error_m"]["rms"] >= abs(close["standoff_error_m"]["mean"])
    vz = r.follower_velocity_ned_mps[:, 2]
    assert smooth["vertical_speed_std_mps"] == pytest.approx(float(np.std(vz)))
    jumps = np.linalg.norm(np.diff(r.filter_u_safe_ned_mps, axis=0), axis=1)
    assert smooth["safe_cmd_jump_mps"]["max"] == pytest.approx(float(jumps.max()))


def test_that_the_clocked_filter_adds_its_ticks_to_the_response() -> None:
    # The before of issue 15: a 50 Hz filter loop makes each sample wait for its next tick.
    clocked = run_scenario("forward", source="mocap", mode="paper", law="paper",
                           duration_s=4.0, filter_overrides={"trigger": "clock"})
    assert len(clocked.filter_t_s) == pytest.approx(4.0 * 50, abs=1)
    assert 0.007 < clocked.metrics["response_time_s"] < 0.005 + 0.02 + 0.005


def test_that_response_time_grows_with_the_source_latency() -> None:
    mocap = run_scenario("forward", source="mocap", mode="paper", law="paper", duration_s=4.0)
    gps = run_scenario("forward", source="gps", mode="paper", law="paper", duration_s=4.0)
    # Event-driven: the sensor latency (mean 5 / 100 ms) and nothing more, within its spread.
    assert 0.004 < mocap.metrics["response_time_s"] < 0.006
    assert 0.095 < gps.metrics["response_time_s"] < 0.110
    assert mocap.metrics["e2e_latency_ms"]["p50"] > 0.0


def test_that_paper_mode_lets_a_target_flying_at_the_follower_close_in() -> None:
    paper = run_scenario("backward", source="mocap", mode="paper", law="paper")
    aware = run_scenario("backward", source="mocap", mode="aware", law="paper")
    # Paper row (target treated as fixed): λ would settle at d_min − 2.5/α = 0.5 m even for a
    # single integrator; with the PX4 lag it gets closer still.
    assert paper.metrics["min_distance"] < D_MIN_M - 2.0
    # The target-velocity aware row keeps it much further away. It still dips below d_min
    # (about 1.6 m here): the row assumes the commanded velocity is achieved at once, and the
    # PX4 velocity loop needs ~1 s to reverse from approaching to fleeing at 2.5 m/s.
    assert aware.metrics["min_distance"] > paper.metrics["min_distance"] + 1.0


def test_that_robust_mode_keeps_d_min_when_the_target_flies_at_the_follower() -> None:
    robust = run_scenario("backward", source="mocap", mode="robust", law="paper")
    assert robust.metrics["min_distance"] >= D_MIN_M


def test_that_a_target_breaking_the_filter_bounds_is_flagged_and_not_scored() -> None:
    # the same erratic target, but a filter configured for a slower one (1.2 m/s): the truth
    # is checked against the filter's bounds, not the trajectory's own claim
    bad = run_scenario(
        "erratic",
        mode="aware",
        seed=1,
        duration_s=6.0,
        filter_overrides={"v_target_max_mps": 1.2},
    )
    good = run_scenario("erratic", mode="aware", seed=1, duration_s=6.0)
    assert bad.metrics["target_out_of_bounds"] is True
    assert bad.metrics["target_bounds_broken"] == ["speed"]
    assert bad.metrics["target_bounds"]["speed_mps"] == 1.2
    assert bad.metrics["target_observed"]["speed_mps"] > 1.2
    assert good.metrics["target_out_of_bounds"] is False
    summary = summarise_montecarlo(
        [JobResult("bad", bad.config, bad.metrics), JobResult("good", good.config, good.metrics)],
        D_MIN_M,
    )
    group = summary["aware/mocap"]
    assert group["runs"] == 2 and group["scored"] == 1 and group["target_out_of_bounds"] == 1
    assert group["target_out_of_bounds_labels"] == ["bad"]


def _outputs(out: Path, kind: str) -> dict:
    for suffix in ("json", "md", "html"):
        assert (out / f"{kind}.{suffix}").stat().st_size > 0
    assert list(out.glob("*.png")), "no plot written"
    assert list(out.glob("runs/*/metrics.json")), "no per-run metrics.json"
    return json.loads((out / f"{kind}.json").read_text())


def test_that_sweep_alpha_writes_its_table_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "alpha"
    rc = main(
        [
            *("alpha", "--alphas", "0.5,1", "--modes", "paper,aware", "--duration", "5"),
            *("--workers", "1", "--no-progress", "--out", str(out)),
        ]
    )
    assert rc == 0
    data = _outputs(out, "alpha")
    assert len(data["runs"]) == 4
    rows = data["table"]["rows"]
    assert [r[0] for r in rows] == ["0.5", "1"]
    assert rows[1][1] == "3.01"  # the paper's Table I value beside ours
    assert "Table I" in (out / "alpha.md").read_text()


def test_that_sweep_latency_writes_its_table_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "latency"
    rc = main(
        [
            *("latency", "--sources", "mocap,gps", "--modes", "paper", "--duration", "4"),
            *("--workers", "1", "--no-progress", "--out", str(out)),
        ]
    )
    assert rc == 0
    data = _outputs(out, "latency")
    rows = {r[0]: r for r in data["table"]["rows"]}
    assert rows["gps"][2] == "0.1090" and rows["mocap"][2] == "0.0156"
    resp = {r["config"]["source"]: r["metrics"]["response_time_s"] for r in data["runs"]}
    assert resp["gps"] > resp["mocap"]
    md = (out / "latency.md").read_text()
    assert "## Closeness and smoothness" in md and "| gps-paper |" in md


def test_that_sweep_montecarlo_runs_in_two_processes(tmp_path: Path) -> None:
    out = tmp_path / "mc"
    argv = ["montecarlo", "--runs", "4", "--sources", "mocap", "--modes", "aware"]
    argv += ["--duration", "4", "--no-progress", "--out", str(out)]
    assert main([*argv, "--workers", "2"]) == 0
    data = _outputs(out, "montecarlo")
    assert len(data["runs"]) == 4
    summary = data["summary"]
    assert set(summary) == {"aware/mocap"}
    assert summary["aware/mocap"]["scored"] + summary["aware/mocap"]["target_out_of_bounds"] == 4
    assert 0.0 <= summary["aware/mocap"]["violation_rate"] <= 1.0
    assert summary["aware/mocap"]["vertical_speed_std_mps"] >= 0.0
    assert summary["aware/mocap"]["safe_cmd_jump_p99_mps_median"] > 0.0
    # Deterministic across process pools: the same seeds give the same per-run metrics.
    out1 = tmp_path / "mc1"
    argv1 = [*argv[:-1], str(out1), "--workers", "1"]
    assert main(argv1) == 0
    again = json.loads((out1 / "montecarlo.json").read_text())
    mins = [r["metrics"]["min_distance"] for r in data["runs"]]
    assert mins == [r["metrics"]["min_distance"] for r in again["runs"]]


def test_that_bad_arguments_exit_with_usage_error() -> None:
    with pytest.raises(SystemExit) as exc:
        main(["montecarlo", "--runs", "2", "--modes", "paper,bogus"])
    assert exc.value.code == 2


@pytest.mark.fast
def test_that_the_montecarlo_draws_3d_targets_by_default_and_level_on_request() -> None:
    from services.lockstep.sweep import _parser
    from services.lockstep.sweeps import _montecarlo_job

    args = _parser().parse_args(["montecarlo", "--runs", "2"])
    job = _montecarlo_job(args, 3, "gps", "robust")
    assert job.scenario == "replay" and job.kwargs["seed"] == 3
    start_z = job.kwargs["trajectory"].sample(0.0).position_ned_m[2]
    again = _montecarlo_job(args, 3, "gps", "robust").kwargs["trajectory"]
    assert again.sample(0.0).position_ned_m[2] == start_z  # seeded
    level = _parser().parse_args(["montecarlo", "--runs", "2", "--targets", "level"])
    assert _montecarlo_job(level, 3, "gps", "robust").scenario == "erratic"
