"""The bridge's offboard state machine and command gate, in lock-step with a scripted autopilot
view (what PX4 would report)."""

from __future__ import annotations

import pytest

from schemas.models import BridgePhase, NominalLaw
from services.mavlink_bridge.core import (
    ARMING_OFFBOARD_LOSSES_MAX,
    LANDED_IN_AIR,
    LANDED_ON_GROUND,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_LAND,
    TAKEOFF_AIRBORNE_HEIGHT_M,
    AutopilotView,
    BridgeConfig,
    OffboardStateMachine,
    SafeVelocity,
    SetpointSource,
    TakeoffTime,
)
from services.px4_modes import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    decode_px4_custom_mode,
)

pytestmark = pytest.mark.fast

DT = 0.05
T0_UNIX = 1_700_000_000.0


class Loop:
    """Steps the state machine at 20 Hz against a view the test edits like PX4 would."""

    def __init__(self, filter_takeoff: bool = True, **cfg: object) -> None:
        # filter_takeoff: answer each take-off request the way the safety filter does when the
        # climb is safe (passed through, nominal_law TAKEOFF), one tick later. While ARMING it
        # always answers so (the bridge arms only for a cleared climb), unless
        # arming_answer_share says which share of the climb it clears (None: no answer).
        self.filter_takeoff = filter_takeoff
        self.arming_answer_share: float | None = 1.0
        self.sm = OffboardStateMachine(BridgeConfig(**cfg))
        self.ap = AutopilotView(heartbeat_mono_s=0.0, main_mode=PX4_MAIN_AUTO, sub_mode=3,
                                landed_state=LANDED_ON_GROUND, altitude_m=0.0)
        self.t = 0.0
        self.cmd: SafeVelocity | None = None
        self.cmd_arrival = 0.0
        self.sent: list[tuple[float, int, tuple]] = []
        self.outputs = []

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.t += DT
            self.ap.heartbeat_mono_s = self.t
            request = self.outputs[-1].takeoff_request_ned_mps if self.outputs else None
            arming = self.sm.phase is BridgePhase.ARMING
            share = self.arming_answer_share if arming else 1.0 if self.filter_takeoff else None
            if request is not None and share is not None:
                answer = (request[0], request[1], share * request[2])
                self.cmd = SafeVelocity(len(self.outputs), T0_UNIX + self.t - 0.02, 0.5, answer,
                                        T0_UNIX + self.t - 0.05, NominalLaw.TAKEOFF)
                self.cmd_arrival = self.t
            out = self.sm.tick(self.t, T0_UNIX + self.t, self.ap, self.cmd, self.cmd_arrival)
            self.outputs.append(out)
            if arming and out.phase is not BridgePhase.ARMING and not self.filter_takeoff:
                self.cmd = None  # the test answers the take-off from here on
            for c in out.commands:
                self.sent.append((self.t, c.command, c.params))
                self._autopilot_reacts(c.command, c.params)
            if self.ap.armed and out.setpoint_ned_mps[2] < 0 and self.ap.main_mode == 6:
                self.ap.altitude_m = (self.ap.altitude_m or 0) - out.setpoint_ned_mps[2] * DT
                self.ap.landed_state = LANDED_IN_AIR

    def _autopilot_reacts(self, command: int, params: tuple) -> None:
        if command == MAV_CMD_DO_SET_MODE:
            self.ap.main_mode, self.ap.sub_mode = int(params[1]), int(params[2])
        elif command == MAV_CMD_COMPONENT_ARM_DISARM:
            self.ap.armed = params[0] == 1
        elif command == MAV_CMD_NAV_LAND:
            self.ap.main_mode, self.ap.sub_mode = PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND

    def fresh_cmd(self, seq: int, v=(1.0, 0.0, 0.0), age_s: float = 0.02) -> None:
        self.cmd = SafeVelocity(seq, T0_UNIX + self.t - age_s, 0.5, v, T0_UNIX + self.t - 0.1)
        self.cmd_arrival = self.t

    def run_until(self, phase: BridgePhase, max_s: float = 60.0) -> None:
        while self.sm.phase is not phase:
            assert self.t < max_s, f"stuck in {self.sm.phase} ({self.sm.detail})"
            self.step()


def test_that_the_custom_mode_is_decoded_as_px4_packs_it() -> None:
    assert decode_px4_custom_mode((3 << 24) | (4 << 16)) == (4, 3)
    assert decode_px4_custom_mode(6 << 16) == (6, 0)


def test_that_the_bridge_streams_before_offboard_then_arms_takes_off_and_follows() -> None:
    loop = Loop(takeoff_altitude_m=3.0)
    loop.run_until(BridgePhase.OFFBOARD_REQUEST)
    prestream = [o for o in loop.outputs if o.phase is BridgePhase.PRESTREAM]
    assert len(prestream) * DT >= 0.9  # about a second of setpoints before asking for OFFBOARD
    assert all(o.setpoint_ned_mps == (0.0, 0.0, 0.0) for o in prestream)
    loop.run_until(BridgePhase.FOLLOW)
    order = [c for _, c, _ in loop.sent]
    assert order.index(MAV_CMD_DO_SET_MODE) < order.index(MAV_CMD_COMPONENT_ARM_DISARM)
    assert loop.ap.altitude_m is not None and loop.ap.altitude_m >= 2.7
    loop.fresh_cmd(1, (2.0, 0.5, 0.0))
    loop.step()
    assert loop.outputs[-1].setpoint_source is SetpointSource.FILTER
    assert loop.outputs[-1].setpoint_ned_mps == (2.0, 0.5, 0.0)


def test_that_the_take_off_climb_flies_only_as_the_filter_cleared_it() -> None:
    loop = Loop(filter_takeoff=False, takeoff_altitude_m=3.0)
    loop.run_until(BridgePhase.TAKEOFF)
    loop.step(20)
    # No answer from the filter: the bridge asks for its climb but streams zero, and PX4 stays.
    takeoff = [o for o in loop.outputs if o.phase is BridgePhase.TAKEOFF][1:]  # after arming
    assert takeoff and all(o.takeoff_request_ned_mps is not None for o in takeoff)
    assert all(o.takeoff_request_ned_mps[2] < 0 for o in takeoff)  # type: ignore[index]
    assert all(o.setpoint_ned_mps == (0.0, 0.0, 0.0) for o in takeoff)
    assert loop.ap.altitude_m == 0.0
    # A fresh command filtered from the tracker's law is no answer to the take-off request.
    loop.cmd = SafeVelocity(1, T0_UNIX + loop.t, 0.5, (2.0, 0.0, -1.0), T0_UNIX + loop.t,
                            NominalLaw.FOLLOW)
    loop.cmd_arrival = loop.t
    loop.step()
    assert loop.outputs[-1].setpoint_ned_mps == (0.0, 0.0, 0.0)
    assert loop.outputs[-1].setpoint_source is SetpointSource.BRAKE
    # The filter's answer (here: the climb slowed and turned away from a target) is what flies.
    cleared = (-0.8, 0.0, -0.4)
    loop.cmd = SafeVelocity(2, T0_UNIX + loop.t, 0.5, cleared, T0_UNIX + loop.t,
                            NominalLaw.TAKEOFF)
    loop.cmd_arrival = loop.t
    loop.step()
    out = loop.outputs[-1]
    assert out.setpoint_ned_mps == cleared and out.setpoint_source is SetpointSource.FILTER
    assert loop.sm.counters["setpoints.takeoff_filtered"] == 1
    # ... and the climb stops again when the answer goes stale.
    loop.step(10)
    assert loop.outputs[-1].setpoint_ned_mps == (0.0, 0.0, 0.0)
    assert loop.sm.phase is BridgePhase.TAKEOFF


def _answer_takeoff(loop: Loop, climb_share: float) -> None:
    """The filter's answer to the bridge's last take-off request: a sideways escape and this
    share of the climb (a target near the climb)."""
    request = loop.outputs[-1].takeoff_request_ned_mps
    if request is not None:
        loop.cmd = SafeVelocity(len(loop.outputs), T0_UNIX + loop.t, 0.5,
                                (-0.6, 0.0, climb_share * request[2]), T0_UNIX + loop.t,
                                NominalLaw.TAKEOFF)
        loop.cmd_arrival = loop.t


def _fly_takeoff(loop: Loop, for_s: float, climb_share: float | None,
                 altitude_m: float | None = 0.0) -> None:
    """Step TAKEOFF for ``for_s`` (or until it ends) with the filter answering each request
    with ``climb_share`` of the climb (None: no answer) and PX4 held at ``altitude_m`` (None:
    it climbs as asked)."""
    end = loop.t + for_s
    while loop.sm.phase is BridgePhase.TAKEOFF and loop.t < end:
        if climb_share is not None:
            _answer_takeoff(loop, climb_share)
        loop.step()
        if altitude_m is not None:
            loop.ap.altitude_m = altitude_m


def test_that_a_take_off_the_filter_holds_back_on_the_ground_waits_then_fails_naming_it(
) -> None:
    loop = Loop(filter_takeoff=False, takeoff_altitude_m=3.0, takeoff_timeout_s=5.0,
                takeoff_hold_limit_s=12.0)
    loop.run_until(BridgePhase.TAKEOFF)
    entered = loop.t
    # A tenth of the climb, on the ground (PX4 does not lift off on it): past takeoff_timeout_s
    # the bridge still waits, and says who holds the climb.
    _fly_takeoff(loop, 8.0, climb_share=0.1)
    assert loop.sm.phase is BridgePhase.TAKEOFF, loop.sm.detail
    assert loop.sm.detail.startswith("take-off held by the safety filter"), loop.sm.detail
    assert "it clears 0.15 of 1.50 m/s" in loop.sm.detail
    assert loop.sm.takeoff_time_s[TakeoffTime.HELD] > 7.5
    assert loop.sm.takeoff_time_s[TakeoffTime.CLEARED] == 0.0
    # ... and gives up at the hold limit, naming the filter, not PX4.
    _fly_takeoff(loop, 10.0, climb_share=0.1)
    assert loop.sm.phase is BridgePhase.FAILED
    assert "held by the safety filter for 12 s" in loop.sm.detail, loop.sm.detail
    assert "certified distance" in loop.sm.detail
    assert 12.0 < loop.t - entered < 12.2


def test_that_the_bridge_arms_only_for_a_climb_the_filter_clears() -> None:
    # PX4 disarms a vehicle armed on the ground that has not taken off in COM_DISARM_PRFLT
    # (10 s): a take-off the filter holds back waits disarmed, asking for its climb.
    loop = Loop(takeoff_altitude_m=3.0, takeoff_hold_limit_s=30.0)
    loop.arming_answer_share = 0.2
    loop.run_until(BridgePhase.ARMING)
    loop.step(int(15.0 / DT))
    assert loop.sm.phase is BridgePhase.ARMING and not loop.ap.armed
    assert MAV_CMD_COMPONENT_ARM_DISARM not in [c for _, c, _ in loop.sent]
    arming = [o for o in loop.outputs if o.phase is BridgePhase.ARMING]
    assert all(o.takeoff_request_ned_mps == (0.0, 0.0, -1.5) for o in arming[1:])
    assert all(o.setpoint_ned_mps == (0.0, 0.0, 0.0) for o in arming)  # nothing flies yet
    assert loop.sm.detail.startswith("not arming: take-off held by the safety filter 15 s")
    # held time is neither PX4 refusing nor the filter silent (one tick before its first answer)
    assert loop.sm.arming_refused_s == 0.0 and loop.sm.arming_unanswered_s <= DT + 1e-9
    # No answer at all: still not armed, said so, and counted as arming time.
    loop.arming_answer_share = None
    loop.cmd = None
    loop.step(int(2.0 / DT))
    assert not loop.ap.armed and loop.sm.detail.startswith("not arming: no answer"), \
        loop.sm.detail
    assert 1.9 < loop.sm.arming_unanswered_s < 2.1
    # The filter clears the climb: the bridge arms and takes off. The arm wait is PX4's part
    # only (here it arms at the first request), not the filter's.
    loop.arming_answer_share = 1.0
    loop.run_until(BridgePhase.FOLLOW, max_s=loop.t + 10.0)
    assert loop.sm.arm_wait_s is not None and loop.sm.arm_wait_s < 0.1


def test_that_arming_nobody_answers_fails_after_the_arm_timeout_naming_the_filter() -> None:
    loop = Loop(takeoff_altitude_m=3.0, arm_timeout_s=5.0)
    loop.arming_answer_share = None
    loop.run_until(BridgePhase.FAILED, max_s=20.0)
    assert loop.sm.detail.startswith("not armed in 5 s: no answer to the take-off climb for 5 s"), \
        loop.sm.detail
    assert not loop.ap.armed and loop.sm.arm_attempts == 0


def test_that_a_held_take_off_px4_disarms_on_the_ground_is_armed_again_not_failed() -> None:
    loop = Loop(filter_takeoff=False, takeoff_altitude_m=3.0, takeoff_hold_limit_s=25.0)
    loop.run_until(BridgePhase.TAKEOFF)
    _fly_takeoff(loop, 10.0, climb_share=0.1)  # held on the ground for 10 s ...
    # ... and PX4, whose land detector says it never left the ground, disarms it
    loop.ap.armed, loop.ap.landed_state = False, LANDED_ON_GROUND  # (COM_DISARM_PRFLT)
    loop.step()
    assert loop.sm.phase is BridgePhase.ARMING, loop.sm.detail
    assert loop.sm.detail.startswith("PX4 disarmed on the ground after 10 s"), loop.sm.detail
    assert loop.sm.counters["takeoff.rearms"] == 1
    loop.run_until(BridgePhase.TAKEOFF, max_s=loop.t + 3.0)  # the climb is cleared: armed again
    assert loop.ap.armed
    # The books ran on: a climb still held fails at the hold limit of the whole take-off.
    _fly_takeoff(loop, 20.0, climb_share=0.1)
    assert loop.sm.phase is BridgePhase.FAILED
    assert "held by the safety filter for 25 s" in loop.sm.detail, loop.sm.detail


@pytest.mark.parametrize("held_s, share", [(2.0, 0.1), (10.0, 1.0)])
def test_that_a_disarm_on_the_ground_that_is_not_px4s_auto_disarm_of_a_held_take_off_fails(
    held_s: float, share: float
) -> None:
    # 2 s into a held climb: too soon for COM_DISARM_PRFLT, someone disarmed it. A climb the
    # filter cleared: not a held take-off. Either way the bridge does not arm again by itself.
    loop = Loop(filter_takeoff=False, takeoff_altitude_m=3.0)
    loop.run_until(BridgePhase.TAKEOFF)
    _fly_takeoff(loop, held_s, climb_share=share)
    loop.ap.armed, loop.ap.landed_state = False, LANDED_ON_GROUND
    loop.step()
    assert loop.sm.phase is BridgePhase.FAILED and loop.sm.detail == "disarmed during take-off"
    assert loop.sm.counters["takeoff.rearms"] == 0


def test_that_a_vehicle_disarmed_in_the_air_during_take_off_fails_it() -> None:
    loop = Loop(takeoff_altitude_m=10.0)
    loop.run_until(BridgePhase.TAKEOFF)
    _fly_takeoff(loop, 2.0, climb_share=1.0, altitude_m=None)
    assert loop.ap.altitude_m > TAKEOFF_AIRBORNE_HEIGHT_M
    loop.ap.armed = False
    loop.step()
    assert loop.sm.phase is BridgePhase.FAILED and loop.sm.detail == "disarmed during take-off"


def test_that_an_airborne_take_off_the_filter_holds_ends_where_it_is_and_follows() -> None:
    loop = Loop(filter_takeoff=False, takeoff_altitude_m=10.0, takeoff_accept_held_s=2.0)
    loop.run_until(BridgePhase.TAKEOFF)
    _fly_takeoff(loop, 2.5, climb_share=1.0, altitude_m=None)  # cleared: it climbs
    assert loop.sm.phase is BridgePhase.TAKEOFF and loop.ap.altitude_m > 2.0
    held_at = loop.t
    _fly_takeoff(loop, 5.0, climb_share=0.0, altitude_m=None)  # then held, in the air
    assert loop.sm.phase is BridgePhase.FOLLOW, loop.sm.detail
    assert loop.sm.detail.startswith("take-off ended at") and "holds the climb" in loop.sm.detail
    assert 2.0 <= loop.t - held_at < 2.2


def test_that_a_cleared_climb_px4_does_not_fly_fails_the_take_off_after_its_timeout() -> None:
    loop = Loop(takeoff_altitude_m=3.0, takeoff_timeout_s=5.0, takeoff_hold_limit_s=1.0)
    loop.run_until(BridgePhase.TAKEOFF)
    entered = loop.t
    _fly_takeoff(loop, 20.0, climb_share=None)  # Loop's filter passes the climb through
    assert loop.sm.phase is BridgePhase.FAILED
    assert loop.sm.detail.startswith("take-off stuck at 0.0 m: PX4 did not climb"), loop.sm.detail
    assert 5.0 < loop.t - entered < 5.2  # the hold limit (1 s) is not what ended it


def test_that_a_take_off_climb_nobody_answers_fails_after_its_timeout_saying_so() -> None:
    loop = Loop(filter_takeoff=False, takeoff_altitude_m=3.0, takeoff_timeout_s=5.0)
    loop.run_until(BridgePhase.TAKEOFF)
    entered = loop.t
    _fly_takeoff(loop, 2.0, climb_share=None)  # the filter is silent
    assert loop.sm.detail.startswith("no answer to the take-off climb"), loop.sm.detail
    assert "no fresh cmd/safe" in loop.sm.detail
    loop.ap.main_mode, loop.ap.sub_mode = PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER  # PX4 left OFFBOARD
    _fly_takeoff(loop, 0.5, climb_share=1.0)
    assert "not OFFBOARD" in loop.sm.detail, loop.sm.detail
    assert loop.outputs[-1].setpoint_ned_mps == (0.0, 0.0, 0.0)
    _fly_takeoff(loop, 10.0, climb_share=1.0)
    assert loop.sm.phase is BridgePhase.FAILED
    assert loop.sm.detail.startswith("take-off failed at 0.0 m: no answer"), loop.sm.detail
    assert 5.0 < loop.t - entered < 5.2


def test_that_px4_dropping_offboard_again_and_again_while_arming_fails_the_take_off() -> None:
    # PX4 takes OFFBOARD and leaves it before it arms (an RC mode switch, a failsafe): the bridge
    # asks again, a bounded number of times, then fails on the ground rather than flap for good.
    loop = Loop(takeoff_altitude_m=3.0)
    loop.arming_answer_share = 0.0  # the filter holds the climb: the bridge waits to arm
    for n in range(1, ARMING_OFFBOARD_LOSSES_MAX + 1):
        loop.run_until(BridgePhase.ARMING)
        loop.step(3)
        loop.ap.main_mode, loop.ap.sub_mode = PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER
        loop.step()
        assert loop.sm.phase is BridgePhase.OFFBOARD_REQUEST, loop.sm.detail
        assert f"({n} of {ARMING_OFFBOARD_LOSSES_MAX} allowed)" in loop.sm.detail
        assert loop.sm.counters["arming.offboard_lost"] == n
    loop.run_until(BridgePhase.ARMING)
    loop.ap.main_mode, loop.ap.sub_mode = PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER
    loop.step()
    assert loop.sm.phase is BridgePhase.FAILED
    assert loop.sm.detail.startswith(
        f"PX4 left OFFBOARD {ARMING_OFFBOARD_LOSSES_MAX + 1} times while arming"), loop.sm.detail
    assert loop.sm.counters["arming.offboard_lost"] == ARMING_OFFBOARD_LOSSES_MAX + 1
    assert not loop.ap.armed
    assert not any(c == MAV_CMD_COMPONENT_ARM_DISARM and p[0] == 1 for _, c, p in loop.sent)


def test_that_offboard_lost_while_arming_once_is_asked_for_again_and_the_flight_goes_on() -> None:
    loop = Loop(takeoff_altitude_m=3.0)
    loop.arming_answer_share = 0.0
    loop.run_until(BridgePhase.ARMING)
    loop.ap.main_mode, loop.ap.sub_mode = PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER
    loop.step()
    assert loop.sm.phase is BridgePhase.OFFBOARD_REQUEST
    loop.arming_answer_share = 1.0
    loop.run_until(BridgePhase.FOLLOW)
    assert loop.sm.arming_offboard_losses == 1


def test_that_a_stale_command_is_never_forwarded_and_the_bridge_brakes_then_holds() -> None:
    loop = Loop(takeoff_altitude_m=2.0, hold_after_s=1.0)
    loop.run_until(BridgePhase.FOLLOW)
    loop.fresh_cmd(5, age_s=0.5)  # inputs older than the 0.3 s deadline
    loop.step()
    out = loop.outputs[-1]
    assert out.setpoint_source is SetpointSource.BRAKE and out.setpoint_ned_mps == (0, 0, 0)
    assert loop.sm.counters["cmd.stale_blocked"] >= 1
    loop.run_until(BridgePhase.HOLD, max_s=loop.t + 2.0)
    loop.step(3)
    assert loop.ap.main_mode == PX4_MAIN_AUTO and loop.ap.sub_mode == PX4_SUB_AUTO_LOITER
    assert all(o.setpoint_source is not SetpointSource.FILTER for o in loop.outputs[-25:])


def test_that_following_resumes_after_fresh_commands_return() -> None:
    loop = Loop(takeoff_altitude_m=2.0, hold_after_s=0.5, resume_after_s=0.5)
    loop.run_until(BridgePhase.FOLLOW)
    loop.step(20)  # no command at all: brake, then HOLD
    assert loop.sm.phase is BridgePhase.HOLD
    for seq in range(1, 40):
        loop.fresh_cmd(seq)
        loop.step()
        if loop.sm.phase is BridgePhase.FOLLOW:
            break
    assert loop.sm.phase is BridgePhase.FOLLOW and loop.ap.main_mode == PX4_MAIN_OFFBOARD


def test_that_a_replayed_older_command_is_refused() -> None:
    loop = Loop(takeoff_altitude_m=2.0)
    loop.run_until(BridgePhase.FOLLOW)
    loop.fresh_cmd(10, age_s=0.02)
    loop.step()
    loop.fresh_cmd(11, v=(5.0, 0.0, 0.0), age_s=0.2)  # older stamp than the one forwarded
    loop.step()
    assert loop.outputs[-1].setpoint_ned_mps == (0.0, 0.0, 0.0)
    assert loop.sm.counters["cmd.replay_blocked"] >= 1


def test_that_a_restarted_filter_counting_from_one_again_is_followed() -> None:
    loop = Loop(takeoff_altitude_m=2.0)
    loop.run_until(BridgePhase.FOLLOW)
    loop.fresh_cmd(500)
    loop.step()
    loop.fresh_cmd(1, v=(1.5, 0.0, 0.0))  # new process, seq from 1, newer stamp
    loop.step()
    assert loop.outputs[-1].setpoint_ned_mps == (1.5, 0.0, 0.0)


def test_that_arming_is_retried_until_the_autopilot_accepts() -> None:
    loop = Loop(takeoff_altitude_m=2.0, arm_retry_s=0.5)
    loop.run_until(BridgePhase.ARMING)
    refusals = 0
    while loop.sm.phase is BridgePhase.ARMING and loop.t < 30:
        loop.step()
        if loop.ap.armed and loop.t < 5.0:  # the "estimator" is not ready for 5 s
            loop.ap.armed = False
            refusals += 1
            loop.sm.on_statustext("Arming denied: estimator not ready")
    assert refusals >= 3 and loop.sm.phase is BridgePhase.TAKEOFF
    assert "estimator" in loop.sm.arm_refusals[0]


def test_that_arming_gives_up_with_the_autopilots_reasons_after_its_timeout() -> None:
    loop = Loop(arm_timeout_s=3.0)
    loop.run_until(BridgePhase.ARMING)
    while loop.t < 10 and loop.sm.phase is BridgePhase.ARMING:
        loop.step()
        loop.ap.armed = False
        loop.sm.on_statustext("Arming denied: Resolve system health failures first")
    assert loop.sm.phase is BridgePhase.FAILED
    assert "Resolve system health" in loop.sm.detail


def test_that_land_is_requested_and_the_bridge_waits_for_touchdown() -> None:
    loop = Loop(takeoff_altitude_m=2.0)
    loop.run_until(BridgePhase.FOLLOW)
    loop.sm.request_land()
    loop.step()
    assert loop.sm.phase is BridgePhase.LANDING
    assert any(c == MAV_CMD_NAV_LAND for _, c, _ in loop.sent)
    loop.ap.landed_state, loop.ap.armed = LANDED_ON_GROUND, False
    loop.step()
    assert loop.sm.phase is BridgePhase.LANDED


def test_that_a_landing_whose_autopilot_went_silent_on_the_ground_ends_at_the_timeout() -> None:
    # Seen on a stray run: PX4 gone, its last word "on ground, armed"; the bridge asked to
    # disarm every 1.5 s for 2.5 hours and the run waited on it past its own timeout.
    loop = Loop(takeoff_altitude_m=2.0, land_timeout_s=20.0)
    loop.run_until(BridgePhase.FOLLOW)
    loop.sm.request_land()
    loop.step()
    loop.ap.landed_state, loop.ap.armed = LANDED_ON_GROUND, True
    t_land = loop.t
    while loop.sm.phase is BridgePhase.LANDING and loop.t < t_land + 25.0:
        loop.t += DT  # no heartbeat any more, nothing answers the disarm
        loop.sm.tick(loop.t, T0_UNIX + loop.t, loop.ap, None, 0.0)
    assert loop.sm.phase is BridgePhase.FAILED, loop.sm.detail
    assert "landing timed out: autopilot silent" in loop.sm.detail
    assert loop.t - t_land == pytest.approx(20.0, abs=0.2)


def test_that_offboard_is_not_assumed_from_an_accepted_ack() -> None:
    loop = Loop(mode_switch_timeout_s=2.0)
    loop.run_until(BridgePhase.OFFBOARD_REQUEST)
    loop._autopilot_reacts = lambda *a: None  # PX4 acks ACCEPTED but stays in AUTO
    loop.run_until(BridgePhase.FAILED, max_s=loop.t + 3.0)
    assert "OFFBOARD not entered" in loop.sm.detail
    assert sum(1 for _, c, _ in loop.sent if c == MAV_CMD_DO_SET_MODE) >= 2  # it retried


def test_that_a_command_resting_on_an_old_sensor_sample_is_never_forwarded() -> None:
    loop = Loop(takeoff_altitude_m=2.0)
    loop.run_until(BridgePhase.FOLLOW)
    loop.cmd = SafeVelocity(1, T0_UNIX + loop.t, 0.5, (2.0, 0.0, 0.0), T0_UNIX + loop.t - 1.5)
    loop.cmd_arrival = loop.t
    loop.step()
    assert loop.outputs[-1].setpoint_source is SetpointSource.BRAKE
    assert loop.sm.counters["cmd.stale_input_blocked"] == 1


class RefusingLoop(Loop):
    """PX4 before its estimator converged: ARM is answered with a STATUSTEXT and no arming,
    until ``ready_at_s``."""

    def __init__(self, ready_at_s: float, **cfg: object) -> None:
        super().__init__(**cfg)
        self.ready_at_s = ready_at_s

    def _autopilot_reacts(self, command: int, params: tuple) -> None:
        if command == MAV_CMD_COMPONENT_ARM_DISARM and params[0] == 1 and self.t < self.ready_at_s:
            self.sm.on_statustext("Arming denied: Resolve system health failures first")
            return
        super()._autopilot_reacts(command, params)


def test_that_arming_waits_for_px4_saying_why_and_how_long_it_has_left() -> None:
    loop = RefusingLoop(ready_at_s=30.0, takeoff_altitude_m=2.0)
    loop.run_until(BridgePhase.ARMING)
    loop.step(200)  # 10 s of refusals
    assert loop.sm.phase is BridgePhase.ARMING
    assert "Resolve system health failures first" in loop.sm.detail
    assert "/120 s" in loop.sm.detail  # the deadline, stated
    loop.run_until(BridgePhase.TAKEOFF, max_s=40.0)
    assert loop.sm.arm_wait_s is not None and 25.0 < loop.sm.arm_wait_s < 31.0
    assert loop.sm.arm_attempts >= 25


def test_that_arming_gives_up_at_the_deadline_with_px4s_reason() -> None:
    loop = RefusingLoop(ready_at_s=1e9, takeoff_altitude_m=2.0, arm_timeout_s=5.0)
    loop.run_until(BridgePhase.FAILED, max_s=20.0)
    assert "refused to arm for 5 s" in loop.sm.detail
    assert "Resolve system health failures first" in loop.sm.detail


def test_that_the_arming_deadline_outlasts_px4s_slowest_estimator_start() -> None:
    from services.mavlink_bridge.core import ARM_DEADLINE_S

    assert BridgeConfig().arm_timeout_s == ARM_DEADLINE_S >= 90.0  # PX4 refuses for 12-50 s
