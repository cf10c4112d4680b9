"""The robust core on an event-driven filter (issue 15): each command is planned by its issue
time. A command issued at t acts from t + dead time, so what flies through the dead time is the
last command issued before now − dead time, then each later one from its own time on. On a
regular clock this is exactly the fixed-rate plan; at other times it is the same closed-form
loop, segment by segment."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.safety_filter import flight_plan
from services.safety_filter.cbf import FilterConfig, SafetyFilter
from tests.unit.test_cbf_memory import _inputs

pytestmark = pytest.mark.fast

# the segment times below are worked out by hand for a 0.3 s dead time
ROBUST = FilterConfig(mode="robust", dead_time_s=0.3)
P_F = np.array([0.0, 0.0, -10.0])
V_F = np.array([1.0, 0.5, -0.2])


def _commands(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.normal(size=3) * 3.0 for _ in range(n)]


def _reference_x(config: FilterConfig, cmds: np.ndarray, lengths: np.ndarray,
                 taus: np.ndarray) -> np.ndarray:
    """Positions at ``taus``: the linear loop stepped in ≤ 1 ms steps of its closed form,
    segment after segment, independently of the plan's maps and indexing."""
    out = []
    for tau in taus:
        x, v, i = P_F.copy(), V_F.copy(), config.follower_drag_per_s * V_F
        start = 0.0
        for u_raw, length in zip(cmds, lengths, strict=True):
            span = min(length, tau - start)
            if span <= 0.0:
                break
            u = flight_plan._clamp_setpoint(config, u_raw)
            n = int(np.ceil(span / 1e-3))
            for _ in range(n):
                x, v, i = flight_plan._flow_linear(config, x, v, i, u, np.array(span / n))
            start += length
        out.append(x.copy())
    return np.array(out)


def test_that_a_regular_clock_gives_the_fixed_rate_plan_exactly() -> None:
    hist = _commands(15)
    now_s = 100.0
    issued = [now_s - (15 - k) * ROBUST.tick_s for k in range(15)]
    fixed = flight_plan._Plan(ROBUST, P_F, V_F, hist)
    timed = flight_plan._Plan(ROBUST, P_F, V_F, hist, issued, now_s)
    np.testing.assert_array_equal(fixed.x_hist, timed.x_hist)
    np.testing.assert_array_equal(fixed.state_c0, timed.state_c0)


def test_that_irregular_issue_times_are_flown_segment_by_segment() -> None:
    # GPS-like: commands 0.1 s apart, one 7 ms after another (a track, then a deadline).
    hist = _commands(5, seed=1)
    now_s = 50.0
    issued = [now_s - 0.41, now_s - 0.25, now_s - 0.15, now_s - 0.143, now_s - 0.05]
    plan = flight_plan._Plan(ROBUST, P_F, V_F, hist, issued, now_s)
    cmds, lengths = flight_plan.dead_time_segments(ROBUST, V_F, hist, issued, now_s)
    # in force at τ = 0: the one issued 0.41 s ago; the rest take over at t − (now − 0.3)
    np.testing.assert_array_equal(cmds[0], hist[0])
    np.testing.assert_allclose(np.cumsum(lengths)[:-1], [0.05, 0.15, 0.157, 0.25])
    assert np.sum(lengths) == pytest.approx(ROBUST.dead_time_s)
    inside = plan.taus[plan.taus < ROBUST.dead_time_s - 1e-12]
    np.testing.assert_allclose(plan.x_hist, _reference_x(ROBUST, cmds, lengths, inside),
                               atol=1e-9)
    end = _reference_x(ROBUST, cmds, lengths, np.array([ROBUST.dead_time_s]))[0]
    np.testing.assert_allclose(plan.x_c0, end, atol=1e-9)


def test_that_an_unknown_past_is_the_current_velocity_kept() -> None:
    cmds, lengths = flight_plan.dead_time_segments(ROBUST, V_F, [], [], 10.0)
    np.testing.assert_array_equal(cmds, [V_F])
    np.testing.assert_array_equal(lengths, [ROBUST.dead_time_s])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.001, 0.2), min_size=1, max_size=40), st.integers(0, 10_000))
def test_that_segments_tile_the_dead_time_in_issue_order(gaps: list[float], seed: int) -> None:
    now_s = 1000.0
    issued = list(now_s - np.cumsum(gaps)[::-1])
    hist = _commands(len(issued), seed)
    cmds, lengths = flight_plan.dead_time_segments(ROBUST, V_F, hist, issued, now_s)
    assert np.all(lengths >= -1e-12)
    assert np.sum(lengths) == pytest.approx(ROBUST.dead_time_s)
    late = [u for t, u in zip(issued, hist, strict=True) if t > now_s - ROBUST.dead_time_s + 1e-9]
    np.testing.assert_array_equal(cmds[1:], np.array(late).reshape(-1, 3))


def test_that_stamps_on_the_clock_decide_as_the_fixed_rate_core() -> None:
    clocked, stamped = SafetyFilter(ROBUST), SafetyFilter(ROBUST)
    for k in range(25):
        a = clocked.filter(_inputs(k, None))
        b = stamped.filter(_inputs(k, 7.0 + k * ROBUST.tick_s))
        # the same plan; the times differ only in their last bits (7 + k·tick against k·tick)
        np.testing.assert_allclose(a.u_safe_ned_mps, b.u_safe_ned_mps, atol=1e-9)
        assert a.status == b.status


def test_that_the_memory_keeps_one_dead_time_and_the_command_in_force_before_it() -> None:
    flt = SafetyFilter(ROBUST)
    for k in range(200):  # 1 s at 200 Hz
        flt.filter(_inputs(k % 20, k * 0.005))
    times = [t for t, _ in flt._history]
    now_s = 199 * 0.005
    assert times[0] <= now_s - ROBUST.dead_time_s < times[1]
    assert len(times) == round(ROBUST.dead_time_s / 0.005) + 1


def test_that_a_stamp_before_the_last_starts_the_memory_afresh() -> None:
    flt, fresh = SafetyFilter(ROBUST), SafetyFilter(ROBUST)
    for k in range(10):
        flt.filter(_inputs(k, 20.0 + 0.02 * k))
    fresh.prefer_escape(flt._last_escape)  # the escape tried first is not about time
    a = flt.filter(_inputs(3, 5.0))  # the caller's clock stepped back
    b = fresh.filter(_inputs(3, 5.0))
    np.testing.assert_array_equal(a.u_safe_ned_mps, b.u_safe_ned_mps)
    assert [t for t, _ in flt._history] == [5.0]


def test_that_a_non_finite_stamp_is_bad_input_not_a_crash() -> None:
    res = SafetyFilter(ROBUST).filter(_inputs(0, float("nan")))
    assert res.status.value == "retreat_bad_input"
