"""A vehicle with (almost) no drag: the saturated phase of the flight model stays exact.

The closed form used to be written with the terminal speed thrust/c_d, which cancels
catastrophically as c_d goes to 0 (``follower_drag_per_s`` 1e-7 put the plan metres off, and
the certificate with it). Both copies (flight_plan._flow and the compiled backup kernel) are
checked against a drag small enough to be the limit of the exact formula.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.safety_filter import flight_plan
from services.safety_filter.cbf import FilterConfig, SafetyFilter
from tests.unit.test_cbf_memory import _inputs

pytestmark = pytest.mark.fast


@pytest.mark.parametrize("drag_per_s", [1e-7, 1e-9, 0.0])
def test_that_the_saturated_flow_is_continuous_as_the_drag_vanishes(drag_per_s: float) -> None:
    ref = FilterConfig(mode="robust", follower_drag_per_s=1e-4)
    low = FilterConfig(mode="robust", follower_drag_per_s=drag_per_s)
    x0, v0, i0 = np.zeros(3), np.array([2.0, -1.0, 0.3]), np.zeros(3)
    u = np.array([-11.0, 4.0, -3.0])  # a demand far beyond the 8 m/s² the plan may count on
    t = np.linspace(0.0, 3.0, 31)
    x_ref, v_ref, _ = flight_plan._flow(ref, x0, v0, i0, u, t)
    x_low, v_low, _ = flight_plan._flow(low, x0, v0, i0, u, t)
    # 1e-4/s of drag moves 3 s of flight by well under a millimetre
    np.testing.assert_allclose(x_low, x_ref, atol=2e-3)
    np.testing.assert_allclose(v_low, v_ref, atol=2e-3)


def test_that_the_certificate_is_continuous_as_the_drag_vanishes() -> None:
    results = []
    for drag in (1e-4, 1e-8):
        flt = SafetyFilter(FilterConfig(mode="robust", follower_drag_per_s=drag))
        results.append([flt.filter(_inputs(k)) for k in range(5)])
    for a, b in zip(*results, strict=True):
        assert a.status == b.status
        assert abs(a.certificate_m - b.certificate_m) < 1e-2
        np.testing.assert_allclose(a.u_safe_ned_mps, b.u_safe_ned_mps, atol=0.05)
