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

This shell only wires the pairs to zenoh and MAVLink: the config, the target's clock and frame
and each tick's truth are the pure core in ``core.py``; the external follower's reader is in
``external_follower.py``.
"""

from __future__ import annotations

import gc
import logging
import time
from collections.abc import Sequence

import numpy as np

from schemas import ServiceState, StateSource, VehicleState
from services.runtime import Mailbox, ServiceRuntime, load_config
from services.runtime.args import runtime_overrides, service_parser
from services.runtime.config import ConfigError
from services.sim.autopilot import AutopilotConfig, FlightMode, Px4AutopilotCore
from services.sim.core import FollowerReading, Pair, SimConfig, TargetClock, _vec, step_pair
from services.sim.external_follower import ExternalFollower
from services.sim.mavlink_endpoint import MavlinkUdpEndpoint
from services.sim.scenario_geometry import SCENARIOS, initial_follower_position_ned_m
from services.sim.trajectories import make_trajectory
from services.sim.vehicle import MulticopterModel, WindModel

log = logging.getLogger("safefollow.sim")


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
                    out = step_pair(
                        p, f, now_mono_s=tick.now_mono_s, now_unix_s=now_unix, seq=seq
                    )
                    if out.follower_truth is not None:
                        pub_f.put(out.follower_truth)
                    if out.target_truth is not None:
                        pub_t.put(out.target_truth)
                    phases.append(out.phase)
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
