"""Pure core of the sim service (no I/O): its config, the target's clock and frame per pair, the
follower as the world reads it, and what each pair publishes on a tick.

``step_pair`` is the tick: the follower's reading (or none) and the time in, both vehicles'
``truth`` out. How the target is started and placed is described in ``service.py``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from schemas import StateSource, TargetState, VehicleState
from schemas.keys import check_chunk
from services.runtime.config import RuntimeSettings
from services.sim.scenario_geometry import FOLLOWER_START_NED_M, SCENARIOS
from services.sim.trajectories import Trajectory

if TYPE_CHECKING:
    from services.sim.mavlink_endpoint import MavlinkUdpEndpoint

log = logging.getLogger("safefollow.sim")


class SimConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    scenario: str = "forward"
    track: str | None = Field(
        None, description="t_s,north_m,east_m,down_m CSV the target flies (scenario replay)"
    )
    start_distance_m: float | None = Field(
        None, gt=0.0, le=1000.0, description="follower start behind the target; None: 5 m"
    )
    seed: int = Field(0, ge=0)
    pairs: int = Field(1, ge=1, le=64, description="follower/target pairs in this world")
    follower: str = "follower"
    target: str = "target"
    truth_rate_hz: float = Field(100.0, ge=10.0, le=1000.0)
    mavlink_local_port: int = Field(14580, ge=1, le=65535, description="pair i uses +10*i")
    mavlink_remote: str = Field("127.0.0.1:14540", description="HOST:PORT; pair i uses PORT+i")
    estimator_ready_delay_s: float = Field(2.0, ge=0.0, le=120.0)
    com_of_loss_t_s: float = Field(
        1.0, ge=0.0, le=60.0, description="PX4 COM_OF_LOSS_T: offboard loss after this (s)"
    )
    com_fail_act_t_s: float = Field(
        1.0, ge=0.0, le=60.0, description="PX4 failsafe action delay after the loss (s)"
    )
    start_tolerance_m: float = Field(1.0, gt=0.0)
    start_hold_s: float = Field(1.0, ge=0.0, description="ready this long before the target flies")
    wind_mean_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wind_gust_std_mps: float = Field(0.0, ge=0.0)
    follower_autopilot: str = Field(
        "internal",
        pattern="^(internal|external)$",
        description="internal: our PX4 emulation flies the follower; external: a real PX4 "
        "(SITL or hardware) or a second sim process does, and this sim is target-only",
    )
    follower_state: str = Field(
        "udpin:0.0.0.0:19410",
        description="external mode: MAVLink link carrying the follower's true state as "
        "HIL_STATE_QUATERNION (PX4 SIH's display port); without it, telemetry is used",
    )
    telemetry_fresh_s: float = Field(
        0.5, gt=0.0, le=10.0, description="autopilot telemetry older than this is not used"
    )
    px4_realities: bool = Field(
        True,
        description="the emulated PX4's clock error, estimate error and pre-fix drift (as real "
        "PX4 SITL shows them); off only to compare with the lock-step model, which has none",
    )
    runtime: RuntimeSettings = RuntimeSettings()

    @field_validator("scenario")
    @classmethod
    def _scenario(cls, value: str) -> str:
        if value not in SCENARIOS:
            raise ValueError(f"scenario {value!r} is not one of {', '.join(SCENARIOS)}")
        return value

    @field_validator("track", mode="before")
    @classmethod
    def _no_track(cls, value: object) -> object:
        return None if value == "" else value  # compose's ${TRACK:-}: no track

    @model_validator(mode="after")
    def _track_is_replay(self) -> SimConfig:
        if self.track is not None and self.scenario != "replay":
            raise ValueError(f"a track is flown as scenario 'replay', not {self.scenario!r}")
        return self

    @field_validator("follower", "target")
    @classmethod
    def _name(cls, value: str) -> str:
        return check_chunk(value, "vehicle")

    @field_validator("mavlink_remote")
    @classmethod
    def _hostport(cls, value: str) -> str:
        host, sep, port = value.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"mavlink_remote {value!r} is not HOST:PORT")
        return value

    @model_validator(mode="after")
    def _external_is_one_pair(self) -> SimConfig:
        if self.follower_autopilot == "external" and self.pairs != 1:
            raise ValueError(f"an external autopilot flies one follower; pairs={self.pairs}")
        return self

    def pair_names(self, i: int) -> tuple[str, str]:
        if i == 0:
            return self.follower, self.target
        return f"{self.follower}-{i + 1}", f"{self.target}-{i + 1}"


# Without the follower's true state this long, the target is placed by the autopilot's estimate.
ANCHOR_TRUTH_WAIT_S = 20.0


class TargetClock:
    """Starts the trajectory once the follower has been ready for ``hold_s``."""

    def __init__(
        self, trajectory: Trajectory, follow_altitude_m: float, tol_m: float, hold_s: float
    ) -> None:
        self.trajectory = trajectory
        self._alt = follow_altitude_m
        self._tol = tol_m
        self._hold_s = hold_s
        self._ready_since: float | None = None
        self.t0_mono: float | None = None

    def update(self, now_mono: float, follower_ready: bool, altitude_m: float) -> None:
        """``altitude_m``: above the follower's take-off point, as the bridge measures it."""
        if self.t0_mono is not None:
            return
        if follower_ready and abs(altitude_m - self._alt) <= self._tol:
            if self._ready_since is None:
                self._ready_since = now_mono
            if now_mono - self._ready_since >= self._hold_s:
                self.t0_mono = now_mono
        else:
            self._ready_since = None

    def phase(self, now_mono: float) -> tuple[TargetState, float]:
        if self.t0_mono is None:
            return TargetState.WAITING, 0.0
        t = now_mono - self.t0_mono
        done = t > self.trajectory.duration_s
        return (TargetState.FINISHED if done else TargetState.FLYING), t


@dataclass
class Pair:
    follower: str
    target: str
    endpoint: MavlinkUdpEndpoint | None  # None: the follower is flown by an external autopilot
    clock: TargetClock
    offset_ned_m: np.ndarray  # the pair's home in the world frame
    # The trajectory's frame in the world: the scenario's follower start (at ground level) +
    # anchor is where the follower stood when first seen. Set once and never moved: a target
    # that jumped would show the tracker a speed it never flew. No target before it is set.
    anchor_ned_m: np.ndarray | None = None
    first_reading_mono: float | None = None
    # where the scenario has the follower start (start_distance_m south of the target's start)
    follower_start_ned_m: tuple[float, float, float] = FOLLOWER_START_NED_M
    takeoff_altitude_m: float | None = None  # estimate (or truth) altitude while on the ground

    def update_anchor(self, f: FollowerReading, now_mono: float) -> None:
        """Anchor on the follower's first true state (the autopilot's estimate only if no
        truth came for ``ANCHOR_TRUTH_WAIT_S``, e.g. hardware without a HIL port)."""
        if self.anchor_ned_m is not None:
            return
        if self.first_reading_mono is None:
            self.first_reading_mono = now_mono
        if f.source is not StateSource.SIM and now_mono - self.first_reading_mono < (
            ANCHOR_TRUTH_WAIT_S
        ):
            return
        start = np.asarray(self.follower_start_ned_m, float)
        if f.landed:
            start[2] = 0.0  # on the ground: the scenario's altitudes are above this point
        self.anchor_ned_m = np.asarray(f.position_ned_m, float) - start
        log.info("%s: target frame anchored at %s (follower %s, %s)", self.target,
                 np.round(self.anchor_ned_m, 2), "landed" if f.landed else "airborne",
                 f.source.value)

    def target_offset_ned_m(self) -> np.ndarray:
        return self.offset_ned_m if self.anchor_ned_m is None else self.anchor_ned_m

    def altitude_above_takeoff_m(self, f: FollowerReading) -> float:
        """The follower's height above where it took off, by the autopilot's estimate when
        there is one (what the bridge climbs by), else by the truth."""
        alt = f.estimate_altitude_m if f.estimate_altitude_m is not None else f.true_altitude_m
        if f.landed and not f.armed:
            self.takeoff_altitude_m = alt
        return alt - (self.takeoff_altitude_m if self.takeoff_altitude_m is not None else 0.0)


@dataclass(frozen=True)
class FollowerReading:
    """The follower's state as the world sees it (NED about the follower's home)."""

    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    acceleration_ned_mps2: np.ndarray
    attitude_rpy_rad: tuple[float, float, float]
    armed: bool
    mode: str
    offboard: bool
    landed: bool
    source: StateSource
    estimate_altitude_m: float | None = None  # the autopilot's own (telemetry), if fresh

    @property
    def true_altitude_m(self) -> float:
        return -float(self.position_ned_m[2])


def _vec(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


@dataclass(frozen=True)
class PairTick:
    """What one pair publishes on one tick."""

    follower_truth: VehicleState | None  # None: no reading of the follower this tick
    target_truth: VehicleState | None  # None: not placed yet (the follower was never seen)
    phase: str  # for the status line: ``unanchored`` or ``<state>:<t_s>``


def step_pair(
    p: Pair, f: FollowerReading | None, *, now_mono_s: float, now_unix_s: float, seq: int
) -> PairTick:
    """One tick of one pair: anchor and start the target by the follower's reading, then
    both vehicles' truth at ``now_unix_s``."""
    follower_truth = None
    if f is not None:
        p.update_anchor(f, now_mono_s)
        # Ready only once the target is placed: its clock must not run while it is not there.
        ready = f.armed and not f.landed and f.offboard and p.anchor_ned_m is not None
        p.clock.update(now_mono_s, ready, p.altitude_above_takeoff_m(f))
        follower_truth = VehicleState(
            stamp=now_unix_s,
            seq=seq,
            vehicle=p.follower,
            source=f.source,
            position_ned_m=_vec(f.position_ned_m),
            velocity_ned_mps=_vec(f.velocity_ned_mps),
            acceleration_ned_mps2=_vec(f.acceleration_ned_mps2),
            attitude_rpy_rad=f.attitude_rpy_rad,
            armed=f.armed,
            mode=f.mode,
            landed_state="on_ground" if f.landed else "in_air",
        )
    phase, t_traj = p.clock.phase(now_mono_s)
    if p.anchor_ned_m is None:  # where the follower is, is not known yet
        return PairTick(follower_truth, None, "unanchored")
    sample = p.clock.trajectory.sample(t_traj)
    target_truth = VehicleState(
        stamp=now_unix_s,
        seq=seq,
        vehicle=p.target,
        source=StateSource.SIM,
        position_ned_m=_vec(sample.position_ned_m + p.target_offset_ned_m()),
        velocity_ned_mps=_vec(sample.velocity_ned_mps),
        acceleration_ned_mps2=_vec(sample.acceleration_ned_mps2),
        mode=phase,
        landed_state="in_air",
    )
    return PairTick(follower_truth, target_truth, f"{phase}:{t_traj:.1f}")
