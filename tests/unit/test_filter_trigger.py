"""The track-triggered filter shell: woken by a track, it waits for the nominal the tracker
computed from that track (same seq, published right after it), and never hangs without one."""

from __future__ import annotations

import threading
import time

import pytest

from schemas import TrackState, VelocityCommand
from services.runtime.channels import Mailbox
from services.safety_filter.service import wait_for_nominal

pytestmark = pytest.mark.fast


def _track(seq: int) -> TrackState:
    now = time.time()
    return TrackState(stamp=now, seq=seq, follower="follower", target="target", source="mocap",
                      position_ned_m=(5.0, 0.0, -10.0), velocity_ned_mps=(0.0, 0.0, 0.0),
                      covariance=tuple(0.01 * float(i == j) for i in range(6) for j in range(6)),
                      newest_measurement_stamp=now, measurement_age_s=0.0,
                      oldest_input_stamp=now)


def _desired(seq: int) -> VelocityCommand:
    now = time.time()
    return VelocityCommand(stamp=now, seq=seq, follower="follower",
                           velocity_ned_mps=(1.0, 0.0, 0.0), law="follow", input_stamp=now)


def test_that_a_step_waits_for_the_nominal_of_its_track() -> None:
    box: Mailbox[VelocityCommand] = Mailbox()
    box.put(_desired(6))  # the previous track's nominal
    threading.Timer(0.05, lambda: box.put(_desired(7))).start()
    wait_for_nominal(_track(7), box, wait_s=5.0)
    got = box.get()
    assert got is not None and got.seq == 7  # it woke on the put, long before 5 s


def test_that_a_missing_nominal_does_not_hold_the_step() -> None:
    box: Mailbox[VelocityCommand] = Mailbox()
    box.put(_desired(3))
    t0 = time.monotonic()
    wait_for_nominal(_track(4), box, wait_s=0.01)  # the tracker had no follower state
    assert time.monotonic() - t0 < 2.0  # returns at its deadline, with the older nominal
    t0 = time.monotonic()
    wait_for_nominal(None, box, wait_s=60.0)  # no track: nothing to wait for
    wait_for_nominal(_track(3), box, wait_s=60.0)  # already there: no wait
    assert time.monotonic() - t0 < 2.0  # neither waited for its 60 s
