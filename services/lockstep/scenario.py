"""Lock-step evaluation: the services' pure cores in one process, on one simulated clock.

``run_scenario`` flies one scenario through the same chain the distributed system runs, built
from the same cores (no copies of their logic)::

    trajectory (truth) ─▶ SensingModel ─▶ DelayLine ─▶ VehicleTracker ─▶ nominal_command
        ─▶ FilterNode ─▶ bridge gate + 20 Hz setpoint hold ─▶ MulticopterModel ─┐
                 ▲                                                              │
                 └──────────── follower telemetry (PX4 estimate, 30 Hz) ◀───────┘

Each stage runs on its own clock (rates and phases in :class:`PipelineTiming`); the loop is
event-driven, so the vehicle model is integrated (at its own fixed 2.5 ms substep) only up to
the next event that needs it. Messages between stages are the wire models of
``schemas/models.py`` (``TrackState``, ``VehicleState``, ``VelocityCommand``, ``SafeCommand``),
built at the stage's tick exactly as the services build them. Everything is seeded: one seed
gives identical results (apart from the measured QP solve times).

Clock: stamps are seconds on the simulated clock; the target starts its trajectory after
``warmup_s`` (the follower hovers at its start, armed, while the tracker converges — as the
distributed run starts the trajectory once the bridge is in FOLLOW). Arrays in
:class:`RunResult` use trajectory time (0 = target starts moving); metrics are scored over
``[0, duration_s]``.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from schemas.models import (
    FilterMode,
    FilterStatus,
    SafeCommand,
    StateSource,
    TrackState,
    VehicleState,
    VelocityCommand,
)
from schemas.models import as_vec3 as _v3  # the one 3-vector helper
from services.evaluation.bounds import TargetBounds, check_target_bounds
from services.evaluation.closeness import closeness_metrics, smoothness_metrics
from services.evaluation.metrics import (
    barrier_row_violation,
    distance_metrics,
    distance_series,
    percentiles,
)
from services.localisation.sensing import DelayLine, SensingConfig, SensingModel, default_config
from services.localisation.service import to_pose
from services.mavlink_bridge.core import (
    BridgeConfig,
    BridgeTrigger,
    OffboardStateMachine,
    SafeVelocity,
)
from services.safety_filter.command import safe_command
from services.safety_filter.config import FilterTrigger
from services.safety_filter.node import (
    CommandReplay,
    FilterNode,
    FilterNodeConfig,
    computed_by_core,
)
from services.sim import trajectories
from services.sim.vehicle import MulticopterModel, Px4MulticopterParams
from services.tracker.core import FUSED, TrackerCore, TrackerServiceConfig, TrackerTrigger
from services.tracker.kalman_model import TrackerConfig
from services.tracker.nominal import NominalConfig

FOLLOWER = "follower"
TARGET = "target"

# Metrics that come from the wall clock, not from the simulation (excluded from determinism).
WALL_CLOCK_KEYS: frozenset[str] = frozenset(
    {"qp_solve_us", "wall_s", "sim_per_wall", "sim_per_cpu"}
)
# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class PipelineTiming:
    """Rates (Hz) and phases (s) of each stage's clock; phases model unsynchronised processes.

    The tracker and the bridge are event-driven by default, as the services are: a delivered
    pose is fused and published at its delivery time, a safe command is forwarded at the
    filter's tick; their rates are then deadlines (a predicted track, a keep-alive setpoint).
    The filter ticks on its clock, half a period after the tracker's phase. At equal times
    stages run in the order telemetry, tracker, filter, bridge.
    """

    telemetry_rate_hz: float = 30.0  # PX4 LOCAL_POSITION_NED stream
    tracker_rate_hz: float = 50.0  # measurement trigger: the deadline; clock: the loop rate
    filter_rate_hz: float = 50.0
    bridge_rate_hz: float = 20.0  # BridgeConfig.setpoint_rate_hz (command trigger: keep-alive)
    # As the services run (tracker/core.py, mavlink_bridge/core.py): the tracker publishes on
    # each fused pose, the bridge forwards each cmd/safe at once; CLOCK gives the fixed loops.
    tracker_trigger: TrackerTrigger = TrackerTrigger.MEASUREMENT
    bridge_trigger: BridgeTrigger = BridgeTrigger.COMMAND
    record_rate_hz: float = 100.0  # truth logging for the metrics
    telemetry_phase_s: float = 0.0
    tracker_phase_s: float = 0.0
    filter_phase_s: float = 0.010
    bridge_phase_s: float = 0.015
    warmup_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("telemetry", "tracker", "filter", "bridge", "record"):
            rate = getattr(self, f"{name}_rate_hz")
            if not (math.isfinite(rate) and rate > 0.0):
                raise ValueError(f"{name}_rate_hz must be > 0, got {rate!r}")
        if not (math.isfinite(self.warmup_s) and self.warmup_s >= 0.0):
            raise ValueError(f"warmup_s must be >= 0, got {self.warmup_s!r}")


@dataclass(frozen=True)
class RunResult:
    """One lock-step run: metrics (JSON-ready), configuration and the recorded series.

    Series on the record clock (trajectory time ``t_s``): truth of both vehicles and λ.
    Filter series on the filter clock: status, barrier value, commands. Setpoint series on
    the bridge clock: what reached the vehicle and its response time.
    """

    metrics: dict[str, Any]
    config: dict[str, Any]
    t_s: np.ndarray
    follower_position_ned_m: np.ndarray
    follower_velocity_ned_mps: np.ndarray
    target_position_ned_m: np.ndarray
    target_velocity_ned_mps: np.ndarray
    distance_m: np.ndarray
    filter_t_s: np.ndarray
    filter_status: tuple[str, ...]
    filter_h_m: np.ndarray
    filter_u_safe_ned_mps: np.ndarray
    filter_u_des_ned_mps: np.ndarray
    setpoint_t_s: np.ndarray
    setpoint_ned_mps: np.ndarray
    response_time_s: np.ndarray = field(repr=False)

    def deterministic_metrics(self) -> dict[str, Any]:
        """The metrics without wall-clock quantities (equal for equal seeds)."""
        return {k: v for k, v in self.metrics.items() if k not in WALL_CLOCK_KEYS}


def run_scenario(
    scenario: str,
    *,
    source: str = "mocap",
    mode: str = "aware",
    alpha: float = 1.0,
    seed: int = 0,
    law: str = "follow",
    duration_s: float | None = None,
    d_min_m: float = 3.0,
    timing: PipelineTiming | None = None,
    sensing_config: SensingConfig | None = None,
    nominal_config: NominalConfig | None = None,
    tracker_config: TrackerConfig | None = None,
    filter_overrides: dict[str, Any] | None = None,
    vehicle_params: Px4MulticopterParams | None = None,
    trajectory: trajectories.Trajectory | None = None,
    trajectory_params: dict[str, Any] | None = None,
    follower_start_ned_m: tuple[float, float, float] | None = None,
    replay_check: bool = True,
) -> RunResult:
    """Fly ``scenario`` in lock-step and score it (see the module docstring).

    ``law``: the nominal law (``paper``: u_des = v_max·r; ``follow``: stand-off with
    feed-forward), unless ``nominal_config`` is given. ``mode``/``alpha``/``d_min_m`` configure
    the filter node (``filter_overrides`` sets any other ``FilterNodeConfig`` field).
    ``trajectory`` replaces the scenario's (its ``name`` is still used for the start point).
    ``follower_start_ned_m``: where the follower hovers at the start, in the trajectory's frame
    (default: the scenario's start point; a distributed run's take-off may end elsewhere).
    ``replay_check``: in robust mode, replay every command through a second core to check it
    against the barrier (``barrier_row_violation_max_mps``); it costs about a fifth of a run,
    so the searches that do not read that figure (falsifier, Monte Carlo) turn it off (NaN).
    Raises ValueError on a bad configuration; a trajectory that cannot be built raises too.
    """
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    tm = timing or PipelineTiming()
    traj = trajectory or trajectories.make_trajectory(
        scenario, seed=seed, **(trajectory_params or {})
    )
    dur_s = float(traj.duration_s if duration_s is None else duration_s)
    if not (math.isfinite(dur_s) and dur_s > 0.0):
        raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
    sens_cfg = sensing_config or default_config(source)  # type: ignore[arg-type]
    nom_cfg = nominal_config or NominalConfig(law=law, d_min_m=d_min_m)  # type: ignore[arg-type]
    trk_cfg = tracker_config or TrackerConfig(initial_source=sens_cfg.source)
    node_cfg = FilterNodeConfig(
        mode=mode,
        alpha_per_s=alpha,
        d_min_m=d_min_m,
        rate_hz=tm.filter_rate_hz,
        **(filter_overrides or {}),
    )
    bridge_cfg = BridgeConfig(setpoint_rate_hz=tm.bridge_rate_hz)

    t0 = tm.warmup_s  # simulated clock at trajectory time 0
    t_end = t0 + dur_s
    ss = np.random.SeedSequence([seed & 0xFFFFFFFF, 0x5AFE])
    vehicle_seed = int(ss.generate_state(1)[0])
    # the follower starts at the stand-off when that is beyond the scenarios' 5 m (d_min 6 m)
    start_d = trajectories.start_distance_m(nom_cfg.stand_off_m)
    start = np.asarray(
        follower_start_ned_m
        if follower_start_ned_m is not None
        else trajectories.initial_follower_position_ned_m(traj.name, start_d),
        float,
    )
    vehicle = MulticopterModel(vehicle_params, initial_position_ned_m=start, seed=vehicle_seed)
    sensing = SensingModel(sens_cfg, seed=seed, vehicle=TARGET)
    delay = DelayLine()
    tracker = TrackerCore(
        TrackerServiceConfig(
            follower=FOLLOWER, target=TARGET, source=sens_cfg.source, kalman=trk_cfg,
            nominal=nom_cfg,
        ),
        0.0,
    )
    node = FilterNode(node_cfg)
    replay = CommandReplay(node_cfg)
    gate = OffboardStateMachine(bridge_cfg)

    # Latest message on each "key", as each subscriber's mailbox would hold it.
    telemetry: VehicleState | None = None
    track: TrackState | None = None
    desired: VelocityCommand | None = None
    safe: SafeCommand | None = None
    safe_arrival_s = -math.inf
    safe_track_stamp: dict[int, float] = {}
    seq = {"telemetry": 0, "track": 0, "desired": 0, "safe": 0}
    setpoint = np.zeros(3)
    t_vehicle_s = 0.0
    last_track_out_s = -math.inf
    last_bridge_s = -math.inf
    # track-triggered: a command at the latest one period after the last (the service's
    # deadline, relative to its last step as rt.triggered keeps it)
    last_filter_s = tm.filter_phase_s - 1.0 / node_cfg.rate_hz

    n_rec = math.floor((t_end + 1e-9) * tm.record_rate_hz) + 1
    rec_t = np.empty(n_rec)
    rec_pf = np.empty((n_rec, 3))
    rec_vf = np.empty((n_rec, 3))
    rec_pt = np.empty((n_rec, 3))
    rec_vt = np.empty((n_rec, 3))
    rec_at = np.empty((n_rec, 3))
    n_r = 0
    f_t: list[float] = []
    f_status: list[str] = []
    f_h: list[float] = []
    f_u: list[tuple[float, float, float]] = []
    f_ud: list[tuple[float, float, float]] = []
    f_solve: list[float] = []
    f_row: list[float] = []
    b_t: list[float] = []
    b_sp: list[tuple[float, float, float]] = []
    b_resp: list[float] = []  # per localisation sample: true -> first command at vehicle
    b_age: list[float] = []  # per setpoint sent: age of the localisation sample behind it
    last_resp_stamp = -math.inf
    b_e2e: list[float] = []
    b_forwarded = 0
    nominal_invalid = 0

    def target_at(t_clock_s: float) -> trajectories.TargetSample:
        return traj.sample(t_clock_s - t0)

    def advance_vehicle(t_s: float) -> None:
        nonlocal t_vehicle_s
        if t_s > t_vehicle_s:
            vehicle.step(t_s - t_vehicle_s, setpoint, armed=True)
            t_vehicle_s = t_s

    def bridge_step(now: float) -> None:
        """The bridge's gate at ``now``: forward the newest cmd/safe or brake; what flies."""
        nonlocal setpoint, b_forwarded, last_resp_stamp, last_bridge_s
        last_bridge_s = now
        forwarded: SafeVelocity | None = None
        if now >= t0 and safe is not None:
            cmd = SafeVelocity(
                safe.seq, safe.stamp, safe.valid_for_s, safe.velocity_ned_mps, safe.input_stamp
            )
            forwarded = gate.gate(cmd, safe_arrival_s, now, now)
        if forwarded is None:
            setpoint = np.zeros(3)  # hover before following starts; brake when stale
        else:
            setpoint = np.asarray(forwarded.velocity_ned_mps, dtype=float)
            b_forwarded += 1
            b_e2e.append(now - forwarded.input_stamp_s)
            loc_stamp = safe_track_stamp.get(forwarded.seq)
            if loc_stamp is not None:
                b_age.append(now - loc_stamp)
                if loc_stamp > last_resp_stamp:  # first command resting on this sample
                    last_resp_stamp = loc_stamp
                    b_resp.append(now - loc_stamp)
        if now >= t0:
            b_t.append(now - t0)
            b_sp.append(_v3(setpoint))

    def filter_step(now: float) -> None:
        """The filter at ``now`` on the newest inputs; its command goes out (and with the
        command-triggered bridge, to the vehicle at once)."""
        nonlocal safe, safe_arrival_s, safe_track_stamp, last_filter_s
        last_filter_s = now
        out = node.step(now, track, telemetry, desired)
        seq["safe"] += 1
        safe = safe_command(out, stamp=now, seq=seq["safe"], follower=FOLLOWER,
                            mode=node_cfg.mode, valid_for_s=node_cfg.valid_for_s)
        safe_arrival_s = now
        if track is not None:
            safe_track_stamp = {safe.seq: track.oldest_input_stamp}
        # the robust condition, replayed on the inputs from the first tick (CommandReplay)
        replay_v = None
        if (
            replay_check
            and node_cfg.mode is FilterMode.ROBUST
            and track is not None
            and telemetry is not None
            and computed_by_core(out.solver_status)
        ):
            replay_v = replay.check(now, track, telemetry, out.velocity_ned_mps,
                                    out.escape_ned)
        if now >= t0:
            f_t.append(now - t0)
            f_status.append(out.status.value)
            f_h.append(out.h_m)
            f_u.append(out.velocity_ned_mps)
            f_ud.append(out.desired_velocity_ned_mps)
            if out.solve_time_us > 0.0:
                f_solve.append(out.solve_time_us)
            if node_cfg.mode is FilterMode.ROBUST:
                if replay_v is not None and out.status in (
                    FilterStatus.UNCHANGED,
                    FilterStatus.FILTERED,
                ):
                    f_row.append(replay_v)
            elif track is not None and telemetry is not None:
                f_row.append(
                    barrier_row_violation(
                        np.asarray(telemetry.position_ned_m),
                        np.asarray(track.position_ned_m),
                        np.asarray(track.velocity_ned_mps),
                        np.asarray(out.velocity_ned_mps),
                        alpha,
                        d_min_m,
                        node_cfg.mode.value,
                    )
                )
        if tm.bridge_trigger is BridgeTrigger.COMMAND:
            bridge_step(now)  # the new cmd/safe goes to the vehicle at once

    def sense_one() -> None:
        ts = sensing.next_sample_time_s()
        m = sensing.measure(ts, target_at(ts).position_ned_m)
        if m is not None:
            delay.push(m)

    # Periodic clocks: (rate, phase, priority, kind). Times are phase + k/rate (no drift).
    clocks = [
        (tm.telemetry_rate_hz, tm.telemetry_phase_s, 0, "telemetry"),
        (tm.tracker_rate_hz, tm.tracker_phase_s, 1, "tracker"),
        (tm.bridge_rate_hz, tm.bridge_phase_s, 3, "bridge"),
        (tm.record_rate_hz, 0.0, 4, "record"),
    ]
    if node_cfg.trigger is FilterTrigger.CLOCK:  # track-triggered: its deadline event below
        clocks.insert(2, (tm.filter_rate_hz, tm.filter_phase_s, 2, "filter"))
    ticks = [0] * len(clocks)

    def tick_time(i: int) -> float:
        rate, phase, _, _ = clocks[i]
        return phase % (1.0 / rate) + ticks[i] / rate

    event_driven_tracker = tm.tracker_trigger is TrackerTrigger.MEASUREMENT
    while True:
        i = min(range(len(clocks)), key=lambda j: (tick_time(j), clocks[j][2]))
        now, prio, kind = tick_time(i), clocks[i][2], clocks[i][3]
        if event_driven_tracker:  # the pose stream's own events, between the clocks' ticks
            t_sense = sensing.next_sample_time_s()
            if (t_sense, 0.5) < (now, prio):
                now, prio, kind = t_sense, 0.5, "sense"
            t_due = delay.next_due_s()
            if t_due is not None and (t_due, 0.6) < (now, prio):
                now, prio, kind = t_due, 0.6, "deliver"
        if node_cfg.trigger is FilterTrigger.TRACK:
            t_deadline = last_filter_s + 1.0 / node_cfg.rate_hz
            if (t_deadline, 2.5) < (now, prio):
                now, prio, kind = t_deadline, 2.5, "filter_deadline"
        if now > t_end + 1e-9:
            break
        if kind not in ("sense", "deliver", "filter_deadline"):
            ticks[i] += 1
        advance_vehicle(now)

        if kind == "telemetry":
            est = vehicle.estimate()
            seq["telemetry"] += 1
            telemetry = VehicleState(
                stamp=est.t_s,
                seq=seq["telemetry"],
                vehicle=FOLLOWER,
                source=StateSource.AUTOPILOT,
                position_ned_m=_v3(est.position_ned_m),
                velocity_ned_mps=_v3(est.velocity_ned_mps),
                armed=True,
                mode="OFFBOARD",
                landed_state="in_air",
            )
        elif kind == "sense":  # the sensor takes a sample; it is delivered after its latency
            sense_one()
        elif kind in ("deliver", "tracker"):
            if kind == "tracker" and tm.tracker_trigger is TrackerTrigger.CLOCK:
                while sensing.next_sample_time_s() <= now:  # samples taken up to now
                    sense_one()
            fused = False
            for m in delay.pop_due(now):
                fused |= tracker.ingest(to_pose(m, sent_at=m.deliver_at_s), now) in FUSED
            due = kind == "tracker" and (
                tm.tracker_trigger is TrackerTrigger.CLOCK
                or now - last_track_out_s >= 1.0 / tm.tracker_rate_hz - 1e-9  # the deadline
            )
            if fused or due:
                last_track_out_s = now
                tracked = tracker.output(now, telemetry)
                nominal_invalid += "nominal.invalid" in tracked.events
                if tracked.track is not None:
                    track = tracked.track
                if tracked.desired is not None:
                    desired = tracked.desired
                if tracked.track is not None and node_cfg.trigger is FilterTrigger.TRACK:
                    filter_step(now)  # a new track runs the filter at once, as the service
        elif kind in ("filter", "filter_deadline"):  # its clock, or one period after its last
            filter_step(now)
        elif kind == "bridge":
            keep_alive_due = now - last_bridge_s >= 1.0 / tm.bridge_rate_hz - 1e-9
            if tm.bridge_trigger is BridgeTrigger.CLOCK or keep_alive_due:
                bridge_step(now)
        else:  # record
            if n_r < n_rec and now >= t0 - 1e-9:
                truth = vehicle.state
                tgt = target_at(now)
                rec_t[n_r] = now - t0
                rec_pf[n_r] = truth.position_ned_m
                rec_vf[n_r] = truth.velocity_ned_mps
                rec_pt[n_r] = tgt.position_ned_m
                rec_vt[n_r] = tgt.velocity_ned_mps
                rec_at[n_r] = tgt.acceleration_ned_mps2
                n_r += 1

    rec_t, rec_pf, rec_vf = rec_t[:n_r], rec_pf[:n_r], rec_vf[:n_r]
    rec_pt, rec_vt, rec_at = rec_pt[:n_r], rec_vt[:n_r], rec_at[:n_r]
    series = distance_series(rec_t, rec_pf, rec_t, rec_pt)
    metrics: dict[str, Any] = dict(distance_metrics(series, d_min_m))
    statuses = np.array(f_status)
    active = float(np.mean(statuses != FilterStatus.UNCHANGED.value)) if len(statuses) else 0.0
    status_counts = {s: int(np.sum(statuses == s)) for s in sorted(set(f_status))}
    resp = np.asarray(b_resp, dtype=float)
    # How close and how smooth, scored as the distributed run scores them (same functions).
    metrics["closeness"] = closeness_metrics(
        series.t_s, series.distance_m, nom_cfg.stand_off_m, d_min_m
    )
    metrics["smoothness"] = smoothness_metrics(
        rec_t,
        rec_vf,
        rec_pf,
        rec_pt,
        np.asarray(f_t),
        np.asarray(f_u, dtype=float).reshape(-1, 3),
        statuses != FilterStatus.UNCHANGED.value,
    )
    wall_s = time.perf_counter() - wall0
    cpu_s = time.process_time() - cpu0
    sim_s = t_end
    metrics.update(
        {
            "response_time_s": float(resp.mean()) if resp.size else math.nan,
            "response_time_p99_s": float(np.percentile(resp, 99)) if resp.size else math.nan,
            "command_age_mean_s": float(np.mean(b_age)) if b_age else math.nan,
            "e2e_latency_ms": {
                k: v for k, v in percentiles(b_e2e, 1e3).items() if k in ("p50", "p99")
            },
            "filter_active_fraction": active,
            "filter_status_counts": status_counts,
            "qp_solve_us": {k: v for k, v in percentiles(f_solve).items() if k in ("p50", "p99")},
            "barrier_row_violation_max_mps": float(max(f_row)) if f_row else math.nan,
            "tracking_closeness_m": metrics["mean_distance"] - nom_cfg.d_follow_m,
            "setpoints_forwarded": b_forwarded,
            "setpoints_total": len(b_t),
            "nominal_invalid": nominal_invalid,
            "sensing_delivered": sensing.stats.delivered,
            "sensing_samples": sensing.stats.samples,
            "sim_s": sim_s,
            "wall_s": wall_s,
            "sim_per_wall": sim_s / max(wall_s, 1e-9),
            "sim_per_cpu": sim_s / max(cpu_s, 1e-9),
        }
    )
    # The truth against the *filter's* configured bounds (not the trajectory's own claim).
    bounds = TargetBounds(
        node_cfg.v_target_max_mps, node_cfg.a_target_max_mps2, node_cfg.j_target_max_mps3
    )
    metrics.update(check_target_bounds(rec_t[:n_r], rec_vt[:n_r], rec_at[:n_r], bounds))
    config = {
        "scenario": scenario,
        "trajectory": traj.name,
        "source": sens_cfg.source,
        "mode": node_cfg.mode,
        "alpha_per_s": alpha,
        "d_min_m": d_min_m,
        "seed": seed,
        "law": nom_cfg.law,
        "duration_s": dur_s,
        "timing": asdict(tm),
        "filter": node_cfg.model_dump(),
        "nominal": nom_cfg.model_dump(),
        "tracker": trk_cfg.model_dump(),
        "sensing": sens_cfg.model_dump(),
        "bridge_setpoint_rate_hz": bridge_cfg.setpoint_rate_hz,
    }
    return RunResult(
        metrics=metrics,
        config=config,
        t_s=rec_t,
        follower_position_ned_m=rec_pf,
        follower_velocity_ned_mps=rec_vf,
        target_position_ned_m=rec_pt,
        target_velocity_ned_mps=rec_vt,
        distance_m=series.distance_m,
        filter_t_s=np.asarray(f_t),
        filter_status=tuple(f_status),
        filter_h_m=np.asarray(f_h),
        filter_u_safe_ned_mps=np.asarray(f_u).reshape(-1, 3),
        filter_u_des_ned_mps=np.asarray(f_ud).reshape(-1, 3),
        setpoint_t_s=np.asarray(b_t),
        setpoint_ned_mps=np.asarray(b_sp).reshape(-1, 3),
        response_time_s=resp,
    )
