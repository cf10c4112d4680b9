"""``safefollow service sim``: the world at real time, standing in for AirSim + PX4 SITL.

For each follower/target pair it flies the target along the scenario's trajectory, runs the
follower's vehicle model behind a PX4-faithful MAVLink endpoint (separate system id and UDP
ports per pair), and publishes ``truth`` of both vehicles on zenoh at ``truth_rate_hz``.

The trajectory clock starts when the follower is ready to follow — armed, in the air, in
OFFBOARD and at the scenario's follow altitude above its take-off point *by the autopilot's own
estimate* (within ``start_tolerance_m``: the bridge climbs by that estimate, which differs from
the truth by metres on real PX4) — so every run scores the same manoeuvre however long arming
and take-off took. Until then the target hovers at its start point; after the trajectory ends
it holds its last state. The target's ``VehicleState.mode`` says which: ``waiting``,
``flying``, ``finished``.

The target is placed relative to where the follower really is: the trajectory's frame is
anchored once, on the follower's first true state, so that the scenario's follower start (at
ground level) is where the follower stands; the target is published only from then on and never
jumps (a jump would show the tracker a speed the target never flew).

With an external autopilot the follower's true state (HIL_STATE_QUATERNION, geodetic) is
converted to NED against the origin of the autopilot's own local frame, as the MAVLink bridge
reads it from the autopilot (GPS_GLOBAL_ORIGIN or HOME_POSITION, key ``origin``): never a
constant home.
"""

from __future__ import annotations

import gc
import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pymap3d
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from schemas import ServiceState, StateSource, TargetState, VehicleState
from schemas.keys import check_chunk
from schemas.models import GeoOrigin
from services.runtime import Mailbox, RuntimeSettings, ServiceRuntime, load_config
from services.runtime.args import runtime_overrides, service_parser
from services.runtime.config import ConfigError
from services.sim.autopilot import AutopilotConfig, FlightMode, Px4AutopilotCore
from services.sim.mavlink_endpoint import MavlinkUdpEndpoint
from services.sim.trajectories import (
    FOLLOWER_START_NED_M,
    SCENARIOS,
    Trajectory,
    initial_follower_position_ned_m,
    make_trajectory,
)
from services.sim.vehicle import MulticopterModel, WindModel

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


def fresh_estimate_altitude(
    telemetry: Mailbox[VehicleState] | None, fresh_s: float
) -> float | None:
    if telemetry is None:
        return None
    tel, arrival = telemetry.get_with_arrival()
    if tel is None or time.monotonic() - arrival > fresh_s:
        return None
    return -float(tel.position_ned_m[2])


def read_internal(
    endpoint: MavlinkUdpEndpoint, estimate_altitude_m: float | None = None
) -> FollowerReading:
    truth, status = endpoint.call_locked(lambda core: (core.vehicle.state, core.status()))
    return FollowerReading(
        truth.position_ned_m,
        truth.velocity_ned_mps,
        truth.acceleration_ned_mps2,
        (truth.roll_rad, truth.pitch_rad, truth.yaw_rad),
        status.armed,
        status.mode.name[:32],
        status.mode is FlightMode.OFFBOARD,
        truth.landed,
        StateSource.SIM,
        estimate_altitude_m,
    )


class ExternalFollower:
    """Target-only mode: the follower is flown by an external autopilot.

    Its true state comes from HIL_STATE_QUATERNION on ``follower_state`` when present (PX4's
    SIH sends it on UDP 19410), converted to NED against the autopilot's own local-frame
    origin (``origin``, from the bridge); until that origin is known, and without HIL state,
    from the autopilot's own telemetry on zenoh, marked ``source=autopilot`` so nobody
    mistakes it for ground truth.
    """

    def __init__(
        self,
        cfg: SimConfig,
        telemetry: Mailbox[VehicleState],
        origin: Mailbox[GeoOrigin],
    ) -> None:
        from services.mavlink_common import mavutil

        self._cfg = cfg
        self._telemetry = telemetry
        self._origin = origin
        self._conn = mavutil.mavlink_connection(cfg.follower_state, robust_parsing=True)
        self._lock = threading.Lock()
        self._hil: tuple[float, np.ndarray, np.ndarray, np.ndarray, tuple[float, ...]] | None = None
        self.counters = {"hil.rx": 0, "hil.without_origin": 0, "hil.bad": 0, "origin.changes": 0}
        self._origin_used: tuple[float, float, float] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name="hil-state", daemon=True)
        self._thread.start()

    def origin(self) -> tuple[float, float, float] | None:
        o = self._origin.get()
        if o is None or o.vehicle != self._cfg.follower:
            return None
        return (o.latitude_deg, o.longitude_deg, o.altitude_amsl_m)

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._conn.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=0.1)
                if msg is None:
                    continue
                self.counters["hil.rx"] += 1
                origin = self.origin()
                if origin is None:
                    self.counters["hil.without_origin"] += 1
                    continue
                if origin != self._origin_used:
                    log.info("follower truth converted against the autopilot's origin %s", origin)
                    self.counters["origin.changes"] += 1
                    self._origin_used = origin
                n, e, d = pymap3d.geodetic2ned(
                    msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0, *origin
                )
                w, x, y, z = msg.attitude_quaternion
                rpy = (
                    math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                    math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
                    math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)),
                )
                g = 9.80665 / 1000.0
                values = (
                    np.array([n, e, d]),
                    np.array([msg.vx, msg.vy, msg.vz]) / 100.0,
                    np.array([msg.xacc, msg.yacc, msg.zacc]) * g,
                )
                if all(np.all(np.isfinite(v)) for v in values):
                    with self._lock:
                        self._hil = (time.monotonic(), *values, rpy)
                else:
                    self.counters["hil.bad"] += 1
            except Exception as exc:  # a bad datagram must not end the world
                self.counters["hil.bad"] += 1
                log.warning("bad HIL state: %r", exc)

    def read(self) -> FollowerReading | None:
        tel, arrival = self._telemetry.get_with_arrival()
        if tel is not None and time.monotonic() - arrival > self._cfg.telemetry_fresh_s:
            estimate = None
        else:
            estimate = -float(tel.position_ned_m[2]) if tel is not None else None
        armed = bool(tel.armed) if tel is not None else False
        mode = (tel.mode or "unknown") if tel is not None else "unknown"
        landed = tel.landed_state != "in_air" if tel is not None else True
        with self._lock:
            hil = self._hil
        if hil is not None and time.monotonic() - hil[0] < 0.5:
            _t, p, v, a, rpy = hil
            return FollowerReading(
                p, v, a, rpy, armed, mode, mode == "OFFBOARD", landed, StateSource.SIM, estimate
            )
        if tel is None:
            return None
        return FollowerReading(
            np.asarray(tel.position_ned_m),
            np.asarray(tel.velocity_ned_mps),
            np.zeros(3),
            tel.attitude_rpy_rad,
            armed,
            mode,
            mode == "OFFBOARD",
            landed,
            StateSource.AUTOPILOT,
            estimate,
        )

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._conn.close()


def _vec(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def build_pairs(cfg: SimConfig) -> list[Pair]:
    host, _, port_text = cfg.mavlink_remote.rpartition(":")
    pairs = []
    for i in range(cfg.pairs):
        follower, target = cfg.pair_names(i)
        track = {"path": cfg.track} if cfg.track else {}
        trajectory = make_trajectory(cfg.scenario, seed=cfg.seed + i, **track)
        # The follower's home (PX4's local NED origin) is the world origin, offset per pair
        # so several pairs do not share airspace; the follower takes off straight up to the
        # scenario's follow altitude.
        offset = np.array([0.0, 30.0 * i, 0.0])
        wind = (
            WindModel(
                mean_ned_mps=np.asarray(cfg.wind_mean_ned_mps, float),
                gust_std_mps=cfg.wind_gust_std_mps,
            )
            if (cfg.wind_gust_std_mps > 0 or any(cfg.wind_mean_ned_mps))
            else None
        )
        vehicle = MulticopterModel(
            initial_position_ned_m=tuple(offset), wind=wind, seed=cfg.seed + i
        )
        autopilot = AutopilotConfig if cfg.px4_realities else AutopilotConfig.ideal
        core = Px4AutopilotCore(
            vehicle,
            autopilot(
                system_id=1 + i,
                estimator_ready_delay_s=cfg.estimator_ready_delay_s,
                offboard_loss_timeout_s=cfg.com_of_loss_t_s,
                failsafe_action_delay_s=cfg.com_fail_act_t_s,
            ),
            boot_time_s=time.monotonic(),
        )
        endpoint = (
            None
            if cfg.follower_autopilot == "external"
            else MavlinkUdpEndpoint(
                core,
                local_host="0.0.0.0",
                local_port=cfg.mavlink_local_port + 10 * i,
                remote_host=host,
                remote_port=int(port_text) + i,
            )
        )
        follow_alt = -float(trajectory.sample(0.0).position_ned_m[2])
        clock = TargetClock(trajectory, follow_alt, cfg.start_tolerance_m, cfg.start_hold_s)
        start = initial_follower_position_ned_m(cfg.scenario, cfg.start_distance_m)
        pairs.append(
            Pair(follower, target, endpoint, clock, offset, follower_start_ned_m=_vec(start))
        )
    return pairs


def main(argv: Sequence[str]) -> int:
    parser = service_parser("safefollow service sim", "simulated world: targets + PX4 followers")
    parser.add_argument("--scenario", choices=SCENARIOS)
    parser.add_argument(
        "--track", metavar="FILE.csv", help="fly this t_s,north_m,east_m,down_m track (replay)"
    )
    parser.add_argument("--seed", type=int)
    parser.add_argument("--pairs", type=int)
    parser.add_argument("--mavlink-local-port", type=int)
    parser.add_argument("--mavlink-remote", metavar="HOST:PORT")
    parser.add_argument("--estimator-ready-delay", type=float)
    parser.add_argument("--com-of-loss-t", type=float, help="PX4 COM_OF_LOSS_T (s)")
    parser.add_argument("--com-fail-act-t", type=float, help="PX4 failsafe action delay (s)")
    parser.add_argument(
        "--follower-autopilot",
        choices=["internal", "external"],
        help="external: target-only, the follower is flown by another autopilot",
    )
    parser.add_argument(
        "--follower-state",
        metavar="MAVLINK_URL",
        help="external mode: where HIL_STATE_QUATERNION arrives",
    )
    args = parser.parse_args(list(argv))
    overrides = runtime_overrides(args)
    for attr, key in (
        ("scenario", "scenario"),
        ("seed", "seed"),
        ("pairs", "pairs"),
        ("mavlink_local_port", "mavlink_local_port"),
        ("mavlink_remote", "mavlink_remote"),
        ("estimator_ready_delay", "estimator_ready_delay_s"),
        ("com_of_loss_t", "com_of_loss_t_s"),
        ("com_fail_act_t", "com_fail_act_t_s"),
        ("follower_autopilot", "follower_autopilot"),
        ("follower_state", "follower_state"),
    ):
        if getattr(args, attr) is not None:
            overrides[key] = getattr(args, attr)
    if args.track:
        overrides["track"] = args.track
        overrides.setdefault("scenario", "replay")
    cfg = load_config(SimConfig, args.config, section="sim", overrides=overrides)
    try:
        pairs = build_pairs(cfg)
    except ValueError as exc:  # a bad track file: its name and line, one clear line
        raise ConfigError(f"track: {exc}") from None
    with ServiceRuntime("sim", cfg.runtime, scope=cfg.follower) as rt:
        topics = rt.topics
        pubs = [
            (rt.publisher(topics.truth(p.follower)), rt.publisher(topics.truth(p.target)))
            for p in pairs
        ]
        started: list[MavlinkUdpEndpoint] = []
        external = None
        telemetry = [rt.mailbox(topics.telemetry(p.follower)) for p in pairs]
        if cfg.follower_autopilot == "external":
            external = ExternalFollower(
                cfg, telemetry[0], rt.mailbox(topics.origin(cfg.follower))
            )
        try:
            for p in pairs:
                if p.endpoint is not None:
                    p.endpoint.start()
                    started.append(p.endpoint)
            rt.set_state(ServiceState.OK, f"scenario={cfg.scenario} pairs={cfg.pairs}")
            for seq, tick in enumerate(rt.every(cfg.truth_rate_hz), start=1):
                now_unix = time.time()
                phases = []
                for p, (pub_f, pub_t), tel in zip(pairs, pubs, telemetry, strict=True):
                    estimate = fresh_estimate_altitude(tel, cfg.telemetry_fresh_s)
                    f = (
                        read_internal(p.endpoint, estimate)
                        if p.endpoint is not None
                        else (external.read() if external is not None else None)
                    )
                    if f is not None:
                        p.update_anchor(f, tick.now_mono_s)
                        # Ready only once the target is placed: its clock must not run while
                        # it is not there.
                        ready = (
                            f.armed and not f.landed and f.offboard and p.anchor_ned_m is not None
                        )
                        p.clock.update(tick.now_mono_s, ready, p.altitude_above_takeoff_m(f))
                        pub_f.put(
                            VehicleState(
                                stamp=now_unix,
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
                        )
                    phase, t_traj = p.clock.phase(tick.now_mono_s)
                    if p.anchor_ned_m is None:  # where the follower is, is not known yet
                        phases.append("unanchored")
                        continue
                    phases.append(f"{phase}:{t_traj:.1f}")
                    sample = p.clock.trajectory.sample(t_traj)
                    pub_t.put(
                        VehicleState(
                            stamp=now_unix,
                            seq=seq,
                            vehicle=p.target,
                            source=StateSource.SIM,
                            position_ned_m=_vec(sample.position_ned_m + p.target_offset_ned_m()),
                            velocity_ned_mps=_vec(sample.velocity_ned_mps),
                            acceleration_ned_mps2=_vec(sample.acceleration_ned_mps2),
                            mode=phase,
                            landed_state="in_air",
                        )
                    )
                if seq % int(cfg.truth_rate_hz) == 0:
                    detail = "targets " + " ".join(phases[:8])
                    if external is not None:
                        rt.set_gauges(dict(external.counters))
                        if external.origin() is None:
                            detail += " (follower truth waits for the autopilot's origin)"
                    rt.set_state(ServiceState.OK, detail)
        finally:
            for endpoint in started:
                endpoint.stop(timeout_s=0.5)
            if external is not None:
                external.close()
    # Sockets and the zenoh session are closed. Python's final garbage collection of the
    # modules (scipy, pydantic, pymavlink's dialect) took 0.3-1.5 s on a loaded 2-core
    # machine, past the 1 s SIGTERM budget; the process is exiting, so let the OS reclaim it.
    gc.freeze()
    return 0
