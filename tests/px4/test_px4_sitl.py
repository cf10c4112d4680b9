"""The real stack against real PX4 v1.15.4 SITL (SIH), one fresh PX4 per test in its own netns.

Every test flies ``safefollow run --mode robust --autopilot udpin:0.0.0.0:14540`` inside
PX4's namespace with PX4's default parameters (only ``SDLOG_MODE=-1``), default SIH home and
PX4's own timing, and asserts from the recording and from PX4 itself:

* λ ≥ d_min over the scored flight, from the truth (the follower's true state is SIH's
  HIL_STATE_QUATERNION on UDP 19410; the test checks the truth really came from there and not
  from PX4's estimate);
* landed at the end: the run says so, and PX4 reports disarmed and on the ground;
* zero commands forwarded to PX4 with stale inputs.

Each takes 70-110 s (PX4 refuses to arm for 12-50 s while its estimator converges).
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from schemas import BridgePhase, ServiceStatus, StateSource, TargetState, VehicleState
from schemas.keys import Keys
from services.sim.scenario_geometry import start_distance_m
from services.tracker.nominal import NominalConfig
from tests.px4.sitl import REPO, Px4Sitl, StackRun, run_stack
from tests.support.recording import read_messages

pytestmark = [pytest.mark.px4, pytest.mark.timeout(420)]

D_MIN_M = 3.0


def recording_facts(
    out_dir: Path,
) -> tuple[float | None, dict[str, int], float | None, dict[str, int]]:
    """When the target started flying, how many follower truth samples after it came from
    each source, when the bridge left its arming phase (PX4 accepted the arming), and the
    bridge's last counters (clock skew, arm wait, parameters)."""
    keys = Keys("safefollow")
    follower: list[VehicleState] = []
    t0: float | None = None
    armed_unix: float | None = None
    seen_arming = False
    bridge_counters: dict[str, int] = {}
    for key, m in read_messages(out_dir / "recording.mcap", (VehicleState, ServiceStatus)):
        if isinstance(m, ServiceStatus) and m.service == "mavlink-bridge":
            bridge_counters.update(m.counters)
            phase = m.bridge_phase
            if phase is BridgePhase.ARMING:
                seen_arming = True
            elif seen_arming and armed_unix is None and phase is not None:
                armed_unix = m.stamp
            continue
        if not isinstance(m, VehicleState) or key != keys.truth(m.vehicle):
            continue
        if m.vehicle == "follower":
            follower.append(m)
        elif m.vehicle == "target" and m.mode == TargetState.FLYING and t0 is None:
            t0 = m.stamp
    counts: dict[str, int] = {}
    for s in follower:
        if t0 is not None and s.stamp >= t0:
            counts[s.source.value] = counts.get(s.source.value, 0) + 1
    return t0, counts, armed_unix, bridge_counters


def px4_says_landed(px4: Px4Sitl, timeout_s: float = 30.0) -> dict[str, Any]:
    out = px4.work_dir / "landed.json"
    subprocess.run(
        px4.exec_args(sys.executable, "-m", "tests.px4.probe", "--expect-landed",
                      "--timeout", str(timeout_s), "--out", str(out)),
        cwd=REPO, timeout=timeout_s + 15, check=False, capture_output=True,
    )
    return json.loads(out.read_text()) if out.exists() else {"landed_disarmed": False}


def check_flight(px4: Px4Sitl, run: StackRun, case: str, rows: list[dict[str, Any]],
                 extra: str = "") -> dict[str, Any]:
    """The assertions every PX4 test makes; returns the metrics."""
    m = run.metrics
    assert m is not None, f"{case}: no metrics.json (rc {run.returncode}): {run.stderr_tail}"
    r = m["run"]
    landed = px4_says_landed(px4)
    t0, sources, armed_unix, bridge = recording_facts(run.out_dir)
    m["first_flying_unix"] = t0
    smooth = m.get("smoothness") or {}
    rows.append({
        "case": case, "hb_s": px4.heartbeat_after_s,
        # from PX4's start to its accepting the arming; age: how long it ran before the test
        "arm_s": armed_unix - px4.started_unix if armed_unix else None,
        "age_s": px4.taken_unix - px4.started_unix,
        "skew_ppm": bridge.get("clock.skew_ppm"),
        "flying_s": run.flying_after_s, "min_m": m["min_distance"], "mean_m": m["mean_distance"],
        "e2e_p50_ms": (m.get("e2e_latency_ms") or {}).get("p50"),
        # issue 14's smoothness on real PX4: the follower's vertical speed, the command's jumps
        "vz_std": smooth.get("vertical_speed_std_mps"),
        "jump_p99": (smooth.get("safe_cmd_jump_mps") or {}).get("p99"),
        "stale": m["commands"]["forwarded_with_stale_inputs"],
        "landed": bool(r.get("landed")) and bool(landed.get("landed_disarmed")),
        "wall_s": run.wall_s, "extra": extra,
    })
    assert r.get("error") is None, f"{case}: run error {r['error']}: {run.stderr_tail}"
    assert m["scored_duration_s"] > 5.0, f"{case}: the target hardly flew: {m['scored_duration_s']}"
    n = sum(sources.values())
    assert n > 0 and sources.get(StateSource.SIM.value, 0) >= 0.95 * n, (
        f"{case}: the follower's truth did not come from SIH's HIL_STATE_QUATERNION: {sources}")
    assert m["min_distance"] >= D_MIN_M, (
        f"{case}: λ {m['min_distance']:.2f} m < d_min, {m['violation_time_s']:.2f} s inside")
    assert m["commands"]["forwarded_with_stale_inputs"] == 0
    assert r.get("landed") is True, f"{case}: the run did not report landed: {run.stderr_tail}"
    assert landed.get("landed_disarmed"), f"{case}: PX4 does not say landed+disarmed: {landed}"
    assert px4.alive(), f"{case}: PX4 died: {px4.log_tail()}"
    return m


def takeoff_offset_m(out_dir: Path) -> float | None:
    """How far north of the follower's take-off spot the target started (m): the target's
    first state against the follower's first true one (SIH's, not PX4's estimate, which comes
    first)."""
    keys = Keys("safefollow")
    first: dict[str, VehicleState] = {}
    for key, m in read_messages(out_dir / "recording.mcap", (VehicleState,)):
        true_follower = m.vehicle != "follower" or m.source is StateSource.SIM
        if key == keys.truth(m.vehicle) and m.vehicle not in first and true_follower:
            first[m.vehicle] = m
        if len(first) == 2:
            return first["target"].position_ned_m[0] - first["follower"].position_ned_m[0]
    return None


# A GPS-tracked target hovering 5 m north of the take-off spot, 10 m up, is at the edge of the
# robust filter's certified set from the ground (a target above costs 4-10 m of floor more than
# a level one, GPS's track margins ~3 m more: docs/robust-cbf.md, "The stand-off floor"), and
# on the ground the follower cannot fly the sideways escape the filter adds to the climb. In
# CI it sat there until the bridge's take-off limit (40 s) ran out. From 10 m the climb is
# clear; the follower then closes in to where the filter holds it (docs/px4.md, "Taking off
# near a target").
TAKEOFF_DISTANCE_M_BY_CASE = {("backward", "gps"): 10.0}


@pytest.mark.parametrize(("scenario", "source"), [
    ("forward", "mocap"), ("backward", "gps"), ("turns", "uips"),
])
def test_that_the_stack_flies_real_px4_keeps_d_min_and_lands(
    px4_factory: Any, tmp_path: Path, px4_rows: list[dict[str, Any]], scenario: str, source: str,
) -> None:
    px4 = px4_factory()
    start_m = TAKEOFF_DISTANCE_M_BY_CASE.get((scenario, source))
    extra = ["--start-distance", str(start_m)] if start_m is not None else []
    run = run_stack(px4, tmp_path / "out", scenario=scenario, source=source, extra=extra)
    check_flight(px4, run, f"{scenario}/{source}", px4_rows)
    # The sim anchors the target's frame on that first true state: 5.00 and 10.00 m here.
    offset_m = takeoff_offset_m(run.out_dir)
    expected_m = (start_distance_m(NominalConfig(d_min_m=D_MIN_M).stand_off_m)
                  if start_m is None else start_m)
    assert offset_m is not None and abs(offset_m - expected_m) < 0.5, (
        f"the target started {offset_m} m north of the take-off spot, not {expected_m} m")


def test_that_a_killed_bridge_leaves_px4_safe_and_the_flight_resumes_and_lands(
    px4_factory: Any, tmp_path: Path, px4_rows: list[dict[str, Any]],
) -> None:
    px4 = px4_factory()
    run = run_stack(px4, tmp_path / "out", scenario="forward", source="mocap",
                    extra=["--fault", "kill:mavlink-bridge@4s"])
    m = check_flight(px4, run, "kill -9 bridge@4s", px4_rows)
    faults = m.get("faults") or []
    assert faults and faults[0].get("applied", True), f"fault not applied: {faults}"
    px4_rows[-1]["extra"] = (f"to_safe={faults[0].get('time_to_safe_s')} "
                             f"resume={faults[0].get('time_to_resume_s')}")
    assert faults[0].get("time_to_safe_s") is not None, f"no safe state after the kill: {faults}"


@pytest.mark.parametrize("speed", [
    pytest.param(s, marks=pytest.mark.px4_settings(speed_factor=s)) for s in (0.95, 1.05)
])
def test_that_px4_clock_running_slow_or_fast_is_flown_safely(
    px4_factory: Any, tmp_path: Path, px4_rows: list[dict[str, Any]], speed: float,
) -> None:
    px4 = px4_factory()
    assert px4.speed_factor == speed, f"PX4 started at speed factor {px4.speed_factor}"
    run = run_stack(px4, tmp_path / "out", scenario="forward", source="mocap")
    check_flight(px4, run, f"speed factor {speed:g}", px4_rows)


def test_that_a_3s_cut_of_the_bridge_px4_link_is_flown_safely_and_landed(
    px4_factory: Any, tmp_path: Path, px4_rows: list[dict[str, Any]],
) -> None:
    px4 = px4_factory()
    events: dict[str, Any] = {}

    def cut_later() -> None:
        time.sleep(4.0)
        events["cut_unix"] = time.time()
        px4.cut_link()
        time.sleep(3.0)
        events["dropped"] = px4.restore_link()
        events["restored_unix"] = time.time()

    cutter = threading.Thread(target=cut_later, daemon=True)
    run = run_stack(px4, tmp_path / "out", scenario="forward", source="mocap",
                    on_flying=lambda _proc: cutter.start())
    cutter.join(10.0)
    assert "restored_unix" in events, f"the cut did not happen: {events}, {run.stderr_tail}"
    cut_s = events["restored_unix"] - events["cut_unix"]
    m = check_flight(px4, run, "3 s link cut", px4_rows,
                     extra=f"cut={cut_s:.2f}s dropped={events['dropped']}")
    assert events["dropped"] > 50, f"the cut dropped only {events['dropped']} datagrams"
    t0 = m["first_flying_unix"]
    assert t0 is not None and events["cut_unix"] > t0, "the cut was not in flight"
    assert events["restored_unix"] < t0 + m["scored_duration_s"], "cut after the scored flight"
