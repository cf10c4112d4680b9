"""The tracker publishes on each fused sample, not on a clock (a real process over zenoh).

The tracker runs with ``--rate 1``: its deadline is one second. The test feeds it mocap poses
every 100 ms (and fresh follower telemetry), so an event-driven tracker puts out a track (and a
``cmd/desired``) resting on nearly every pose, while a 1 Hz clock could show at most a few. After
the poses stop, the deadline alone keeps predicted tracks coming about once a second. The
``trigger = "clock"`` configuration (the old fixed-rate loop) is run the same way to show the
test tells the two apart. Bounds are loose (half the poses; the tracker may batch two samples
when the machine is loaded), so the verdict does not depend on machine load.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh

from schemas import (
    Keys,
    PoseEstimate,
    StateSource,
    TrackState,
    VehicleState,
    VelocityCommand,
    decode,
    encode,
    encoding_for,
)
from tests.support import Collector, ServiceProcess, wait_for

pytestmark = pytest.mark.timeout(120)

KEYS = Keys()
TARGET, FOLLOWER = "target", "follower"
N_POSES = 30
POSE_PERIOD_S = 0.1
STARTUP_S = 30.0  # a service process takes 1-3 s to start; far more on a loaded 2-core VM


def _pose(seq: int, stamp: float) -> PoseEstimate:
    return PoseEstimate(
        stamp=stamp, seq=seq, vehicle=TARGET, source="mocap",
        position_ned_m=(5.0 + 1.0 * seq * POSE_PERIOD_S, 0.0, -10.0),
        covariance_ned_m2=(1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-4), sent_at=stamp,
    )


def _telemetry(seq: int, stamp: float) -> VehicleState:
    return VehicleState(
        stamp=stamp, seq=seq, vehicle=FOLLOWER, source=StateSource.AUTOPILOT,
        position_ned_m=(0.0, 0.0, -10.0), velocity_ned_mps=(0.0, 0.0, 0.0),
    )


def _collect(session: zenoh.Session, key: str, model: type) -> tuple[Collector, object]:
    col = Collector()
    sub = session.declare_subscriber(
        key, lambda s: col.add(decode(s.payload.to_bytes(), model))
    )
    return col, sub


def _run(tmp_path: Path, zsession: zenoh.Session, endpoint: str, trigger: str) -> dict[str, object]:
    config = tmp_path / f"tracker-{trigger}.toml"
    config.write_text(f'[tracker]\ntrigger = "{trigger}"\n')
    tracks, sub_t = _collect(zsession, KEYS.track(FOLLOWER, TARGET), TrackState)
    desired, sub_d = _collect(zsession, KEYS.cmd_desired(FOLLOWER), VelocityCommand)
    proc = ServiceProcess(
        ["service", "tracker", "--source", "mocap", "--rate", "1", "--config", str(config),
         "--connect", endpoint, "--instance", f"tracker-{trigger}"],
        tmp_path / f"tracker-{trigger}.log",
    )
    pose_pub = zsession.declare_publisher(KEYS.pose(TARGET, "mocap"))
    telem_pub = zsession.declare_publisher(KEYS.telemetry(FOLLOWER))
    try:
        # Until the tracker is up, a first pose every 0.5 s (it initialises on one of them).
        seq = 0

        def started() -> bool:
            nonlocal seq
            if proc.proc.poll() is not None:
                raise AssertionError(f"tracker exited:\n{proc.log_text()[-3000:]}")
            seq += 1
            now = time.time()
            telem_pub.put(encode(_telemetry(seq, now)), encoding=encoding_for(VehicleState))
            pose_pub.put(encode(_pose(0, now)), encoding=encoding_for(PoseEstimate))
            return bool(tracks.snapshot())

        wait_for(started, STARTUP_S, "a first track", poll_s=0.5)
        time.sleep(1.2)  # past the first deadline, so the clock loop has a settled phase
        stamps = []
        for i in range(1, N_POSES + 1):
            now = time.time()
            telem_pub.put(encode(_telemetry(seq + i, now)), encoding=encoding_for(VehicleState))
            pose_pub.put(encode(_pose(i, now)), encoding=encoding_for(PoseEstimate))
            stamps.append(now)
            time.sleep(POSE_PERIOD_S)
        t_last_pose = time.time()
        time.sleep(3.5)  # deadline-only tracks (rate 1 Hz)
        rc, _ = proc.terminate(timeout_s=5.0)
        assert rc == 0, proc.log_text()[-3000:]
    finally:
        proc.terminate(timeout_s=5.0)
        for s in (sub_t, sub_d, pose_pub, telem_pub):
            s.undeclare()  # type: ignore[attr-defined]
    fed = set(stamps)
    all_tracks: list[TrackState] = tracks.snapshot()
    resting = {t.newest_measurement_stamp for t in all_tracks} & fed
    after = [t for t in all_tracks if t.stamp > t_last_pose + 0.05]
    return {"resting_on_fed_poses": len(resting), "tracks_after_poses": after,
            "desired_while_fed": sum(1 for d in desired.snapshot()
                                     if stamps[0] <= d.stamp <= t_last_pose + 0.05)}


def test_that_each_fused_pose_publishes_a_track_and_a_desired_command_at_once(
    tmp_path: Path, zsession: zenoh.Session, zenoh_endpoint: str
) -> None:
    got = _run(tmp_path, zsession, zenoh_endpoint, "measurement")
    # A 1 Hz clock could rest at most ~4 tracks on these 30 poses; events rest one on each.
    assert got["resting_on_fed_poses"] >= N_POSES // 2, got
    assert got["desired_while_fed"] >= N_POSES // 2, got
    # The deadline still publishes predicted tracks once the poses stop (1 Hz, 3.5 s).
    after = got["tracks_after_poses"]
    assert isinstance(after, list) and 2 <= len(after) <= 5, after
    assert len({t.newest_measurement_stamp for t in after}) == 1  # no new measurement...
    ages = [t.measurement_age_s for t in after]
    assert ages == sorted(ages) and ages[-1] > ages[0]  # ...and it ages visibly


def test_that_the_clock_trigger_publishes_only_at_its_rate(
    tmp_path: Path, zsession: zenoh.Session, zenoh_endpoint: str
) -> None:
    got = _run(tmp_path, zsession, zenoh_endpoint, "clock")
    assert got["resting_on_fed_poses"] <= 5, got
