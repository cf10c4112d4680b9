"""time_to_resume_s of a fault: measured from the fault's own hold, never the landing's."""

from __future__ import annotations

import numpy as np
import pytest

from schemas import BridgePhase
from services.run.metrics import resume_time_s

pytestmark = pytest.mark.fast

T = 1_700_000_000.0


def status_every_s(phases: list[tuple[float, float, BridgePhase]]) -> list[tuple[float, BridgePhase]]:
    """A bridge status each second over (from, to, phase) spans, as recorded."""
    return [(T + t, ph) for a, b, ph in phases for t in np.arange(a, b, 1.0)]


def failsafe(a: float, b: float) -> list[tuple[float, BridgePhase]]:
    """The autopilot out of OFFBOARD (truth at 100 Hz): a hold."""
    return [(T + t, BridgePhase.HOLD) for t in np.arange(a, b, 0.01)]


def normal(a: float, b: float) -> list[float]:
    return [T + t for t in np.arange(a, b, 0.02)]


def test_that_a_killed_bridge_resumes_and_the_landing_at_the_end_is_not_its_hold() -> None:
    # Bridge killed at 8 s; PX4 leaves OFFBOARD at 8.5 s; the restarted bridge is in FOLLOW at
    # 10.4 s; the run lands at 20 s (AUTO.LAND seen as not-OFFBOARD until the end).
    phases = status_every_s([(0, 8, BridgePhase.FOLLOW), (10.4, 20, BridgePhase.FOLLOW), (20, 35, BridgePhase.LANDING)])
    phases += failsafe(8.5, 10.3) + failsafe(20.2, 35)
    t = resume_time_s(T + 8.0, T + 8.0, phases, normal(0, 8) + normal(10.0, 20))
    assert t == pytest.approx(2.4, abs=0.05)


def test_that_a_filter_kill_resumes_after_the_bridge_hold() -> None:
    phases = status_every_s([(0, 6, BridgePhase.FOLLOW), (7.3, 9.3, BridgePhase.HOLD), (9.3, 20, BridgePhase.FOLLOW)])
    phases += status_every_s([(20, 30, BridgePhase.LANDING)]) + failsafe(20.1, 30)
    t = resume_time_s(T + 6.0, T + 6.0, phases, normal(0, 6) + normal(8.2, 20))
    assert t == pytest.approx(3.3, abs=0.05)


def test_that_a_fault_the_filter_rode_out_resumes_at_its_first_normal_command() -> None:
    phases = status_every_s([(0, 20, BridgePhase.FOLLOW), (20, 30, BridgePhase.LANDING)]) + failsafe(20.1, 30)
    t = resume_time_s(T + 5.0, T + 8.0, phases, normal(0, 5) + normal(8.6, 20))
    assert t == pytest.approx(0.6, abs=0.05)


def test_that_a_fault_never_recovered_from_has_no_resume_time() -> None:
    phases = status_every_s([(0, 6, BridgePhase.FOLLOW), (6.8, 20, BridgePhase.HOLD), (20, 30, BridgePhase.LANDING)])
    assert resume_time_s(T + 6.0, T + 6.0, phases, normal(0, 6)) is None
