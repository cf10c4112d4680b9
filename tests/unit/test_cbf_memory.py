"""The safety filter core's memory API: what it remembers of the vehicle between ticks (the
commands still in flight through the dead time, last tick's escape), carried over to a new core
and corrected to what actually flew (``carry_memory_from``, ``record_flown``)."""

from __future__ import annotations

import numpy as np

from services.safety_filter.cbf import FilterConfig, FilterInputs, FilterResult, SafetyFilter

ROBUST = FilterConfig(mode="robust")


def _inputs(k: int, stamp_s: float | None = None) -> FilterInputs:
    """Tick k of an approach: target 6 m north, drifting south; the follower asks to charge it
    at 8 m/s but is still reported at hover, so what the core remembers having sent matters.
    ``stamp_s``: the tick's time (None: the fixed-rate clock)."""
    return FilterInputs(
        np.array([0.0, 0.0, -10.0]),
        np.array([6.0 - 0.05 * k, 0.5, -10.0]),
        np.array([-1.0, 0.0, 0.0]),
        np.array([8.0, 0.0, 0.0]),
        follower_velocity_ned_mps=np.zeros(3),
        stamp_s=stamp_s,
    )


def _run(flt: SafetyFilter, ticks: range) -> list[FilterResult]:
    return [flt.filter(_inputs(k)) for k in ticks]


def _same(a: FilterResult, b: FilterResult) -> bool:
    return (
        np.array_equal(a.u_safe_ned_mps, b.u_safe_ned_mps)
        and a.status == b.status
        and np.array_equal([a.certificate_m], [b.certificate_m], equal_nan=True)  # nan: not robust
    )


def test_that_a_core_given_another_cores_memory_continues_it_exactly() -> None:
    old = SafetyFilter(ROBUST)
    _run(old, range(10))
    new = SafetyFilter(ROBUST)
    new.carry_memory_from(old)
    fresh = SafetyFilter(ROBUST)
    assert _same(new.filter(_inputs(10)), old.filter(_inputs(10)))
    assert not _same(fresh.filter(_inputs(10)), new.filter(_inputs(10)))  # the memory counts


def test_that_a_carried_memory_is_a_copy_the_old_core_no_longer_changes() -> None:
    old, twin = SafetyFilter(ROBUST), SafetyFilter(ROBUST)
    _run(old, range(10))
    _run(twin, range(10))
    new = SafetyFilter(ROBUST)
    new.carry_memory_from(old)
    _run(old, range(10, 20))  # the old core flies on; the new one must not see it
    assert _same(new.filter(_inputs(10)), twin.filter(_inputs(10)))


def test_that_record_flown_replaces_the_command_the_core_remembers_sending() -> None:
    a, b, c = SafetyFilter(ROBUST), SafetyFilter(ROBUST), SafetyFilter(ROBUST)
    for k in range(10):
        ra, rb = a.filter(_inputs(k)), b.filter(_inputs(k))
        c.filter(_inputs(k))
        b.record_flown(rb.u_safe_ned_mps)  # what it sent: no change
        c.record_flown(np.array([-3.0, 0.0, 0.0]))  # flew away instead
        assert _same(ra, rb)
    ra, rb, rc = (f.filter(_inputs(10)) for f in (a, b, c))
    assert _same(ra, rb)
    assert not _same(ra, rc)


def test_that_record_flown_on_a_core_without_memory_changes_nothing() -> None:
    paper = FilterConfig(mode="paper")
    a, b = SafetyFilter(paper), SafetyFilter(paper)
    b.record_flown(np.array([5.0, 5.0, 0.0]))  # before any tick, and paper keeps no memory
    for k in range(5):
        ra, rb = a.filter(_inputs(k)), b.filter(_inputs(k))
        b.record_flown(np.array([5.0, 5.0, 0.0]))
        assert _same(ra, rb)
    fresh = SafetyFilter(ROBUST)
    fresh.record_flown(np.zeros(3))  # robust, nothing remembered yet: a no-op
    assert _same(fresh.filter(_inputs(0)), SafetyFilter(ROBUST).filter(_inputs(0)))
