"""Pure core of the MAVLink bridge: the offboard state machine and the command gate.

No sockets, no clocks: the shell feeds it what the autopilot said (:class:`AutopilotView`), the
latest safe command with its arrival time, operator requests and ``now``; each :meth:`tick`
returns the one setpoint to stream and the MAVLink commands to send. Everything here follows
PX4's documented offboard behaviour (docs.px4.io, "Offboard Mode"): a setpoint stream must be
running before OFFBOARD is requested and must never stop while in it.

Flight sequence: CONNECTING → PRESTREAM → OFFBOARD_REQUEST → ARMING → TAKEOFF → FOLLOW →
LANDING → LANDED. Side states: HOLD (the safe command went stale: brake, then ask PX4 to hold,
resume when fresh commands return) and FAILED (a step timed out; the bridge asks for hold).

The command gate: a velocity from the safety filter reaches the autopilot only if it is
fresh — its ``stamp`` (when its inputs were true) and its arrival are both within the deadline
— and its stamp does not go back (replay protection). Otherwise the bridge streams zero
velocity (brake) and after ``hold_after_s`` switches PX4 to AUTO.LOITER. The only setpoint
the bridge makes itself is zero (brake/hold). Even the take-off climb is filtered: in TAKEOFF
the bridge asks for its climb (``TickOutput.takeoff_request_ned_mps``, sent to the filter on
``cmd/takeoff``) and streams only a fresh safe command filtered from that request
(``nominal_law`` TAKEOFF), else zero. A target hovering over the take-off spot is kept d_min
away like any other (an unfiltered climb flew real PX4 to 2.77 m of a 3 m d_min).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field

from schemas.models import BridgePhase, NominalLaw
from services.px4_modes import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    px4_mode_name,
)

MAV_CMD_NAV_LAND = 21
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5

LANDED_UNDEFINED = 0
LANDED_ON_GROUND = 1
LANDED_IN_AIR = 2
LANDED_TAKEOFF = 3
LANDED_LANDING = 4


# Stock PX4 v1.15.4 SITL refuses to arm for 12-50 s after boot on a 2-core machine ("Arming
# denied: Resolve system health failures first") until its estimator converges; a real
# vehicle waiting for a GPS fix can take longer. 120 s is 2.4 times the slowest seen.
ARM_DEADLINE_S = 120.0
# The filter "cleared" the take-off climb when its answer climbs at least this share of the
# request. Less is the filter holding the climb back (a target near the climb), not PX4 failing
# to climb: on the ground PX4 does not lift off on a weak climb, and a sideways escape cannot be
# flown there (docs/px4.md, "Taking off near a target").
TAKEOFF_CLEARED_SHARE = 0.5
# Height above the take-off spot from which a held climb may end the take-off where it is: PX4
# reports "in air" as soon as its thrust rises, before the vehicle has moved.
TAKEOFF_AIRBORNE_HEIGHT_M = 1.0
# PX4 disarms a vehicle armed on the ground that has not taken off in COM_DISARM_PRFLT (10 s by
# default). A take-off the filter held (or left unanswered) that long is armed again, at most
# TAKEOFF_REARMS_MAX times; a disarm sooner, or of a climb the filter cleared, is someone's
# decision (an operator, a kill switch, a failsafe) and fails the take-off.
TAKEOFF_REARM_MIN_ARMED_S = 5.0
TAKEOFF_REARMS_MAX = 3
# PX4 leaving OFFBOARD while the bridge waits to arm sends it back to ask for OFFBOARD; each
# request is bounded by mode_switch_timeout_s, but a PX4 that takes OFFBOARD and drops it again
# (an RC switch, a failsafe, the mode rejected after a check) would flap between the two for
# good. The take-off fails on the next loss after this many.
ARMING_OFFBOARD_LOSSES_MAX = 5
# Keywords of the STATUSTEXTs that say why PX4 will not arm (Commander's preflight checks).
ARM_REFUSAL_WORDS = ("arm", "denied", "preflight", "fail", "not ready", "health", "reject")


class BridgeConfig(BaseModel):
    """Bridge behaviour; every deadline is named with the reason it exists."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    setpoint_rate_hz: float = Field(20.0, ge=5.0, le=200.0, description="PX4 needs > 2 Hz")
    prestream_s: float = Field(1.0, ge=0.3, le=10.0, description="stream before OFFBOARD")
    takeoff_altitude_m: float = Field(10.0, gt=0.5, le=120.0, description="above start, m")
    takeoff_climb_mps: float = Field(
        1.5, gt=0.1, le=3.0, description="climb speed (PX4 MPC_TKO_SPEED)"
    )
    takeoff_timeout_s: float = Field(
        40.0, gt=0.0, le=600.0, description="PX4 must reach the altitude within this much time "
        "of a climb the filter cleared or did not answer (a climb it holds back does not count)"
    )
    takeoff_hold_limit_s: float = Field(
        60.0, gt=0.0, le=3600.0, description="on the ground, give up a take-off whose climb the "
        "safety filter has held back this long in all (a target within its certified distance "
        "of the climb)"
    )
    takeoff_accept_held_s: float = Field(
        5.0, gt=0.0, le=60.0, description="airborne, a climb the filter holds back this long in "
        "a row ends the take-off where the vehicle is: FOLLOW, the filter flying it, rather than "
        "PX4's hold"
    )
    auto_takeoff: bool = Field(True, description="arm and take off on start")
    auto_follow: bool = Field(True, description="follow cmd/safe once at altitude")
    cmd_deadline_s: float = Field(
        0.3, gt=0.0, le=5.0, description="a safe command older than this is never forwarded"
    )
    input_deadline_s: float = Field(
        0.8,
        gt=0.0,
        le=10.0,
        description="a command resting on a sensor sample older than this is never forwarded "
        "(the filter's track deadline plus the command deadline)",
    )
    hold_after_s: float = Field(1.0, ge=0.0, le=30.0, description="brake this long, then HOLD")
    resume_after_s: float = Field(
        0.5, ge=0.0, le=30.0, description="fresh commands before resuming"
    )
    ack_timeout_s: float = Field(1.5, gt=0.0, le=10.0, description="per COMMAND_LONG attempt")
    mode_switch_timeout_s: float = Field(5.0, gt=0.0, le=60.0)
    arm_timeout_s: float = Field(
        ARM_DEADLINE_S, gt=0.0, le=600.0, description="see ARM_DEADLINE_S: PX4 refuses to arm "
        "until its estimator converges"
    )
    arm_retry_s: float = Field(1.0, gt=0.0, le=30.0)
    heartbeat_timeout_s: float = Field(3.0, gt=0.0, le=30.0, description="autopilot lost after")
    land_timeout_s: float = Field(60.0, gt=0.0)


class BridgeTrigger(StrEnum):
    """What makes the bridge send a setpoint."""

    COMMAND = "command"  # each new cmd/safe at once; setpoint_rate_hz is the keep-alive
    CLOCK = "clock"  # a fixed-rate loop (the design before issue 15; the e2e bench's floor)


class TakeoffTime(StrEnum):
    """What a tick of TAKEOFF was: the bridge's climb cleared by the filter, held back by it, or
    not answered at all (no fresh take-off answer, or PX4 not in OFFBOARD)."""

    CLEARED = "cleared"
    HELD = "held"
    UNANSWERED = "unanswered"


class SetpointSource(StrEnum):
    FILTER = "filter"  # a fresh cmd/safe velocity
    BRAKE = "brake"  # zero velocity made by the bridge


@dataclass
class AutopilotView:
    """What the autopilot last told us (filled by the shell from MAVLink)."""

    heartbeat_mono_s: float = -math.inf
    armed: bool = False
    main_mode: int = 0
    sub_mode: int = 0
    landed_state: int = LANDED_UNDEFINED
    altitude_m: float | None = None  # -z of LOCAL_POSITION_NED
    statustexts: list[str] = field(default_factory=list)  # newest last, bounded by the shell

    @property
    def mode_name(self) -> str:
        return px4_mode_name(self.main_mode, self.sub_mode)

    def in_mode(self, main: int, sub: int | None = None) -> bool:
        return self.main_mode == main and (sub is None or self.sub_mode == sub)


@dataclass(frozen=True)
class SafeVelocity:
    """The part of a SafeCommand the gate needs."""

    seq: int
    stamp_s: float  # Unix time its inputs were true
    valid_for_s: float
    velocity_ned_mps: tuple[float, float, float]
    input_stamp_s: float
    nominal_law: NominalLaw | None = None  # what the filter filtered (TAKEOFF: our climb)


@dataclass(frozen=True)
class CommandRequest:
    """A COMMAND_LONG for the shell to send (params 1..7)."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    reason: str


@dataclass
class TickOutput:
    phase: BridgePhase
    setpoint_ned_mps: tuple[float, float, float]
    setpoint_source: SetpointSource
    commands: list[CommandRequest]
    forwarded: SafeVelocity | None = None  # the filter command sent this tick, if any
    detail: str = ""
    # TAKEOFF: the climb the bridge asks the filter to clear (the shell sends it on cmd/takeoff)
    takeoff_request_ned_mps: tuple[float, float, float] | None = None


@dataclass
class _Pending:
    request: CommandRequest
    sent_mono_s: float
    result: int | None = None


def set_mode_command(main: int, sub: int = 0, reason: str = "") -> CommandRequest:
    # PX4 reads param2 = main mode and param3 = sub mode, not the packed custom_mode.
    return CommandRequest(
        MAV_CMD_DO_SET_MODE,
        (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub), 0, 0, 0, 0),
        reason or f"set mode {px4_mode_name(main, sub)}",
    )


ARM = CommandRequest(MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), "arm")
DISARM = CommandRequest(MAV_CMD_COMPONENT_ARM_DISARM, (0, 0, 0, 0, 0, 0, 0), "disarm")
LAND = CommandRequest(MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, math.nan, math.nan, math.nan), "land")
HOLD = set_mode_command(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER, "hold (AUTO.LOITER)")
OFFBOARD = set_mode_command(PX4_MAIN_OFFBOARD, 0, "OFFBOARD")
ZERO = (0.0, 0.0, 0.0)


class OffboardStateMachine:
    """The bridge's flight logic; see the module docstring."""

    def __init__(self, config: BridgeConfig) -> None:
        self.config = config
        self.phase = BridgePhase.CONNECTING
        self.detail = ""
        self._phase_mono_s = 0.0
        self._pending: _Pending | None = None
        self._start_altitude_m: float | None = None
        self._last_forwarded_stamp_s = -math.inf
        self._stale_since_mono_s: float | None = None
        self._fresh_since_mono_s: float | None = None
        self._hold_requested = False
        self._land_requested = False
        self._last_arm_attempt_mono_s = -math.inf
        self.arm_refusals: list[str] = []
        self.arm_attempts = 0
        self.arm_last_result: int | None = None
        self.arm_wait_s: float | None = None  # how long PX4 took to accept arming
        # TAKEOFF: the time of each kind, the last tick's, and since when the climb is held
        self.takeoff_time_s: dict[TakeoffTime, float] = dict.fromkeys(TakeoffTime, 0.0)
        # ARMING: the time spent asking PX4 to arm (the climb cleared: PX4 refusing) and
        # waiting for the filter's answer; arm_timeout_s bounds the two together. Time the
        # filter holds the climb counts as held take-off time instead.
        self.arming_refused_s = 0.0
        self.arming_unanswered_s = 0.0
        self.arming_offboard_losses = 0  # this take-off's; ARMING_OFFBOARD_LOSSES_MAX bounds it
        self._takeoff_last_kind: TakeoffTime | None = None
        self._takeoff_tick_mono_s = 0.0
        self._takeoff_held_since_mono_s: float | None = None
        # The parameter check (services/mavlink_bridge/params.py): None while it runs, then
        # "" to fly or the reason not to. The shell sets None at start; without a check, fly.
        self.params_block: str | None = ""
        self.counters: dict[str, int] = {
            "setpoints.filter": 0,
            "setpoints.brake": 0,
            "setpoints.takeoff_filtered": 0,
            "cmd.stale_blocked": 0,
            "cmd.replay_blocked": 0,
            "cmd.future_blocked": 0,
            "cmd.stale_input_blocked": 0,
            "takeoff.rearms": 0,  # PX4 disarmed a held take-off on the ground; armed again
            "arming.offboard_lost": 0,  # PX4 left OFFBOARD while the bridge waited to arm
        }

    # ---- inputs from the shell --------------------------------------------------------------

    def on_ack(self, command: int, result: int) -> None:
        if self._pending is not None and self._pending.request.command == command:
            self._pending.result = result

    def request_land(self) -> None:
        self._land_requested = True

    def request_follow(self) -> None:
        """Operator asks to (re)start following after a HOLD or FAILED."""
        if self.phase in {BridgePhase.HOLD, BridgePhase.FAILED}:
            self._enter(BridgePhase.HOLD, self._phase_mono_s, "operator asked to resume")
            self._stale_since_mono_s = None

    # ---- helpers ----------------------------------------------------------------------------

    def _enter(self, phase: BridgePhase, now_mono_s: float, detail: str = "") -> None:
        self.phase = phase
        self.detail = detail
        self._phase_mono_s = now_mono_s
        self._pending = None
        if phase in (BridgePhase.ARMING, BridgePhase.TAKEOFF):
            # The take-off's books run on through ARMING and TAKEOFF (and a re-arm after PX4
            # disarmed a held take-off): only the first tick of each phase starts at zero.
            self._takeoff_tick_mono_s = now_mono_s
            self._takeoff_held_since_mono_s = None
            self._takeoff_last_kind = None

    def _start_takeoff_books(self) -> None:
        """A new take-off: nothing held, cleared or unanswered yet, no arming time spent."""
        self.takeoff_time_s = dict.fromkeys(TakeoffTime, 0.0)
        self.arming_refused_s = self.arming_unanswered_s = 0.0
        self.arming_offboard_losses = 0

    def _takeoff_climb(self, alt_m: float, start_m: float) -> tuple[float, float, float]:
        """The climb the bridge asks the filter to clear from ``start_m`` up: NED, climbing is
        negative z; slower over the last metre."""
        c = self.config
        error_m = start_m + c.takeoff_altitude_m - alt_m
        return (0.0, 0.0, -min(c.takeoff_climb_mps, max(0.3, error_m)))

    def _in_phase_s(self, now_mono_s: float) -> float:
        return now_mono_s - self._phase_mono_s

    def _count_takeoff_time(self, now_mono_s: float, request: tuple[float, float, float],
                            setpoint: tuple[float, float, float], answered: bool,
                            ap: AutopilotView, arming: bool = False) -> TakeoffTime:
        """Book the time since the last ARMING or TAKEOFF tick by what this tick was (cleared:
        the filter's answer climbs at least TAKEOFF_CLEARED_SHARE of the request) and say it in
        the detail. While ``arming``, only held time is take-off time; the rest is arming
        time (arm_timeout_s bounds it)."""
        dt_s = max(0.0, now_mono_s - self._takeoff_tick_mono_s)
        self._takeoff_tick_mono_s = now_mono_s
        climb_mps, asked_mps = -setpoint[2], -request[2]
        if not answered:
            kind = TakeoffTime.UNANSWERED
        elif climb_mps >= TAKEOFF_CLEARED_SHARE * asked_mps:
            kind = TakeoffTime.CLEARED
        else:
            kind = TakeoffTime.HELD
        self._takeoff_last_kind = kind
        if arming and kind is TakeoffTime.CLEARED:
            self.arming_refused_s += dt_s
        elif arming and kind is TakeoffTime.UNANSWERED:
            self.arming_unanswered_s += dt_s
        else:
            self.takeoff_time_s[kind] += dt_s
        if kind is TakeoffTime.HELD:
            if self._takeoff_held_since_mono_s is None:
                self._takeoff_held_since_mono_s = now_mono_s
        else:
            self._takeoff_held_since_mono_s = None
        t = self.takeoff_time_s[kind]
        not_arming = "not arming: " if arming else ""
        if kind is TakeoffTime.CLEARED:
            self.detail = f"climbing: {t:.0f} s of a climb the filter cleared"
        elif kind is TakeoffTime.HELD:
            self.detail = (f"{not_arming}take-off held by the safety filter {t:.0f} s (it "
                           f"clears {climb_mps:.2f} of {asked_mps:.2f} m/s)")
        else:
            why = ("no fresh cmd/safe for it" if ap.in_mode(PX4_MAIN_OFFBOARD)
                   else f"autopilot in {ap.mode_name}, not OFFBOARD")
            waited_s = self.arming_unanswered_s if arming else t
            self.detail = (f"{not_arming}no answer to the take-off climb for {waited_s:.0f} s "
                           f"({why})")
        return kind

    def _disarmed_for_a_held_takeoff(self, now_mono_s: float, ap: AutopilotView,
                                     height_m: float) -> bool:
        """Whether a disarm in TAKEOFF is PX4's auto-disarm of a take-off the filter held or
        left unanswered on the ground (see TAKEOFF_REARM_MIN_ARMED_S)."""
        return (
            ap.landed_state != LANDED_IN_AIR
            and height_m < TAKEOFF_AIRBORNE_HEIGHT_M
            and self._takeoff_last_kind in (TakeoffTime.HELD, TakeoffTime.UNANSWERED)
            and self._in_phase_s(now_mono_s) >= TAKEOFF_REARM_MIN_ARMED_S
            and self.counters["takeoff.rearms"] < TAKEOFF_REARMS_MAX
        )

    def _arm_tick(self, now_mono_s: float, kind: TakeoffTime,
                  commands: list[CommandRequest]) -> None:
        """ARMING with PX4 in OFFBOARD: ask PX4 to arm while the filter clears the climb; end
        the take-off when the filter has held it too long, or arming (PX4 refusing, or no answer
        from the filter) took too long."""
        c = self.config
        held_s = self.takeoff_time_s[TakeoffTime.HELD]
        if held_s > c.takeoff_hold_limit_s:
            self._enter(BridgePhase.FAILED, now_mono_s, (
                f"take-off held by the safety filter for {held_s:.0f} s on the ground: the "
                "target is within its certified distance of the climb"))
        elif self.arming_refused_s + self.arming_unanswered_s > c.arm_timeout_s:
            if self.arming_refused_s >= self.arming_unanswered_s:
                reasons = "; ".join(dict.fromkeys(self.arm_refusals[-5:])) or "no reason given"
                why = (f"PX4 refused to arm for {self.arming_refused_s:.0f} s of a climb the "
                       f"filter cleared ({self.arm_attempts} attempts): {reasons}")
            else:
                why = (f"not armed in {c.arm_timeout_s:.0f} s: no answer to the take-off climb "
                       f"for {self.arming_unanswered_s:.0f} s (no fresh cmd/safe for it)")
            self._enter(BridgePhase.FAILED, now_mono_s, why)
        elif kind is TakeoffTime.CLEARED:
            if now_mono_s - self._last_arm_attempt_mono_s >= c.arm_retry_s:
                self._last_arm_attempt_mono_s = now_mono_s
                self._pending = None
                self.arm_attempts += 1
                commands += self._command(ARM, now_mono_s)
            why = (
                self.arm_refusals[-1]
                if self.arm_refusals
                else f"ARM refused, MAV_RESULT {self.arm_last_result}"
                if self.arm_last_result is not None
                else "no answer yet"
            )
            spent_s = self.arming_refused_s + self.arming_unanswered_s
            self.detail = (
                f"waiting for PX4 to allow arming {spent_s:.0f}/{c.arm_timeout_s:.0f} s: {why}"
            )

    def _check_takeoff_time(self, now_mono_s: float, alt_m: float, kind: TakeoffTime,
                            ap: AutopilotView) -> None:
        """End a take-off that is not getting anywhere, naming who holds it: PX4 (a climb the
        filter cleared, or no answer at all, past takeoff_timeout_s), or the filter (a held
        climb: on the ground past takeoff_hold_limit_s it fails; airborne, held for
        takeoff_accept_held_s in a row, the take-off ends where the vehicle is)."""
        c = self.config
        t = self.takeoff_time_s
        timed_s = t[TakeoffTime.CLEARED] + t[TakeoffTime.UNANSWERED]  # takeoff_timeout_s counts it
        height_m = alt_m - (self._start_altitude_m or 0.0)
        held_since = self._takeoff_held_since_mono_s
        airborne = ap.landed_state == LANDED_IN_AIR and height_m >= TAKEOFF_AIRBORNE_HEIGHT_M
        if timed_s > c.takeoff_timeout_s:
            why = (
                f"take-off stuck at {alt_m:.1f} m: PX4 did not climb in "
                f"{t[TakeoffTime.CLEARED]:.0f} s of a climb the filter cleared"
                if t[TakeoffTime.CLEARED] >= t[TakeoffTime.UNANSWERED]
                else f"take-off failed at {alt_m:.1f} m: {self.detail}"
            )
            self._enter(BridgePhase.FAILED, now_mono_s, why)
        elif kind is TakeoffTime.HELD and airborne and held_since is not None and (
            now_mono_s - held_since >= c.takeoff_accept_held_s
        ):
            self._enter(
                BridgePhase.FOLLOW if c.auto_follow else BridgePhase.HOLD,
                now_mono_s,
                f"take-off ended at {alt_m:.1f} m: the safety filter holds the climb",
            )
            self._stale_since_mono_s = None
        elif t[TakeoffTime.HELD] > c.takeoff_hold_limit_s:
            self._enter(BridgePhase.FAILED, now_mono_s, (
                f"take-off held by the safety filter for {t[TakeoffTime.HELD]:.0f} s at "
                f"{alt_m:.1f} m: the target is within its certified distance of the climb"))

    def _command(self, request: CommandRequest, now_mono_s: float) -> list[CommandRequest]:
        """Send ``request``, then again every ``ack_timeout_s`` while its effect is not seen
        (an ACCEPTED ACK alone proves nothing: PX4 accepts OFFBOARD and stays in AUTO)."""
        p = self._pending
        if (
            p is not None
            and p.request == request
            and now_mono_s - p.sent_mono_s < self.config.ack_timeout_s
        ):
            return []
        self._pending = _Pending(request, now_mono_s)
        return [request]

    def gate(
        self, cmd: SafeVelocity | None, arrival_mono_s: float, now_mono_s: float, now_unix_s: float
    ) -> SafeVelocity | None:
        """The command gate: the safe command if it may reach the autopilot now, else None."""
        if cmd is None:
            return None
        deadline = min(self.config.cmd_deadline_s, cmd.valid_for_s or self.config.cmd_deadline_s)
        age_s = now_unix_s - cmd.stamp_s
        if age_s > deadline or now_mono_s - arrival_mono_s > deadline:
            self.counters["cmd.stale_blocked"] += 1
            return None
        if now_unix_s - cmd.input_stamp_s > self.config.input_deadline_s:
            self.counters["cmd.stale_input_blocked"] += 1
            return None
        if age_s < -deadline:  # from the future: a clock is wrong; trust nothing
            self.counters["cmd.future_blocked"] += 1
            return None
        # Replay protection by stamp, not seq: a restarted filter counts from 1 again but its
        # stamps move on; a replayed genuine command carries an old stamp.
        if cmd.stamp_s < self._last_forwarded_stamp_s:
            self.counters["cmd.replay_blocked"] += 1
            return None
        if not all(math.isfinite(v) for v in cmd.velocity_ned_mps):
            return None
        return cmd

    # ---- the tick ---------------------------------------------------------------------------

    def tick(
        self,
        now_mono_s: float,
        now_unix_s: float,
        ap: AutopilotView,
        cmd: SafeVelocity | None,
        cmd_arrival_mono_s: float,
    ) -> TickOutput:
        c = self.config
        commands: list[CommandRequest] = []
        setpoint, source = ZERO, SetpointSource.BRAKE
        fresh = self.gate(cmd, cmd_arrival_mono_s, now_mono_s, now_unix_s)
        ap_alive = now_mono_s - ap.heartbeat_mono_s <= c.heartbeat_timeout_s
        forwarded: SafeVelocity | None = None
        takeoff_request: tuple[float, float, float] | None = None

        if self._land_requested and self.phase not in {BridgePhase.LANDING, BridgePhase.LANDED}:
            self._land_requested = False
            if ap.armed:
                self._enter(BridgePhase.LANDING, now_mono_s, "land requested")
            else:
                self._enter(BridgePhase.LANDED, now_mono_s, "land requested while disarmed")

        ph = self.phase
        if ph is BridgePhase.CONNECTING:
            if ap_alive:
                self._enter(BridgePhase.PRESTREAM, now_mono_s, "autopilot heartbeat seen")
        elif ph is BridgePhase.PRESTREAM:
            if self.params_block and not ap.armed:
                self._enter(BridgePhase.FAILED, now_mono_s, f"not taking off: {self.params_block}")
            elif (
                c.auto_takeoff
                and self._in_phase_s(now_mono_s) >= c.prestream_s
                and (self.params_block == "" or ap.armed)  # airborne: resume, check later
            ):
                self._start_takeoff_books()
                self._enter(BridgePhase.OFFBOARD_REQUEST, now_mono_s)
            elif self.params_block is None:
                self.detail = "reading the autopilot's parameters"
        elif ph is BridgePhase.OFFBOARD_REQUEST:
            if ap.in_mode(PX4_MAIN_OFFBOARD):
                self._enter(BridgePhase.ARMING, now_mono_s, "in OFFBOARD")
            elif self._in_phase_s(now_mono_s) > c.mode_switch_timeout_s:
                self._enter(
                    BridgePhase.FAILED, now_mono_s, f"OFFBOARD not entered (mode {ap.mode_name})"
                )
            else:
                commands += self._command(OFFBOARD, now_mono_s)
        elif ph is BridgePhase.ARMING:
            if ap.armed and ap.landed_state == LANDED_IN_AIR:
                # A restarted bridge finds the vehicle flying (PX4 held it): resume, never
                # take off again from the current height.
                self._enter(
                    BridgePhase.FOLLOW if c.auto_follow else BridgePhase.HOLD,
                    now_mono_s,
                    "already airborne: resuming",
                )
                self._stale_since_mono_s = None
            elif ap.armed:
                self._start_altitude_m = ap.altitude_m or 0.0
                if self.arm_wait_s is None:
                    self.arm_wait_s = self.arming_refused_s  # PX4's part, not the filter's
                self._enter(
                    BridgePhase.TAKEOFF,
                    now_mono_s,
                    f"armed after {self.arming_refused_s:.0f} s, {self.arm_attempts} attempts",
                )
            elif not ap.in_mode(PX4_MAIN_OFFBOARD):
                lost = self.arming_offboard_losses
                self.counters["arming.offboard_lost"] += 1
                if lost >= ARMING_OFFBOARD_LOSSES_MAX:
                    self._enter(BridgePhase.FAILED, now_mono_s,
                                f"PX4 left OFFBOARD {lost + 1} times while arming (now in "
                                f"{ap.mode_name}): not taking off")
                else:
                    self.arming_offboard_losses = lost + 1
                    self._enter(BridgePhase.OFFBOARD_REQUEST, now_mono_s,
                                f"left OFFBOARD while arming ({lost + 1} of "
                                f"{ARMING_OFFBOARD_LOSSES_MAX} allowed)")
            else:
                # Arm only for a climb the filter clears: PX4 disarms a vehicle that sits armed
                # on the ground (COM_DISARM_PRFLT, 10 s), so a take-off the filter holds back
                # waits here, disarmed, instead of being disarmed under it.
                alt = ap.altitude_m or 0.0
                takeoff_request = self._takeoff_climb(alt, start_m=alt)
                answered = fresh is not None and fresh.nominal_law is NominalLaw.TAKEOFF
                answer = fresh.velocity_ned_mps if fresh is not None and answered else ZERO
                kind = self._count_takeoff_time(now_mono_s, takeoff_request, answer, answered,
                                                ap, arming=True)
                self._arm_tick(now_mono_s, kind, commands)
        elif ph is BridgePhase.TAKEOFF:
            alt = ap.altitude_m if ap.altitude_m is not None else 0.0
            error = (self._start_altitude_m or 0.0) + c.takeoff_altitude_m - alt
            height_m = alt - (self._start_altitude_m or 0.0)
            if error < 0.3:
                self._enter(
                    BridgePhase.FOLLOW if c.auto_follow else BridgePhase.HOLD,
                    now_mono_s,
                    f"at {alt:.1f} m",
                )
                self._stale_since_mono_s = None
            elif not ap.armed and self._disarmed_for_a_held_takeoff(now_mono_s, ap, height_m):
                # PX4 disarmed a take-off the filter did not let lift off (COM_DISARM_PRFLT). Arm
                # again once the filter clears the climb; the books run on, so the hold limit
                # and the timeouts still bound the whole take-off.
                self.counters["takeoff.rearms"] += 1
                self._enter(BridgePhase.ARMING, now_mono_s,
                            f"PX4 disarmed on the ground after {self._in_phase_s(now_mono_s):.0f} "
                            "s of a held take-off: arming again once the filter clears the climb")
            elif not ap.armed:
                self._enter(BridgePhase.FAILED, now_mono_s, "disarmed during take-off")
            else:
                # Only the filter's answer to this request flies; until it comes, zero (PX4
                # stays put).
                takeoff_request = self._takeoff_climb(alt, self._start_altitude_m or 0.0)
                answered = (
                    fresh is not None
                    and fresh.nominal_law is NominalLaw.TAKEOFF
                    and ap.in_mode(PX4_MAIN_OFFBOARD)
                )
                if answered:
                    setpoint, source, forwarded = (
                        fresh.velocity_ned_mps, SetpointSource.FILTER, fresh
                    )
                    self.counters["setpoints.takeoff_filtered"] += 1
                self._check_takeoff_time(
                    now_mono_s, alt,
                    self._count_takeoff_time(now_mono_s, takeoff_request, setpoint, answered, ap),
                    ap,
                )
        elif ph is BridgePhase.FOLLOW:
            if fresh is not None and ap.in_mode(PX4_MAIN_OFFBOARD):
                setpoint, source, forwarded = fresh.velocity_ned_mps, SetpointSource.FILTER, fresh
                self._stale_since_mono_s = None
            else:
                if self._stale_since_mono_s is None:
                    self._stale_since_mono_s = now_mono_s
                stale_s = now_mono_s - self._stale_since_mono_s
                if not ap.in_mode(PX4_MAIN_OFFBOARD):
                    self._enter(
                        BridgePhase.HOLD, now_mono_s, f"autopilot left OFFBOARD ({ap.mode_name})"
                    )
                elif stale_s >= c.hold_after_s:
                    self._enter(
                        BridgePhase.HOLD, now_mono_s, f"no fresh cmd/safe for {stale_s:.1f} s"
                    )
        elif ph is BridgePhase.HOLD:
            if not ap.in_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER) and not self._fresh_ok(
                fresh, now_mono_s
            ):
                commands += self._command(HOLD, now_mono_s)
            if c.auto_follow and self._fresh_ok(fresh, now_mono_s) and ap.armed:
                if ap.in_mode(PX4_MAIN_OFFBOARD):
                    self._enter(BridgePhase.FOLLOW, now_mono_s, "fresh commands again")
                else:
                    commands += self._command(OFFBOARD, now_mono_s)
        elif ph is BridgePhase.LANDING:
            if ap.landed_state == LANDED_ON_GROUND and not ap.armed:
                self._enter(BridgePhase.LANDED, now_mono_s, "landed and disarmed")
            elif self._in_phase_s(now_mono_s) > c.land_timeout_s:
                # Before the disarm retries: an autopilot that vanished on the ground (its last
                # word "on ground, armed") had the bridge asking to disarm for hours, and the run
                # waiting on it past its own timeout.
                why = "" if ap_alive else ": autopilot silent"
                self._enter(BridgePhase.FAILED, now_mono_s, f"landing timed out{why}")
            elif ap.landed_state == LANDED_ON_GROUND and self._in_phase_s(now_mono_s) > 3.0:
                commands += self._command(DISARM, now_mono_s)
            elif not ap.in_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND):
                commands += self._command(LAND, now_mono_s)
        elif ph is BridgePhase.FAILED and ap.armed and not ap.in_mode(PX4_MAIN_AUTO):
            commands += self._command(HOLD, now_mono_s)

        # Track how long fresh commands have been arriving (for resuming after HOLD).
        if fresh is not None:
            if self._fresh_since_mono_s is None:
                self._fresh_since_mono_s = now_mono_s
        else:
            self._fresh_since_mono_s = None

        if forwarded is not None:
            self._last_forwarded_stamp_s = forwarded.stamp_s
        self.counters[f"setpoints.{source.value}"] += 1
        return TickOutput(
            self.phase, setpoint, source, commands, forwarded, self.detail, takeoff_request
        )

    def _fresh_ok(self, fresh: SafeVelocity | None, now_mono_s: float) -> bool:
        return (
            fresh is not None
            and self._fresh_since_mono_s is not None
            and now_mono_s - self._fresh_since_mono_s >= self.config.resume_after_s
        )

    def on_statustext(self, text: str) -> None:
        lower = text.lower()
        if lower.startswith("disarmed"):
            return  # PX4 saying why it disarmed ("Disarmed by auto disarm") refuses nothing
        if self.phase in (BridgePhase.ARMING, BridgePhase.OFFBOARD_REQUEST) and any(
            w in lower for w in ARM_REFUSAL_WORDS
        ):
            self.arm_refusals.append(text[:120])
            del self.arm_refusals[:-10]

    def on_arm_refused(self, result: int) -> None:
        """A COMMAND_ACK refusing ARM: the reason when PX4 sends no STATUSTEXT."""
        if self.phase is BridgePhase.ARMING:
            self.arm_last_result = result
