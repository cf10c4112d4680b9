"""One garbage stamp from the future must not shut a newest-by-stamp buffer for good (found by
the fuzz test: a mutated truth stamp stopped the localisation adapter)."""

from __future__ import annotations

import time

from schemas import StateSource, VehicleState
from services.localisation.service import Adapter, LocalisationConfig
from services.runtime import Mailbox
from services.runtime.service import MAX_FUTURE_STAMP_S


def _state(stamp_s: float, north_m: float = 0.0) -> VehicleState:
    return VehicleState(stamp=stamp_s, vehicle="target", source=StateSource.SIM,
                        position_ned_m=(north_m, 0.0, -10.0), velocity_ned_mps=(0.0, 0.0, 0.0))


def test_that_a_mailbox_refuses_a_stamp_from_the_future_and_keeps_taking_newer_samples() -> None:
    box: Mailbox[VehicleState] = Mailbox()
    now = time.time()
    box.put(_state(now + 100 * MAX_FUTURE_STAMP_S))
    assert box.get() is None and box.future_dropped == 1
    box.put(_state(now, 1.0))
    box.put(_state(now + 0.01, 2.0))
    got = box.get()
    assert got is not None and got.position_ned_m[0] == 2.0


def test_that_the_localisation_adapter_keeps_publishing_after_a_stamp_from_the_future() -> None:
    now = time.time()
    adapter = Adapter(LocalisationConfig(source="mocap", vehicles=("target",)), now - 1.0)
    adapter.on_truth(_state(9.9e9), "k")
    assert adapter.future_stamps_refused == 1
    delivered = []
    for i in range(60):  # 0.6 s of 100 Hz truth, stepped as the service's loop does
        t = now + 0.01 * i
        adapter.on_truth(_state(t, 5.0), "k")
        due, _ = adapter.step(t + 0.006)
        delivered += due
    assert len(delivered) > 30
    assert abs(delivered[-1].position_ned_m[0] - 5.0) < 0.05


def test_that_truth_returning_after_a_long_gap_gives_no_burst_of_invented_samples() -> None:
    now = time.time()
    adapter = Adapter(LocalisationConfig(source="mocap", vehicles=("target",)), now - 200.0)
    adapter.on_truth(_state(now - 200.0, 0.0), "k")  # then 200 s without truth
    delivered = []
    for i in range(30):
        t = now + 0.01 * i
        adapter.on_truth(_state(t, 5.0), "k")
        due, _ = adapter.step(t + 0.006)
        delivered += due
    # Nothing interpolated across the gap, nothing from long ago: about 0.3 s of 120 Hz samples.
    assert 20 < len(delivered) < 60
    assert all(m.t_true_s >= now - 0.01 for m in delivered)
    assert all(abs(m.position_ned_m[0] - 5.0) < 0.05 for m in delivered)
