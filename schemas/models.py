"""Every message as a pydantic v2 model: the one source of every schema.

Conventions (docs/architecture.md "Messages"):

- One local NED frame: x north, y east, z down, metres and m/s; altitude is ``-z``.
- ``stamp`` is Unix time in seconds of when the quantity was *true* (not when it was sent);
  ``seq`` counts messages per publisher.
- Every float is finite: NaN and inf are rejected at the boundary, never passed on.
- Models are frozen and forbid unknown fields, so a typo in a producer is an error, not a
  silently dropped value.

The JSON Schema files in ``schemas/json/`` are exported from these models
(``python -m schemas.export``); never edit them by hand.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import StrEnum
from operator import itemgetter
from typing import Annotated, ClassVar, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints

SCHEMA_NAMESPACE = "safefollow"

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
# Physical quantities are bounded, not only finite: a mutated 1e300 must not reach a filter.
# 1e7 m is 10 000 km; 1e12 m^2 a 1000 km standard deviation.
Coordinate = Annotated[float, Field(ge=-1e7, le=1e7, allow_inf_nan=False)]
CovEntry = Annotated[float, Field(ge=-1e12, le=1e12, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Vec3 = Annotated[
    tuple[Coordinate, Coordinate, Coordinate], Field(description="3-vector, |each| <= 1e7")
]
Name = Annotated[
    str,
    StringConstraints(pattern=r"^[A-Za-z0-9_\-]{1,64}$"),
    Field(description="identifier usable as one key-expression chunk: letters, digits, _ and -"),
]
Stamp = Annotated[
    float,
    Field(
        ge=0.0,
        le=1e10,  # year 2286: anything later is garbage
        allow_inf_nan=False,
        description="Unix time (s) when the quantity was true, not when it was sent",
    ),
]
Seq = Annotated[int, Field(ge=0, lt=2**63, description="per-publisher message counter")]


def as_vec3(v: Sequence[float]) -> tuple[float, float, float]:
    """A numpy 3-vector (or any three numbers) as a message's plain float triple; anything but
    exactly three values raises ValueError. The one copy for every core and shell."""
    x, y, z = v
    return (float(x), float(y), float(z))


# For an n x n row-major matrix: (element getter of its transpose, getter of its diagonal).
_TRANSPOSE_AND_DIAGONAL = {
    n * n: (
        itemgetter(*[j * n + i for i in range(n) for j in range(n)]),
        itemgetter(*range(0, n * n, n + 1)),
    )
    for n in (3, 6)
}


def _symmetric_psd_diag(values: tuple[float, ...]) -> tuple[float, ...]:
    """Reject covariances that are not symmetric or have a negative diagonal."""
    getters = _TRANSPOSE_AND_DIAGONAL.get(len(values))
    # Fast path (C-level tuple compares, ~4x faster than the loop): exactly symmetric with a
    # non-negative diagonal passes the loop below too; anything else gets the loop's verdict.
    if getters is not None and getters[0](values) == values and min(getters[1](values)) >= 0.0:
        return values
    n = math.isqrt(len(values))
    for i in range(n):
        if values[i * n + i] < 0.0:
            raise ValueError(f"covariance diagonal element {i} is negative: {values[i * n + i]}")
        for j in range(i + 1, n):
            a, b = values[i * n + j], values[j * n + i]
            if abs(a - b) > 1e-9 * max(1.0, abs(a), abs(b)):
                raise ValueError(f"covariance not symmetric at ({i},{j}): {a} != {b}")
    return values


def _unit(values: tuple[float, float, float]) -> tuple[float, float, float]:
    norm = math.sqrt(sum(v * v for v in values))
    if abs(norm - 1.0) > 1e-6:
        raise ValueError(f"not a unit vector: |v| = {norm}")
    return values


UnitVec3 = Annotated[
    tuple[Coordinate, Coordinate, Coordinate],
    Field(description="unit 3-vector (|v| = 1 within 1e-6)"),
    AfterValidator(_unit),
]

Cov3 = Annotated[
    tuple[CovEntry, ...],
    Field(min_length=9, max_length=9, description="3x3 covariance, row-major, m^2"),
    AfterValidator(_symmetric_psd_diag),
]
Cov6 = Annotated[
    tuple[CovEntry, ...],
    Field(
        min_length=36,
        max_length=36,
        description="6x6 covariance of [position_ned_m, velocity_ned_mps], row-major",
    ),
    AfterValidator(_symmetric_psd_diag),
]


class Message(BaseModel):
    """Base of every wire message: frozen, strict about unknown fields, finite floats."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    SCHEMA_NAME: ClassVar[str]
    SCHEMA_VERSION: ClassVar[int] = 1

    stamp: Stamp
    seq: Seq = 0

    @classmethod
    def schema_id(cls) -> str:
        """Versioned type name carried with every sample, e.g. ``safefollow.PoseEstimate/v1``."""
        return f"{SCHEMA_NAMESPACE}.{cls.SCHEMA_NAME}/v{cls.SCHEMA_VERSION}"


class StateSource(StrEnum):
    SIM = "sim"  # ground truth from the simulator
    AUTOPILOT = "autopilot"  # the autopilot's own estimate (LOCAL_POSITION_NED)


class Scenario(StrEnum):
    """The target paths the sim and the lock-step fly (``replay`` flies a track file)."""

    FORWARD = "forward"
    BACKWARD = "backward"
    TURNS = "turns"
    ERRATIC = "erratic"
    REPLAY = "replay"


class NominalLaw(StrEnum):
    """What produced a nominal command (``VelocityCommand.law``): the tracker's following laws,
    or the bridge's take-off climb (filtered like any other nominal)."""

    PAPER = "paper"  # u_des = k·r, the paper's law: no stand-off
    FOLLOW = "follow"  # hold the stand-off behind the target, with its velocity fed forward
    TAKEOFF = "takeoff"  # the bridge's vertical climb to its take-off altitude


class LocalisationSource(StrEnum):
    """The simulated localisation sources (a real one publishes under its own name, e.g. the
    MAVLink adapter's ``mavlink``: message ``source`` fields stay names)."""

    GPS = "gps"
    MOCAP = "mocap"
    UIPS = "uips"


class TargetState(StrEnum):
    """Where the simulated target is in its trajectory (its ``VehicleState.mode``)."""

    WAITING = "waiting"  # on the ground until the follower holds its take-off altitude
    FLYING = "flying"
    FINISHED = "finished"  # past the trajectory's end: it holds its last state


class VehicleState(Message):
    """Full state of one vehicle: sim ground truth (`truth`) or autopilot telemetry."""

    SCHEMA_NAME: ClassVar[str] = "VehicleState"

    vehicle: Name
    source: StateSource
    position_ned_m: Vec3
    velocity_ned_mps: Vec3
    acceleration_ned_mps2: Vec3 = (0.0, 0.0, 0.0)
    attitude_rpy_rad: Vec3 = Field(
        default=(0.0, 0.0, 0.0), description="roll, pitch, yaw (rad), body FRD w.r.t. NED"
    )
    armed: bool | None = Field(default=None, description="autopilot armed; None if unknown")
    # A string on the wire: a PX4 mode name for an autopilot, a TargetState for the sim target.
    mode: str | None = Field(
        default=None,
        max_length=32,
        description="autopilot flight mode (follower) or TargetState value (simulated target)",
    )
    landed_state: Literal["unknown", "on_ground", "in_air", "takeoff", "landing"] = "unknown"


class PoseEstimate(Message):
    """One position measurement of one vehicle by one localisation source."""

    SCHEMA_NAME: ClassVar[str] = "PoseEstimate"

    vehicle: Name
    source: Name = Field(description="localisation source: gps, mocap, uips, mavlink, ...")
    position_ned_m: Vec3
    covariance_ned_m2: Cov3 = Field(description="measurement covariance, 3x3 row-major, m^2")
    bias_covariance_ned_m2: Cov3 | None = Field(
        default=None,
        description="the part of covariance_ned_m2 that is a slowly varying bias, the same in "
        "consecutive samples (filtering does not average it out); none: all of it is white",
    )
    velocity_ned_mps: Vec3 | None = Field(default=None, description="if the source measures it")
    sent_at: Stamp | None = Field(
        default=None, description="Unix time (s) the adapter published it (for latency)"
    )


class TrackState(Message):
    """The tracker's estimate of a vehicle, predicted to ``stamp``."""

    SCHEMA_NAME: ClassVar[str] = "TrackState"

    follower: Name
    target: Name
    source: Name = Field(description="localisation source the track was built from")
    position_ned_m: Vec3
    velocity_ned_mps: Vec3
    covariance: Cov6
    newest_measurement_stamp: Stamp
    measurement_age_s: NonNegFloat = Field(description="stamp - newest_measurement_stamp (s)")
    oldest_input_stamp: Stamp = Field(
        description="stamp of the localisation sample this estimate rests on (for e2e latency)"
    )


class VelocityCommand(Message):
    """Nominal (unfiltered) follower velocity command from the following law."""

    SCHEMA_NAME: ClassVar[str] = "VelocityCommand"

    follower: Name
    velocity_ned_mps: Vec3
    law: NominalLaw = Field(description="nominal law that produced it")
    input_stamp: Stamp = Field(description="stamp of the oldest input it was computed from")


class FilterStatus(StrEnum):
    UNCHANGED = "unchanged"  # u_des already safe, passed through exactly
    FILTERED = "filtered"  # QP modified u_des
    RETREAT_COINCIDENT = "retreat_coincident"  # vehicles at one point: climb (deterministic)
    RETREAT_INFEASIBLE = "retreat_infeasible"  # constraints could not all hold: best retreat
    RETREAT_SOLVER_ERROR = "retreat_solver_error"
    RETREAT_BAD_INPUT = "retreat_bad_input"
    BRAKE_STALE_INPUT = "brake_stale_input"  # an input is older than its deadline

    @property
    def is_retreat(self) -> bool:
        return self.value.startswith("retreat")


class SolverOutcome(StrEnum):
    """Who made a ``cmd/safe`` and how: the core (its barrier held or not), the stale-track
    retreat through the core, or the node's own brake without the core."""

    OK = "ok"  # the core computed it and its barrier holds
    BARRIER_UNSATISFIABLE = "barrier_unsatisfiable"  # the core computed its best retreat
    STALE_TRACK_RETREAT = "stale_track_retreat"  # robust: the core, from an aged track
    NOT_RUN_STALE_INPUT = "not_run_stale_input"  # the node braked: an input is stale
    NOT_RUN_NODE_ERROR = "not_run_node_error"  # the node failed: the shell sent zero velocity

    @property
    def computed_by_core(self) -> bool:
        return self in (
            SolverOutcome.OK,
            SolverOutcome.BARRIER_UNSATISFIABLE,
            SolverOutcome.STALE_TRACK_RETREAT,
        )


class FilterMode(StrEnum):
    """Which barrier row the safety filter keeps (services/safety_filter/cbf.py)."""

    PAPER = "paper"  # the paper's row: the target treated as fixed
    AWARE = "aware"  # the target's estimated velocity in the row
    ROBUST = "robust"  # margins for lag, estimate error, target bounds (docs/robust-cbf.md)


class CarryRelease(StrEnum):
    """How the robust core lets go of the correction it carries (``correction_carry``)."""

    # β per filter period, always: the reference climbs back to u_des while the follower's
    # velocity, a second behind its command, builds up toward the target; when they meet the
    # boundary drops under the command (a sawtooth, docs/robust-cbf.md "Smoothness").
    DECAY = "decay"
    # β per period only where the released reference is certified for a follower already
    # flying it (its velocity and the commands in flight equal to it); else half of the
    # release, else the whole correction is kept this tick. The reference stops climbing back
    # where more of it would not stay certified once the follower has caught up; what is kept
    # is not checked that way and does not decay while the check fails (every command is
    # certified on the true state as always).
    STEADY = "steady"


class FilterTrigger(StrEnum):
    """What makes the safety filter compute a command (services/safety_filter/service.py)."""

    TRACK = "track"  # each new track at once (with its nominal); rate_hz is the deadline
    CLOCK = "clock"  # a fixed-rate loop at rate_hz (the design before issue 15)


PositiveFloat = Annotated[float, Field(gt=0.0, le=1e6, allow_inf_nan=False)]


class FilterParameters(BaseModel):
    """The safety parameters a filter instance is using, as it reports them (in its
    ``ServiceStatus``): what a run records as the configuration, never the launcher's intent."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    mode: FilterMode
    d_min_m: PositiveFloat
    alpha_per_s: PositiveFloat
    robust_alpha_per_s: PositiveFloat
    k_sigma_pos: NonNegFloat
    k_sigma_vel: NonNegFloat
    v_target_max_mps: PositiveFloat = Field(description="configured bound on |target velocity|")
    a_target_max_mps2: PositiveFloat = Field(description="configured bound on |target accel|")
    j_target_max_mps3: PositiveFloat = Field(description="configured bound on |target jerk|")
    a_target_used_mps2: PositiveFloat = Field(
        description="acceleration bound the barrier plans with now (widened when the track "
        "breaks the configured one)"
    )
    v_target_used_mps: PositiveFloat = Field(
        description="speed bound the barrier plans with now (widened like the acceleration)"
    )
    target_out_of_bounds: bool = Field(description="the track breaks a configured bound now")
    out_of_bounds_ticks: int = Field(ge=0, description="ticks with the track out of bounds")
    v_target_seen_mps: NonNegFloat = Field(
        description="largest target speed the track has shown with confidence (lower bound)"
    )
    a_target_seen_mps2: NonNegFloat = Field(
        description="largest target acceleration the track has shown with confidence"
    )
    v_xy_max_mps: PositiveFloat | None = Field(
        default=None, description="horizontal speed limit the filter plans with (MPC_XY_VEL_MAX)"
    )
    v_z_up_max_mps: PositiveFloat | None = Field(
        default=None, description="climb speed limit the filter plans with (MPC_Z_VEL_MAX_UP)"
    )
    v_z_dn_max_mps: PositiveFloat | None = Field(
        default=None, description="descent speed limit the filter plans with (MPC_Z_VEL_MAX_DN)"
    )
    limits_from_autopilot: tuple[Name, ...] = Field(
        default=(), max_length=16,
        description="the PX4 parameters the limits above were read from (empty: configured)",
    )
    rate_hz: PositiveFloat | None = Field(
        default=None,
        description="trigger=track: the deadline rate (a command at least this often); "
        "trigger=clock: the tick rate",
    )
    trigger: FilterTrigger | None = Field(
        default=None, description="what makes the filter compute a command"
    )
    dead_time_s: PositiveFloat | None = Field(
        default=None, description="command-to-vehicle dead time the robust core plans with"
    )
    correction_carry: NonNegFloat | None = Field(
        default=None, lt=1.0,
        description="share of its last correction the robust core carries per filter period",
    )
    carry_release: CarryRelease | None = Field(
        default=None, description="how the robust core lets go of the correction it carries"
    )


class SafeCommand(Message):
    """The only command the MAVLink bridge acts on: the safety filter's output."""

    SCHEMA_NAME: ClassVar[str] = "SafeCommand"

    follower: Name
    velocity_ned_mps: Vec3
    desired_velocity_ned_mps: Vec3 = Field(description="u_des the filter started from")
    nominal_law: NominalLaw | None = Field(
        default=None,
        description="the law of the nominal command u_des came from (None: the filter made its "
        "own, braking or retreating); the bridge takes off only on commands filtered from its "
        "take-off climb",
    )
    filter_mode: FilterMode
    target_out_of_bounds: bool = Field(
        default=False, description="the track breaks the filter's configured target bounds"
    )
    a_target_used_mps2: PositiveFloat | None = Field(
        default=None,
        description="target acceleration bound the barrier planned this command with (m/s²; "
        "above the configured one while a breach widens it)",
    )
    status: FilterStatus
    h_m: FiniteFloat = Field(description="barrier value lambda - d_min (m)")
    active_constraints: tuple[Annotated[str, StringConstraints(max_length=64)], ...] = Field(
        default=(), max_length=256, description="names of the constraint rows at equality"
    )
    solver_status: SolverOutcome
    stale_inputs: tuple[Name, ...] = Field(
        default=(), max_length=8, description="the inputs older than their deadline"
    )
    solve_time_us: NonNegFloat
    input_ages_s: dict[Name, NonNegFloat] = Field(
        default_factory=dict, description="age of each input at the tick (s)"
    )
    input_stamp: Stamp = Field(description="stamp of the oldest sensor sample it rests on")
    valid_for_s: NonNegFloat = Field(
        default=0.5, description="the bridge must not use it after stamp + valid_for_s"
    )
    track_seq: Seq | None = Field(default=None, description="seq of the TrackState used")
    state_seq: Seq | None = Field(default=None, description="seq of the follower state used")
    certificate_m: FiniteFloat | None = Field(
        default=None,
        description="robust: the backup certificate, m past d_min the escape keeps (>= 0: "
        "certified); None in paper/aware and for the node's own brakes",
    )
    backup_escape_ned: UnitVec3 | None = Field(
        default=None,
        description="robust: unit direction of the backup escape that certified the command "
        "(the next tick tries it first; a replay of the command starts from it)",
    )


class ServiceState(StrEnum):
    STARTING = "starting"
    OK = "ok"
    DEGRADED = "degraded"
    FAILED = "failed"
    STOPPING = "stopping"


class BridgePhase(StrEnum):
    """The MAVLink bridge's state machine phase (the only definition; its core uses it)."""

    CONNECTING = "connecting"
    PRESTREAM = "prestream"
    OFFBOARD_REQUEST = "offboard_request"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    FOLLOW = "follow"
    HOLD = "hold"
    LANDING = "landing"
    LANDED = "landed"
    FAILED = "failed"


class ServiceStatus(Message):
    """Periodic health report of one service instance."""

    SCHEMA_NAME: ClassVar[str] = "ServiceStatus"

    service: Name
    instance: Name
    state: ServiceState
    detail: str = Field(default="", max_length=1024)
    uptime_s: NonNegFloat = 0.0
    counters: dict[str, int] = Field(default_factory=dict, max_length=256)
    filter_parameters: FilterParameters | None = Field(
        default=None, description="safety filter only: the parameters it is using"
    )
    # Optional: a status from a peer that predates the field still validates.
    bridge_phase: BridgePhase | None = Field(
        default=None, description="MAVLink bridge only: the phase of its state machine"
    )


class SourceSelection(Message):
    """Which localisation source the follower's tracker uses (put to switch at runtime)."""

    SCHEMA_NAME: ClassVar[str] = "SourceSelection"

    follower: Name
    source: Name
    requested_by: str = Field(default="", max_length=128)


class OperatorRequest(Message):
    """An operator's request to the MAVLink bridge (not a velocity: those come only from the
    safety filter)."""

    SCHEMA_NAME: ClassVar[str] = "OperatorRequest"

    follower: Name
    action: Literal["land", "follow", "hold"]
    requested_by: str = Field(default="", max_length=128)


class FaultCommand(Message):
    """Fault injection (tests and drills): a service applies a message fault to what it
    publishes on keys intersecting ``key_expr`` for ``duration_s`` from receipt."""

    SCHEMA_NAME: ClassVar[str] = "FaultCommand"

    service: Name
    kind: Literal["drop", "delay", "duplicate"]
    key_expr: str = Field(max_length=256, description="zenoh key expression the fault applies to")
    duration_s: NonNegFloat = Field(le=3600.0)
    delay_s: NonNegFloat = Field(default=0.0, le=60.0, description="for kind=delay")
    jitter_s: NonNegFloat = Field(default=0.0, le=60.0, description="random extra delay")


class OriginSource(StrEnum):
    GPS_GLOBAL_ORIGIN = "gps_global_origin"  # the estimator's local-frame origin
    HOME_POSITION = "home_position"  # home minus its local position: the same origin


class GeoOrigin(Message):
    """Where the autopilot's local NED frame is on the Earth, as the autopilot reports it
    (published by the MAVLink bridge; the simulator converts true states against it)."""

    SCHEMA_NAME: ClassVar[str] = "GeoOrigin"

    vehicle: Name
    latitude_deg: float = Field(ge=-90.0, le=90.0, allow_inf_nan=False)
    longitude_deg: float = Field(ge=-180.0, le=180.0, allow_inf_nan=False)
    altitude_amsl_m: float = Field(ge=-1000.0, le=20000.0, allow_inf_nan=False)
    source: OriginSource
    home_ned_m: Vec3 | None = Field(default=None, description="home in the local frame, if known")


class ParamPolicy(StrEnum):
    SET = "set"  # set the required values, then verify by reading back
    WARN = "warn"  # report a difference, fly anyway
    REFUSE = "refuse"  # do not take off while a required value differs


class AutopilotParams(Message):
    """The autopilot's safety-relevant parameters as read back over MAVLink (bridge)."""

    SCHEMA_NAME: ClassVar[str] = "AutopilotParams"

    vehicle: Name
    values: dict[Name, FiniteFloat] = Field(default_factory=dict, max_length=64)
    policy: ParamPolicy
    complete: bool = Field(description="every parameter asked for was read")
    verified: bool = Field(description="every required value is what the autopilot holds")
    problems: tuple[Annotated[str, StringConstraints(max_length=128)], ...] = Field(
        default=(), max_length=64
    )


ALL_MESSAGES: tuple[type[Message], ...] = (
    VehicleState,
    PoseEstimate,
    TrackState,
    VelocityCommand,
    SafeCommand,
    ServiceStatus,
    SourceSelection,
    OperatorRequest,
    FaultCommand,
    GeoOrigin,
    AutopilotParams,
)
