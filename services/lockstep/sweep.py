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

CLI (``safefollow sweep``)::

    sweep alpha      [--modes paper,aware,robust] [--alphas 0.5,...,2] [--source mocap]
    sweep latency    [--modes ...] [--sources mocap,gps,uips]
    sweep montecarlo --runs N [--sources gps,mocap,uips] [--modes ...] [--seed S]

Each writes ``<kind>.json``, ``<kind>.md``, ``<kind>.html``, PNG plots and one
``runs/<label>/metrics.json`` per run under ``--out`` (default ``out/sweep-<kind>``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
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
from services.evaluation.metrics import (
    barrier_row_violation,
    distance_metrics,
    distance_series,
    percentiles,
    summarise,
)
from services.localisation.sensing import DelayLine, SensingConfig, SensingModel, default_config
from services.mavlink_bridge.core import BridgeConfig, OffboardStateMachine, SafeVelocity
from services.safety_filter.config import FilterConfig
from services.safety_filter.node import (
    CommandReplay,
    FilterNode,
    FilterNodeConfig,
    computed_by_core,
)
from services.sim import trajectories
from services.sim.vehicle import MulticopterModel, Px4MulticopterParams
from services.tracker.kalman import TrackerConfig, VehicleTracker
from services.tracker.nominal import NominalConfig, nominal_command

log = logging.getLogger(__name__)

FOLLOWER = "follower"
TARGET = "target"
MODES: tuple[str, ...] = ("paper", "aware", "robust")
SOURCES: tuple[str, ...] = ("mocap", "gps", "uips")

# Paper, Table I: mean distance (m) per α, forward scenario, d = 3 m.
PAPER_TABLE_I_M: dict[float, float] = {
    0.5: 2.52,
    0.8: 2.71,
    1.0: 3.01,
    1.3: 2.83,
    1.5: 3.30,
    1.8: 3.12,
    2.0: 3.15,
}
# Paper, Table II: (mean latency s, response time s, mean distance m) per source.
PAPER_TABLE_II: dict[str, tuple[float, float, float]] = {
    "mocap": (0.005, 0.0156, 2.84),
    "gps": (0.100, 0.109, 2.97),
    "uips": (0.015, 0.031, 2.79),
}

# Metrics that come from the wall clock, not from the simulation (excluded from determinism).
WALL_CLOCK_KEYS: frozenset[str] = frozenset(
    {"qp_solve_us", "wall_s", "sim_per_wall", "sim_per_cpu"}
)
# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class PipelineTiming:
    """Rates (Hz) and phases (s) of each stage's clock; phases model unsynchronised processes.

    Default phases: the filter ticks half a period after the tracker and the bridge a quarter
    of a filter period after the filter, i.e. the mean waits of free-running 50 Hz / 20 Hz
    loops. At equal times stages run in the order telemetry, tracker, filter, bridge.
    """

    telemetry_rate_hz: float = 30.0  # PX4 LOCAL_POSITION_NED stream
    tracker_rate_hz: float = 50.0
    filter_rate_hz: float = 50.0
    bridge_rate_hz: float = 20.0  # BridgeConfig.setpoint_rate_hz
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
) -> RunResult:
    """Fly ``scenario`` in lock-step and score it (see the module docstring).

    ``law``: the nominal law (``paper``: u_des = v_max·r; ``follow``: stand-off with
    feed-forward), unless ``nominal_config`` is given. ``mode``/``alpha``/``d_min_m`` configure
    the filter node (``filter_overrides`` sets any other ``FilterNodeConfig`` field).
    ``trajectory`` replaces the scenario's (its ``name`` is still used for the start point).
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
    start = np.asarray(trajectories.initial_follower_position_ned_m(traj.name, start_d), float)
    vehicle = MulticopterModel(vehicle_params, initial_position_ned_m=start, seed=vehicle_seed)
    sensing = SensingModel(sens_cfg, seed=seed, vehicle=TARGET)
    delay = DelayLine()
    tracker = VehicleTracker(trk_cfg, vehicle=TARGET)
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

    # Periodic clocks: (rate, phase, priority, kind). Times are phase + k/rate (no drift).
    clocks = [
        (tm.telemetry_rate_hz, tm.telemetry_phase_s, 0, "telemetry"),
        (tm.tracker_rate_hz, tm.tracker_phase_s, 1, "tracker"),
        (tm.filter_rate_hz, tm.filter_phase_s, 2, "filter"),
        (tm.bridge_rate_hz, tm.bridge_phase_s, 3, "bridge"),
        (tm.record_rate_hz, 0.0, 4, "record"),
    ]
    ticks = [0] * len(clocks)

    def tick_time(i: int) -> float:
        rate, phase, _, _ = clocks[i]
        return phase % (1.0 / rate) + ticks[i] / rate

    while True:
        i = min(range(len(clocks)), key=lambda j: (tick_time(j), clocks[j][2]))
        now = tick_time(i)
        if now > t_end + 1e-9:
            break
        ticks[i] += 1
        kind = clocks[i][3]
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
        elif kind == "tracker":
            # Samples the sensor took up to now; those delivered by now reach the tracker.
            while sensing.next_sample_time_s() <= now:
                ts = sensing.next_sample_time_s()
                m = sensing.measure(ts, target_at(ts).position_ned_m)
                if m is not None:
                    delay.push(m)
            for m in delay.pop_due(now):
                tracker.add(m)
            est_t = tracker.predict_to(now)
            if est_t is None:
                continue
            seq["track"] += 1
            cov = 0.5 * (est_t.covariance + est_t.covariance.T)
            track = TrackState(
                stamp=now,
                seq=seq["track"],
                follower=FOLLOWER,
                target=TARGET,
                source=est_t.source,
                position_ned_m=_v3(est_t.position_ned_m),
                velocity_ned_mps=_v3(est_t.velocity_ned_mps),
                covariance=tuple(float(x) for x in cov.ravel()),
                newest_measurement_stamp=est_t.newest_measurement_stamp_s,
                measurement_age_s=max(0.0, est_t.age_s),
                oldest_input_stamp=est_t.newest_measurement_stamp_s,
            )
            if telemetry is None:
                continue
            nom = nominal_command(
                nom_cfg,
                np.asarray(telemetry.position_ned_m),
                np.asarray(telemetry.velocity_ned_mps),
                np.asarray(track.position_ned_m),
                np.asarray(track.velocity_ned_mps),
            )
            if not nom.valid:
                nominal_invalid += 1
                continue
            seq["desired"] += 1
            desired = VelocityCommand(
                stamp=now,
                seq=seq["desired"],
                follower=FOLLOWER,
                velocity_ned_mps=_v3(nom.velocity_ned_mps),
                law=nom_cfg.law,
                input_stamp=min(track.oldest_input_stamp, telemetry.stamp),
            )
        elif kind == "filter":
            out = node.step(now, track, telemetry, desired)
            seq["safe"] += 1
            safe = SafeCommand(
                stamp=now,
                seq=seq["safe"],
                follower=FOLLOWER,
                velocity_ned_mps=out.velocity_ned_mps,
                desired_velocity_ned_mps=out.desired_velocity_ned_mps,
                filter_mode=node_cfg.mode,
                status=out.status,
                h_m=out.h_m,
                active_constraints=out.active_constraints[:256],
                solver_status=out.solver_status[:64],
                solve_time_us=out.solve_time_us,
                input_ages_s=out.input_ages_s,
                input_stamp=out.input_stamp,
                valid_for_s=node_cfg.valid_for_s,
                track_seq=out.track_seq,
                state_seq=out.state_seq,
            )
            safe_arrival_s = now
            if track is not None:
                safe_track_stamp = {safe.seq: track.oldest_input_stamp}
            # the robust condition, replayed on the inputs from the first tick (CommandReplay)
            replay_v = None
            if (
                node_cfg.mode is FilterMode.ROBUST
                and track is not None
                and telemetry is not None
                and computed_by_core(out.solver_status)
            ):
                replay_v = replay.check(now, track, telemetry, out.velocity_ned_mps)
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
        elif kind == "bridge":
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


# --------------------------------------------------------------------------- running many


@dataclass(frozen=True)
class Job:
    """One run of a sweep: a label and the keyword arguments of :func:`run_scenario`."""

    label: str
    scenario: str
    kwargs: dict[str, Any]
    keep_trace: bool = False


@dataclass
class JobResult:
    label: str
    config: dict[str, Any]
    metrics: dict[str, Any] | None
    error: str | None = None
    trace: tuple[np.ndarray, np.ndarray] | None = None


def _run_job(job: Job) -> JobResult:
    try:
        r = run_scenario(job.scenario, **job.kwargs)
    except RuntimeError as exc:
        # The trajectory refused to build: it could not keep its own stated bounds.
        cfg = {"scenario": job.scenario, **{k: v for k, v in job.kwargs.items()}}
        return JobResult(
            job.label,
            cfg,
            {"target_out_of_bounds": True, "target_bounds_broken": ["trajectory_refused"]},
            error=f"trajectory: {exc}",
        )
    except Exception as exc:  # one broken run must not end the sweep; it is reported
        log.exception("run %s failed", job.label)
        cfg = {"scenario": job.scenario, **{k: v for k, v in job.kwargs.items()}}
        return JobResult(job.label, cfg, None, error=f"{type(exc).__name__}: {exc}")
    trace = None
    if job.keep_trace:
        step = max(1, len(r.t_s) // 1500)
        trace = (r.t_s[::step], r.distance_m[::step])
    return JobResult(job.label, r.config, r.metrics, None, trace)


def run_jobs(jobs: Sequence[Job], workers: int = 1, progress: bool = True) -> list[JobResult]:
    """Run jobs (in ``workers`` processes if > 1); results in job order, deterministic."""
    from tqdm import tqdm

    results: list[JobResult | None] = [None] * len(jobs)
    bar = tqdm(total=len(jobs), desc="sweep", unit="run", file=sys.stderr, disable=not progress)
    try:
        if workers <= 1 or len(jobs) <= 1:
            for k, job in enumerate(jobs):
                results[k] = _run_job(job)
                bar.update(1)
        else:
            with ProcessPoolExecutor(workers, mp_context=get_context("forkserver")) as pool:
                futures = {pool.submit(_run_job, job): k for k, job in enumerate(jobs)}
                for fut in as_completed(futures):
                    results[futures[fut]] = fut.result()
                    bar.update(1)
    finally:
        bar.close()
    return [r for r in results if r is not None]


# --------------------------------------------------------------------------- the sweeps


def _csv_floats(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        msg = f"expected comma-separated numbers, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None


def _csv_choices(choices: Sequence[str]) -> Callable[[str], list[str]]:
    def parse(text: str) -> list[str]:
        items = [x.strip() for x in text.split(",") if x.strip()]
        bad = [x for x in items if x not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"choose from {','.join(choices)}; got {text!r}")
        return items

    return parse


def _write_run_metrics(out_dir: Path, results: Sequence[JobResult]) -> None:
    for r in results:
        d = out_dir / "runs" / r.label
        d.mkdir(parents=True, exist_ok=True)
        payload = {"label": r.label, "error": r.error, "config": r.config, "metrics": r.metrics}
        (d / "metrics.json").write_text(json.dumps(summarise(payload), indent=2, default=str))


def _speed_line(results: Sequence[JobResult], wall_s: float, workers: int) -> str:
    ok = [r.metrics for r in results if r.metrics and "sim_s" in r.metrics]
    sim_s = sum(m["sim_s"] for m in ok)
    per_run = [m["sim_per_wall"] for m in ok]
    mean_ratio = float(np.mean(per_run)) if per_run else math.nan
    return (
        f"simulated {sim_s:.0f} s in {wall_s:.1f} s wall with {workers} worker(s): "
        f"{sim_s / max(wall_s, 1e-9):.1f} sim-s per wall-s overall, "
        f"{mean_ratio:.1f} per run (single core)"
    )


def _metric(r: JobResult, key: str) -> float:
    if r.metrics is None or r.error is not None:
        return math.nan
    v = r.metrics.get(key)
    return float(v) if isinstance(v, int | float) else math.nan


def _common_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    kw: dict[str, Any] = {"d_min_m": args.d_min, "law": args.law}
    if args.duration is not None:
        kw["duration_s"] = args.duration
    if args.track is not None:
        kw["trajectory_params"] = {"path": args.track}
    return kw


def _finish(
    args: argparse.Namespace,
    kind: str,
    results: Sequence[JobResult],
    wall_s: float,
    payload: dict[str, Any],
    title: str,
    sections: Sequence[tuple[str, Sequence[str], Sequence[Sequence[str]]]],
    notes: list[str],
    images: list[str],
) -> int:
    from services.lockstep import tables

    out: Path = args.out
    speed = _speed_line(results, wall_s, args.workers)
    notes = [*notes, f"Speed: {speed}."]
    errors = [r for r in results if r.error is not None and r.metrics is None]
    payload = {
        "kind": kind,
        "argv": list(args.argv),
        "speed": speed,
        "wall_s": wall_s,
        "errors": [{"label": r.label, "error": r.error} for r in errors],
        **payload,
        "runs": [
            {"label": r.label, "error": r.error, "config": r.config, "metrics": r.metrics}
            for r in results
        ],
    }
    (out / f"{kind}.json").write_text(json.dumps(summarise(payload), indent=2, default=str))
    _write_run_metrics(out, results)
    md, page = tables.write_report(out, kind, title, sections, notes, images)
    print(md.read_text())
    print(speed)
    print(f"wrote {out / (kind + '.json')}, {md}, {page}")
    for r in errors:
        log.error("run %s failed: %s", r.label, r.error)
    return 1 if errors else 0


def sweep_alpha(args: argparse.Namespace) -> int:
    from services.lockstep import tables

    jobs = [
        Job(
            f"alpha{alpha:g}-{mode}",
            args.scenario,
            {
                **_common_kwargs(args),
                "source": args.source,
                "mode": mode,
                "alpha": alpha,
                "seed": args.seed,
            },
            keep_trace=True,
        )
        for mode in args.modes
        for alpha in args.alphas
    ]
    wall0 = time.perf_counter()
    results = run_jobs(jobs, args.workers, progress=not args.no_progress)
    wall_s = time.perf_counter() - wall0
    by = {r.label: r for r in results}
    headers = ["α (1/s)", "Table I λ_mean (m)"]
    for mode in args.modes:
        headers += [f"{mode}: λ_mean", f"{mode}: λ_min", f"{mode}: t(λ<d) s"]
    rows = []
    ours: dict[str, list[float]] = {m: [] for m in args.modes}
    for alpha in args.alphas:
        row = [fmt_alpha(alpha), tables.fmt(PAPER_TABLE_I_M.get(alpha))]
        for mode in args.modes:
            r = by[f"alpha{alpha:g}-{mode}"]
            mean = _metric(r, "mean_distance")
            ours[mode].append(mean)
            row += [
                tables.fmt(mean),
                tables.fmt(_metric(r, "min_distance")),
                tables.fmt(_metric(r, "violation_time_s")),
            ]
        rows.append(row)
    out: Path = args.out
    images = [
        tables.plot_alpha(args.alphas, ours, PAPER_TABLE_I_M, args.d_min, out / "alpha.png"),
        tables.plot_distance_traces(
            {r.label: r.trace for r in results if r.trace is not None},
            args.d_min,
            f"λ(t), {args.scenario}, source {args.source}",
            out / "alpha_traces.png",
        ),
    ]
    notes = [
        f"Scenario {args.scenario}, source {args.source}, d_min {args.d_min} m, seed "
        f"{args.seed}, nominal law '{args.law}'"
        + (" (the paper's u_des = v_max·r, v_max = 1/s)" if args.law == "paper" else "")
        + ". Follower: PX4-like velocity loop (lag, acceleration limits), not a single "
        "integrator. λ_mean is time-weighted over the whole trajectory.",
    ]
    payload = {
        "paper_table_i_m": {str(k): v for k, v in PAPER_TABLE_I_M.items()},
        "table": {"headers": headers, "rows": rows},
    }
    return _finish(
        args,
        "alpha",
        results,
        wall_s,
        payload,
        "Mean distance vs α (paper Table I)",
        [("Table I", headers, rows)],
        notes,
        images,
    )


def fmt_alpha(alpha: float) -> str:
    return f"{alpha:g}"


def sweep_latency(args: argparse.Namespace) -> int:
    from services.lockstep import tables

    jobs = [
        Job(
            f"{source}-{mode}",
            args.scenario,
            {
                **_common_kwargs(args),
                "source": source,
                "mode": mode,
                "alpha": args.alpha,
                "seed": args.seed,
            },
            keep_trace=True,
        )
        for mode in args.modes
        for source in args.sources
    ]
    wall0 = time.perf_counter()
    results = run_jobs(jobs, args.workers, progress=not args.no_progress)
    wall_s = time.perf_counter() - wall0
    by = {r.label: r for r in results}
    headers = ["source", "latency (ms)", "Table II response (s)", "Table II λ_mean (m)"]
    for mode in args.modes:
        headers += [f"{mode}: response (s)", f"{mode}: λ_mean", f"{mode}: λ_min"]
    rows = []
    ours: dict[str, list[tuple[float, float]]] = {m: [] for m in args.modes}
    for source in args.sources:
        paper = PAPER_TABLE_II.get(source, (math.nan, math.nan, math.nan))
        lat_ms = default_config(source).latency_mean_s * 1e3  # type: ignore[arg-type]
        row = [source, tables.fmt(lat_ms, 0), tables.fmt(paper[1], 4), tables.fmt(paper[2])]
        for mode in args.modes:
            r = by[f"{source}-{mode}"]
            resp, mean = _metric(r, "response_time_s"), _metric(r, "mean_distance")
            ours[mode].append((resp, mean))
            row += [tables.fmt(resp, 4), tables.fmt(mean), tables.fmt(_metric(r, "min_distance"))]
        rows.append(row)
    out: Path = args.out
    images = [
        tables.plot_latency(args.sources, ours, PAPER_TABLE_II, out / "latency.png"),
        tables.plot_distance_traces(
            {r.label: r.trace for r in results if r.trace is not None},
            args.d_min,
            f"λ(t), {args.scenario}, α {args.alpha}",
            out / "latency_traces.png",
        ),
    ]
    notes = [
        f"Scenario {args.scenario}, α {args.alpha}, d_min {args.d_min} m, seed {args.seed}, "
        f"nominal law '{args.law}'. Response time: mean over localisation samples of the time "
        "from the sample being true to the first safe command computed from it reaching the "
        "vehicle (sensor latency + wait for the 50 Hz tracker and filter ticks + wait for the "
        "20 Hz setpoint stream).",
    ]
    payload = {
        "paper_table_ii": {k: list(v) for k, v in PAPER_TABLE_II.items()},
        "table": {"headers": headers, "rows": rows},
    }
    return _finish(
        args,
        "latency",
        results,
        wall_s,
        payload,
        "Response time and mean distance per localisation source (paper Table II)",
        [("Table II", headers, rows)],
        notes,
        images,
    )


def summarise_montecarlo(results: Sequence[JobResult], d_min_m: float) -> dict[str, dict[str, Any]]:
    """Per ``mode/source`` group: rates and distributions over the scored runs.

    Runs whose target broke its stated bounds are counted apart and not scored.
    """
    groups: dict[str, list[JobResult]] = {}
    for r in results:
        key = f"{r.config.get('mode')}/{r.config.get('source')}"
        groups.setdefault(key, []).append(r)
    summary: dict[str, dict[str, Any]] = {}
    for key, rs in groups.items():
        oob = [r for r in rs if r.metrics is not None and r.metrics.get("target_out_of_bounds")]
        failed = [r for r in rs if r.metrics is None]
        scored = [r for r in rs if r not in oob and r not in failed]
        mins = np.array([_metric(r, "min_distance") for r in scored])
        means = np.array([_metric(r, "mean_distance") for r in scored])
        close = np.array([_metric(r, "tracking_closeness_m") for r in scored])
        viol = np.array([_metric(r, "violation_time_s") for r in scored])
        resp = np.array([_metric(r, "response_time_s") for r in scored])
        n = len(scored)
        summary[key] = {
            "runs": len(rs),
            "scored": n,
            "target_out_of_bounds": len(oob),
            "target_out_of_bounds_labels": [r.label for r in oob],
            "failed": len(failed),
            "violation_rate": float(np.mean(mins < d_min_m)) if n else math.nan,
            "min_distance_min": float(mins.min()) if n else math.nan,
            "min_distance_p5": float(np.percentile(mins, 5)) if n else math.nan,
            "min_distance_p50": float(np.percentile(mins, 50)) if n else math.nan,
            "mean_distance": float(means.mean()) if n else math.nan,
            "tracking_closeness_m": float(close.mean()) if n else math.nan,
            "violation_time_s_mean": float(viol.mean()) if n else math.nan,
            "response_time_s": float(np.nanmean(resp)) if n else math.nan,
            "min_distances": mins.tolist(),
        }
    return summary


def _montecarlo_job(args: argparse.Namespace, seed: int, source: str, mode: str) -> Job:
    """``--targets 3d`` (default): a seeded 3-D erratic target from the falsifier's track
    family (any start from 70° below to 80° above, dives, charges, orbits, zigzags; inside
    the bounds by construction); ``level``: the ``--scenario`` (``erratic``: 5-15 m band)."""
    kw: dict[str, Any] = {
        **_common_kwargs(args),
        "source": source,
        "mode": mode,
        "alpha": args.alpha,
        "seed": seed,
    }
    scenario = args.scenario
    if args.targets == "3d" and args.track is None:
        from services.lockstep.falsify import random_track

        scenario = "replay"
        kw["trajectory"] = random_track(seed, duration_s=args.target_duration)
        kw.setdefault("duration_s", args.target_duration + 3.0)  # flight + its stop
    return Job(f"seed{seed}-{source}-{mode}", scenario, kw)


def sweep_montecarlo(args: argparse.Namespace) -> int:
    from services.lockstep import tables

    jobs = [
        _montecarlo_job(args, seed, source, mode)
        for seed in range(args.seed, args.seed + args.runs)
        for source in args.sources
        for mode in args.modes
    ]
    wall0 = time.perf_counter()
    results = run_jobs(jobs, args.workers, progress=not args.no_progress)
    wall_s = time.perf_counter() - wall0
    summary = summarise_montecarlo(results, args.d_min)
    headers = [
        "mode/source",
        "scored",
        "target out of bounds",
        "violation rate",
        "λ_min min (m)",
        "λ_min p5",
        "λ_min p50",
        "λ_mean (m)",
        "λ_mean − d_follow (m)",
        "t(λ<d) mean (s)",
        "response (s)",
    ]
    rows = [
        [
            key,
            str(s["scored"]),
            str(s["target_out_of_bounds"]),
            tables.fmt(s["violation_rate"]),
            tables.fmt(s["min_distance_min"]),
            tables.fmt(s["min_distance_p5"]),
            tables.fmt(s["min_distance_p50"]),
            tables.fmt(s["mean_distance"]),
            tables.fmt(s["tracking_closeness_m"]),
            tables.fmt(s["violation_time_s_mean"]),
            tables.fmt(s["response_time_s"], 4),
        ]
        for key, s in summary.items()
    ]
    out: Path = args.out
    images = [
        tables.plot_min_distance_histogram(
            {k: s["min_distances"] for k, s in summary.items()},
            args.d_min,
            out / "montecarlo_min_distance.png",
        )
    ]
    d_follow = NominalConfig().d_follow_m
    notes = [
        f"Scenario {args.scenario}, {args.runs} seeds from {args.seed}, α {args.alpha}, "
        f"d_min {args.d_min} m, nominal law '{args.law}' (d_follow {d_follow} m). Violation "
        "rate: share of scored runs with any λ < d_min. Runs whose target broke its stated "
        "speed/acceleration/jerk bounds are listed as 'target out of bounds' and not scored.",
    ]
    payload = {"summary": summary, "table": {"headers": headers, "rows": rows}}
    return _finish(
        args,
        "montecarlo",
        results,
        wall_s,
        payload,
        "Monte Carlo over erratic targets",
        [("Per mode and source", headers, rows)],
        notes,
        images,
    )


# --------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="safefollow sweep", description="lock-step sweeps of the follower pipeline"
    )
    sub = p.add_subparsers(dest="kind", required=True, metavar="KIND")
    modes = _csv_choices(MODES)
    sources = _csv_choices(SOURCES)

    def common(sp: argparse.ArgumentParser, scenario: str, law: str) -> None:
        sp.add_argument("--out", type=Path, default=None, help="output dir (out/sweep-<kind>)")
        sp.add_argument("--modes", type=modes, default=list(MODES), help="paper,aware,robust")
        sp.add_argument("--scenario", choices=trajectories.SCENARIOS, default=scenario)
        sp.add_argument("--law", choices=("paper", "follow"), default=law, help="nominal law")
        sp.add_argument(
            "--d-min",
            type=float,
            default=FilterConfig.model_fields["d_min_m"].default,
            help="d_min (m)",
        )
        sp.add_argument(
            "--track", metavar="FILE.csv", help="fly this t_s,north_m,east_m,down_m track (replay)"
        )
        sp.add_argument("--seed", type=int, default=0)
        sp.add_argument("--duration", type=float, default=None, help="cut scenario (s)")
        sp.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
        sp.add_argument("--no-progress", action="store_true", help="no progress bar")
        sp.add_argument("-v", "--verbose", action="store_true")

    a = sub.add_parser("alpha", help="mean distance vs α beside the paper's Table I")
    common(a, "forward", "paper")
    a.add_argument("--alphas", type=_csv_floats, default=sorted(PAPER_TABLE_I_M))
    a.add_argument("--source", choices=SOURCES, default="mocap")
    lat = sub.add_parser("latency", help="per source: response time, mean distance (Table II)")
    common(lat, "forward", "paper")
    lat.add_argument("--sources", type=sources, default=list(SOURCES))
    lat.add_argument("--alpha", type=float, default=1.0)
    mc = sub.add_parser("montecarlo", help="erratic targets over seeds × sources × modes")
    common(mc, "erratic", "follow")
    mc.add_argument("--runs", type=int, required=True, help="seeds")
    mc.add_argument("--sources", type=sources, default=["gps", "mocap", "uips"])
    mc.add_argument("--alpha", type=float, default=1.0)
    mc.add_argument(
        "--targets",
        choices=("3d", "level"),
        default="3d",
        help="3d: seeded 3-D erratic targets from above and below (default); level: --scenario",
    )
    mc.add_argument("--target-duration", type=float, default=12.0, help="3d target track (s)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    args.argv = argv
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if getattr(args, "runs", 1) < 1 or args.workers < 1:
        log.error("--runs and --workers must be >= 1")
        return 2
    if args.track is not None:
        args.scenario = "replay"  # a track file is flown as the replay scenario
        try:
            trajectories.read_track_csv(args.track)
        except ValueError as exc:
            print(f"safefollow sweep: --track: {exc}", file=sys.stderr)
            return 2
    if args.out is None:
        args.out = Path("out") / f"sweep-{args.kind}"
    args.out.mkdir(parents=True, exist_ok=True)
    kinds: dict[str, Callable[[argparse.Namespace], int]] = {
        "alpha": sweep_alpha,
        "latency": sweep_latency,
        "montecarlo": sweep_montecarlo,
    }
    return kinds[args.kind](args)


if __name__ == "__main__":
    raise SystemExit(main())
