"""Closeness and smoothness figures, against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np

from services.evaluation.closeness import closeness_metrics, smoothness_metrics


def test_that_standoff_error_and_margin_are_time_weighted() -> None:
    t = np.array([0.0, 1.0, 3.0])
    lam = np.array([4.0, 4.0, 6.0])  # 1 s at 4 m, then 2 s ramping to 6 m (mean 5 m)
    got = closeness_metrics(t, lam, standoff_m=4.0, d_min_m=3.0)
    assert math.isclose(got["standoff_error_m"]["mean"], (0 * 1 + 1 * 2) / 3)
    assert math.isclose(got["margin_over_d_min_m"], (1 * 1 + 2 * 2) / 3)
    # rms by the same trapezoid rule on the squared error: (0 + (0 + 4)/2 * 2) / 3
    assert math.isclose(got["standoff_error_m"]["rms"], math.sqrt(4 / 3))


def test_that_a_bobbing_follower_and_a_jumping_command_show_in_the_figures() -> None:
    t = np.linspace(0.0, 10.0, 1001)
    vz = 1.5 * np.sin(2 * np.pi * 1.0 * t)  # ±1.5 m/s at 1 Hz
    z = -10.0 - np.cumsum(vz) * 0.01
    p = np.stack([np.zeros_like(t), np.zeros_like(t), z], axis=1)
    v = np.stack([np.zeros_like(t), np.zeros_like(t), vz], axis=1)
    target = p + np.array([4.0, 0.0, 0.0])
    target[:, 2] = -10.0
    u = np.zeros((501, 3))
    u[::2, 2] = 2.0  # 2 m/s jump every tick
    active = np.ones(501, dtype=bool)
    got = smoothness_metrics(t, v, p, target, np.linspace(0, 10, 501), u, active)
    assert math.isclose(got["vertical_speed_std_mps"], 1.5 / math.sqrt(2), rel_tol=0.02)
    assert got["altitude_excursion_m"] > 0.4
    assert math.isclose(got["safe_cmd_jump_mps"]["p50"], 2.0)
    assert math.isclose(got["filter_active_s"], 10.0)


def test_that_a_level_steady_follower_scores_zero_jitter() -> None:
    t = np.linspace(0.0, 5.0, 51)
    p = np.tile([0.0, 0.0, -10.0], (51, 1))
    v = np.zeros((51, 3))
    u = np.tile([1.0, 0.0, 0.0], (26, 1))
    got = smoothness_metrics(t, v, p, p, np.linspace(0, 5, 26), u, np.zeros(26, dtype=bool))
    assert got["vertical_speed_std_mps"] == 0.0
    assert got["altitude_excursion_m"] == 0.0
    assert got["safe_cmd_jump_mps"]["p99"] == 0.0
    assert got["filter_active_s"] == 0.0
