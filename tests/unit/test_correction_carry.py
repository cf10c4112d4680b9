"""The robust core carries part of its last correction into the next tick's reference
(``correction_carry``): it damps the tick-to-tick alternation of the nearest certified command
without ever returning an uncertified one (docs/robust-cbf.md, "Smoothness")."""

from __future__ import annotations

import numpy as np
import pytest

from services.lockstep.scenario import run_scenario
from services.safety_filter.cbf import FilterConfig, FilterInputs, FilterResult, SafetyFilter
from services.safety_filter.filter_types import FilterStatus

pytestmark = pytest.mark.fast

U_DES_NED_MPS = np.array([8.0, 0.0, 0.0])


def _approach(stamp_s: float) -> FilterInputs:
    """The target 8 m ahead and closing: the core must correct the 8 m/s charge."""
    return FilterInputs(
        np.array([0.0, 0.0, -10.0]),
        np.array([8.0, 0.5, -10.0]),
        np.array([-1.0, 0.0, 0.0]),
        U_DES_NED_MPS,
        follower_velocity_ned_mps=np.zeros(3),
        stamp_s=stamp_s,
    )


def _far(stamp_s: float) -> FilterInputs:
    """The target 200 m away: u_des (and anything near it) is certified."""
    return FilterInputs(
        np.array([0.0, 0.0, -10.0]),
        np.array([200.0, 0.5, -10.0]),
        np.zeros(3),
        U_DES_NED_MPS,
        follower_velocity_ned_mps=np.zeros(3),
        stamp_s=stamp_s,
    )


def _after_a_correction(beta: float, next_stamp_s: float) -> tuple[FilterResult, FilterResult]:
    flt = SafetyFilter(FilterConfig(mode="robust", correction_carry=beta))
    first = flt.filter(_approach(0.0))
    return first, flt.filter(_far(next_stamp_s))


@pytest.mark.parametrize("periods", [1, 2, 5])
def test_that_the_last_correction_is_carried_and_decays_per_filter_period(periods: int) -> None:
    beta = 0.9
    tick_s = FilterConfig().tick_s
    first, nxt = _after_a_correction(beta, periods * tick_s)
    assert first.status is FilterStatus.FILTERED
    correction = first.u_safe_ned_mps - U_DES_NED_MPS
    assert np.linalg.norm(correction) > 1.0  # the charge was really corrected
    assert nxt.status is FilterStatus.FILTERED  # it differs from u_des: reported as filtered
    assert nxt.barrier_satisfied and nxt.certificate_m >= 0.0
    np.testing.assert_allclose(
        nxt.u_safe_ned_mps, U_DES_NED_MPS + beta**periods * correction, atol=1e-9
    )


def test_that_without_carry_or_long_after_the_core_keeps_u_des_itself() -> None:
    _, none = _after_a_correction(0.0, FilterConfig().tick_s)
    _, later = _after_a_correction(0.9, 30.0)  # 0.9^1500 of it: nothing left
    for res in (none, later):
        assert res.status is FilterStatus.UNCHANGED
        np.testing.assert_array_equal(res.u_safe_ned_mps, U_DES_NED_MPS)


def test_that_a_clock_step_back_carries_nothing() -> None:
    flt = SafetyFilter(FilterConfig(mode="robust", correction_carry=0.9))
    flt.filter(_approach(10.0))
    res = flt.filter(_far(5.0))  # a restarted caller's clock: that correction is not placed
    assert res.status is FilterStatus.UNCHANGED


def test_that_carrying_the_correction_stops_the_alternation_in_lock_step() -> None:
    """backward / uips: without the carry the nearest certified command alternates approach /
    retreat tick to tick (jump p99 ~4.5 m/s); with it the jumps shrink, every command still
    passes the independent replay and the follower is no farther off on average."""
    runs = {
        beta: run_scenario(
            "backward", source="uips", mode="robust", law="follow", duration_s=12.0,
            filter_overrides={"correction_carry": beta},
        ).metrics
        for beta in (0.0, FilterConfig().correction_carry)
    }
    off, on = runs[0.0], runs[FilterConfig().correction_carry]
    assert on["smoothness"]["safe_cmd_jump_mps"]["p99"] < 0.5 * off["smoothness"][
        "safe_cmd_jump_mps"]["p99"]
    assert on["barrier_row_violation_max_mps"] == 0.0
    assert on["violation_time_s"] == 0.0
    assert on["mean_distance"] < off["mean_distance"] + 0.5
