"""Tests for the lock-step demo loop."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from services.lockstep.demo import SCENARIOS, main, run_demo, scripted_target

D_MIN_M = 3.0


@pytest.mark.parametrize("mode", ["paper", "aware"])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_each_scenario_runs(scenario: str, mode: str) -> None:
    r = run_demo(scenario, mode)  # type: ignore[arg-type]
    assert r.steps > 100
    assert math.isfinite(r.min_distance_m) and math.isfinite(r.mean_distance_m)
    assert np.all(np.isfinite(r.distances_m))
    assert r.distances_m[0] == pytest.approx(5.0)  # follower starts 5 m behind
    assert r.min_distance_m <= r.mean_distance_m
    assert not any(s.startswith("retreat") for s in r.status_counts)


def test_backward_aware_keeps_d_min_paper_does_not() -> None:
    aware = run_demo("backward", "aware")
    paper = run_demo("backward", "paper")
    assert aware.min_distance_m >= D_MIN_M - 1e-3
    # The paper's fixed-target row lets a 2.5 m/s target close to d_min − 2.5/α.
    assert paper.min_distance_m < D_MIN_M - 1.0
    assert paper.final_distance_m == pytest.approx(D_MIN_M - 2.5, abs=0.05)


def test_forward_target_stops_about_4_5_s_in() -> None:
    target = scripted_target("forward")
    assert np.linalg.norm(target.sample(4.5).velocity_ned_mps) == pytest.approx(0.0, abs=1e-9)
    assert target.sample(3.0).velocity_ned_mps[0] == pytest.approx(3.0)
    # Position is continuous across leg boundaries.
    a, b = target.sample(1.5 - 1e-9).position_ned_m, target.sample(1.5 + 1e-9).position_ned_m
    assert np.linalg.norm(a - b) < 1e-6


def test_main_prints_one_key_value_line_per_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--mode", "both"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 * len(SCENARIOS)
    pattern = re.compile(
        r"^scenario=(forward|backward|turns) mode=(paper|aware) "
        r"min_distance=\d+\.\d{3} mean_distance=\d+\.\d{3}$"
    )
    for line in lines:
        assert pattern.match(line), line


def test_unknown_scenario_is_an_error() -> None:
    with pytest.raises(ValueError, match="'loop'"):
        run_demo("loop")
