"""The robust core carries part of its last correction into the next tick's reference
(``correction_carry``): it damps the tick-to-tick alternation of the nearest certified command
without ever returning an uncertified one (docs/robust-cbf.md, "Smoothness")."""

from __future__ import annotations

import numpy as np
import piqp
import pytest

from schemas.models import CarryRelease
from services.lockstep.scenario import run_scenario
from services.safety_filter.cbf import FilterConfig, FilterInputs, FilterResult, SafetyFilter
from services.safety_filter.filter_types import FilterStatus
from services.safety_filter.node import CommandReplay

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


@pytest.mark.parametrize("periods", [1, 1.5, 2, 5])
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


def test_that_no_part_of_a_correction_is_carried_toward_a_vehicle() -> None:
    """The track jumps: the target is now behind (south of) the follower, so last tick's
    correction (mostly a brake pointing south) would steer at it. Only the part pointing away
    from every vehicle is carried: the southward part is dropped, the sideways part stays."""
    flt = SafetyFilter(FilterConfig(mode="robust", correction_carry=0.9))
    first = flt.filter(_approach(0.0))
    assert first.u_safe_ned_mps[0] < U_DES_NED_MPS[0] - 1.0  # braked: a correction to the south
    behind = FilterInputs(
        np.array([0.0, 0.0, -10.0]),
        np.array([-30.0, 0.0, -10.0]),
        np.zeros(3),
        np.zeros(3),
        follower_velocity_ned_mps=np.zeros(3),
        stamp_s=FilterConfig().tick_s,
    )
    res = flt.filter(behind)
    correction = first.u_safe_ned_mps - U_DES_NED_MPS
    assert res.barrier_satisfied
    assert res.u_safe_ned_mps[0] == pytest.approx(0.0, abs=1e-12)  # nothing toward the target
    np.testing.assert_allclose(res.u_safe_ned_mps[1:], 0.9 * correction[1:], atol=1e-9)


def test_that_a_certified_u_des_is_kept_when_the_carry_alone_breaks_a_limit() -> None:
    """A retreat's correction carried onto a u_des flying away pushes u_ref past the speed
    limit; when nothing near u_ref can be certified (the QP made to fail here), the core
    returns u_des itself, certified, rather than falling back toward an escape."""
    flt = SafetyFilter(FilterConfig(mode="robust", correction_carry=0.9))
    first = flt.filter(FilterInputs(
        np.array([0.0, 0.0, -10.0]),
        np.array([6.0, 0.5, -10.0]),  # closer than the certified set: a full retreat south
        np.array([-1.0, 0.0, 0.0]),
        U_DES_NED_MPS,
        follower_velocity_ned_mps=np.zeros(3),
        stamp_s=0.0,
    ))
    assert first.u_safe_ned_mps[0] < -10.0
    flt._qp.solve = lambda G, h, u: (piqp.PIQP_MAX_ITER_REACHED, None, 0)  # type: ignore[method-assign]
    away_ned_mps = np.array([-5.0, 0.0, 0.0])  # u_ref: −5 − 0.9·19 ≈ −22 m/s, past 12
    res = flt.filter(FilterInputs(
        np.array([0.0, 0.0, -10.0]),
        np.array([200.0, 0.5, -10.0]),
        np.zeros(3),
        away_ned_mps,
        follower_velocity_ned_mps=np.zeros(3),
        stamp_s=FilterConfig().tick_s,
    ))
    assert res.status is FilterStatus.UNCHANGED and res.barrier_satisfied
    np.testing.assert_array_equal(res.u_safe_ned_mps, away_ned_mps)


def test_that_the_replay_and_a_carried_memory_handle_the_carry() -> None:
    cfg = FilterConfig(mode="robust", correction_carry=0.9)
    assert CommandReplay(cfg).filter.config.correction_carry == 0.0  # judges the command itself
    old = SafetyFilter(cfg)
    old.filter(_approach(0.0))
    new = SafetyFilter(cfg)
    new.carry_memory_from(old)
    twin = SafetyFilter(cfg)
    twin.filter(_approach(0.0))
    a, b = new.filter(_far(cfg.tick_s)), twin.filter(_far(cfg.tick_s))
    np.testing.assert_array_equal(a.u_safe_ned_mps, b.u_safe_ned_mps)
    assert a.status is FilterStatus.FILTERED  # the correction came along


def test_that_carrying_the_correction_stops_the_alternation_in_lock_step() -> None:
    """backward / uips: without the carry the nearest certified command alternates approach /
    retreat tick to tick (jump p99 ~4.5 m/s); with it the jumps shrink to under half, every
    command still passes the independent replay and the mean distance grows by < 0.5 m."""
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


def test_that_a_steady_release_holds_the_correction_only_where_flying_the_release_is_uncertified(
) -> None:
    """CarryRelease.STEADY lets the correction decay only where the released reference is
    certified for a follower already flying it. Still charging at a target 8 m ahead, it is
    not: the correction is held, and the result says so ("carry:held"), certified as ever.
    With the target 200 m away it is released exactly as DECAY releases it."""
    tick_s = FilterConfig().tick_s
    for release, held in ((CarryRelease.STEADY, True), (CarryRelease.DECAY, False)):
        flt = SafetyFilter(FilterConfig(mode="robust", carry_release=release))
        first = flt.filter(_approach(0.0))
        nxt = flt.filter(_approach(tick_s))
        assert first.status is nxt.status is FilterStatus.FILTERED
        assert nxt.barrier_satisfied and nxt.certificate_m >= 0.0
        assert ("carry:held" in nxt.active_constraints) is held, (release, nxt.active_constraints)
        far = SafetyFilter(FilterConfig(mode="robust", carry_release=release))
        correction = far.filter(_approach(0.0)).u_safe_ned_mps - U_DES_NED_MPS
        res = far.filter(_far(tick_s))
        assert "carry:held" not in res.active_constraints
        np.testing.assert_allclose(res.u_safe_ned_mps, U_DES_NED_MPS + 0.9 * correction,
                                   atol=1e-9)


def test_that_a_steady_release_smooths_the_command_in_lock_step() -> None:
    """forward / uips: released by β regardless, the reference climbs back to u_des while the
    follower's velocity catches up, and the boundary then drops under the command (a sawtooth,
    jump p99 ~2 m/s); held where flying it would not stay certified, the jumps shrink by a
    third or more, every command still passes the independent replay, and the mean distance
    grows by < 0.5 m."""
    runs = {
        release: run_scenario(
            "forward", source="uips", mode="robust", law="follow", duration_s=15.0,
            filter_overrides={"carry_release": release},
        ).metrics
        for release in CarryRelease
    }
    decay, steady = runs[CarryRelease.DECAY], runs[CarryRelease.STEADY]
    jump = {k: m["smoothness"]["safe_cmd_jump_mps"]["p99"] for k, m in runs.items()}
    assert jump[CarryRelease.STEADY] < 0.67 * jump[CarryRelease.DECAY], jump
    assert steady["barrier_row_violation_max_mps"] == 0.0
    assert steady["violation_time_s"] == 0.0
    assert steady["mean_distance"] < decay["mean_distance"] + 0.5
