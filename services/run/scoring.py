"""``metrics.json`` and the report from a run's recording (truth, never a service's claim):
distances, target bounds, the barrier rows re-checked from the recorded inputs (the robust
ones by replaying every command through a fresh core), closeness and smoothness, command
statistics and, per fault, the time to a safe state and back to following."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from schemas import (
    BridgePhase,
    FilterMode,
    FilterParameters,
    SafeCommand,
    ServiceStatus,
    TrackState,
    VehicleState,
)
from schemas.keys import Keys
from services.evaluation.bounds import TargetBounds, check_target_bounds
from services.evaluation.closeness import closeness_metrics, smoothness_metrics
from services.evaluation.metrics import (
    barrier_row_violation,
    distance_metrics,
    distance_series,
    interpolate_positions,
    percentiles,
    summarise,
)
from services.run.metrics import resume_time_s
from services.run.recorder import read_recording
from services.run.report import RunSeries, fault_events, source_switch_events
from services.run.report_html import write_html
from services.run.report_plots import make_plots
from services.safety_filter.config import FilterConfig, safety_overrides
from services.safety_filter.node import CommandReplay, computed_by_core
from services.tracker.nominal import NominalConfig

# A filter process starts its SafeCommand seq at 1: a lower seq than the last is a restart when
# small, else an old command replayed onto the key (a fault, an attack).
RESTART_SEQ = 25
# The robust replay (CommandReplay) starts each command from the escape the live core
# certified it with (SafeCommand.backup_escape_ned), so a command the core computed comes back
# unchanged; what can still move it a little is what the replay does not rebuild (target
# bounds the live node widened, limits read from the autopilot mid-flight). Beyond this it
# counts as a violation; every move counts in ``robust_replay_moved``.
ROBUST_REPLAY_TOL_MPS = 0.5


def analyse(out_dir: Path, args: argparse.Namespace, facts: dict[str, Any]) -> dict[str, Any]:
    """metrics.json and the report from the recording."""
    keys = Keys(args.prefix)
    truth: dict[str, list[VehicleState]] = {"follower": [], "target": []}
    tracks: dict[int, TrackState] = {}
    telemetry: dict[int, VehicleState] = {}
    commands: list[SafeCommand] = []
    bridge_phases: list[tuple[float, BridgePhase]] = []
    stale_by_instance: dict[str, int] = {}
    reported: FilterParameters | None = None
    for rec in read_recording(out_dir / "recording.mcap"):
        m = rec.message
        if isinstance(m, ServiceStatus) and m.filter_parameters is not None:
            reported = m.filter_parameters  # the last report: what the filter used
        if isinstance(m, ServiceStatus) and m.service == "mavlink-bridge":
            if m.bridge_phase is not None:
                bridge_phases.append((m.stamp, m.bridge_phase))
            stale_by_instance[m.instance] = max(
                stale_by_instance.get(m.instance, 0), m.counters.get("forwarded_stale_input", 0)
            )
        if isinstance(m, VehicleState) and rec.key == keys.truth(m.vehicle):
            truth.setdefault(m.vehicle, []).append(m)
        elif isinstance(m, VehicleState) and rec.key == keys.telemetry("follower"):
            telemetry[m.seq] = m
        elif isinstance(m, TrackState):
            tracks[m.seq] = m
        elif isinstance(m, SafeCommand):
            commands.append(m)
    t0 = facts.get("first_flying_unix")
    t1 = facts.get("follow_end_unix", float("inf"))
    if t0 is None:
        t0 = truth["target"][0].stamp if truth["target"] else 0.0

    def arrays(states: list[VehicleState]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sel = [s for s in states if t0 <= s.stamp <= t1]
        if not sel:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        return (
            np.array([s.stamp for s in sel]) - t0,
            np.array([s.position_ned_m for s in sel]),
            np.array([s.velocity_ned_mps for s in sel]),
        )

    tf, pf, vf = arrays(truth["follower"])
    tt, pt, vt = arrays(truth["target"])
    # Scored and checked with the parameters the filter reported it used, never the CLI's.
    # ``args.filter``: what the command asked for (resolve_stack_arguments), when it knows.
    expected: FilterConfig | None = getattr(args, "filter", None)
    base = expected if expected is not None else FilterConfig()
    if reported is None:
        facts.setdefault("error", "the safety filter reported no parameters")
    elif expected is not None and (reported.mode, reported.d_min_m, reported.alpha_per_s) != (
        expected.mode, expected.d_min_m, expected.alpha_per_s
    ):
        facts.setdefault(
            "error",
            f"the filter used mode={reported.mode} d_min={reported.d_min_m} "
            f"alpha={reported.alpha_per_s}, not the requested mode={expected.mode} "
            f"d_min={expected.d_min_m} alpha={expected.alpha_per_s}",
        )
    d_min = reported.d_min_m if reported is not None else float("nan")
    series = distance_series(tf, pf, tt, pt) if tf.size and tt.size else None
    dm = (
        distance_metrics(series, d_min)
        if series is not None
        else distance_metrics(
            distance_series(np.zeros(0), np.zeros((0, 3)), np.zeros(1), np.zeros((1, 3))),
            d_min,
        )
    )
    in_window = [s for s in truth["target"] if t0 <= s.stamp <= t1]
    bounds = check_target_bounds(
        np.array([s.stamp for s in in_window]),
        np.array([s.velocity_ned_mps for s in in_window]).reshape(-1, 3),
        np.array([s.acceleration_ned_mps2 for s in in_window]).reshape(-1, 3),
        TargetBounds(
            base.v_target_max_mps if reported is None else reported.v_target_max_mps,
            base.a_target_max_mps2 if reported is None else reported.a_target_max_mps2,
            base.j_target_max_mps3 if reported is None else reported.j_target_max_mps3,
        ),
    )

    scored = [c for c in commands if t0 <= c.stamp <= t1]
    active = [c.status.value != "unchanged" for c in scored]
    solve = [c.solve_time_us for c in scored if c.solve_time_us > 0]
    # The barrier rows of the mode the filter reported, checked from the recorded inputs:
    # paper/aware derived independently of the filter; robust by replaying the recorded
    # commands through a fresh core on the recorded inputs (services/safety_filter/node.py).
    row_config = (
        base.model_copy(
            # what the filter reported it used (rate_hz sets the replay's tick); a field an
            # older filter did not report stays the run's own
            update=reported.model_dump(include=set(FilterConfig.model_fields), exclude_none=True)
        )
        if reported is not None
        else None
    )
    checked = violated = 0
    worst = -float("inf")
    replay = CommandReplay(row_config) if row_config is not None else None
    last_seq = -1
    moved = unverifiable = 0
    # The robust replay needs every command the core computed, in order (its memory is the
    # commands in flight through the dead time). After one the recording lacks (a seq gap,
    # or a command whose track or telemetry was not recorded), the replay starts afresh and
    # the commands of the next dead time cannot be judged: counted, not checked.
    memory_s = row_config.dead_time_s if row_config is not None else 0.0
    unverified_until_s = -math.inf
    for c in commands:
        if c.seq <= last_seq:
            if c.seq > RESTART_SEQ:
                continue  # an old command again (a replay attack, a duplicate): not computed now
            if row_config is not None:  # a restarted filter: a fresh core
                replay = CommandReplay(row_config)
        missed = 0 <= last_seq < c.seq - 1
        last_seq = c.seq
        tr, st = tracks.get(c.track_seq or -1), telemetry.get(c.state_seq or -1)
        if row_config is not None and (missed or tr is None or st is None):
            replay = CommandReplay(row_config)
            unverified_until_s = c.stamp + memory_s
        if tr is None or st is None or row_config is None or replay is None:
            continue
        if row_config.mode is FilterMode.ROBUST:
            if not computed_by_core(c.solver_status):
                continue  # the node's own brake: the core did not run
            # every command the core computed goes through the replay, in order (its history)
            v = replay.check(c.stamp, tr, st, c.velocity_ned_mps, c.backup_escape_ned)
        else:
            v = barrier_row_violation(
                np.array(st.position_ned_m),
                np.array(tr.position_ned_m),
                np.array(tr.velocity_ned_mps),
                np.array(c.velocity_ned_mps),
                row_config.alpha_per_s,
                row_config.d_min_m,
                row_config.mode.value,
            )
        if not (t0 <= c.stamp <= t1) or c.status.value not in ("unchanged", "filtered"):
            continue
        robust = row_config.mode is FilterMode.ROBUST
        if robust and c.stamp <= unverified_until_s + 1e-9:
            unverifiable += 1
            continue
        checked += 1
        worst = max(worst, v)
        violated += v > (ROBUST_REPLAY_TOL_MPS if robust else 1e-4)
        moved += robust and v > 1e-4
    gaps = np.diff([c.stamp for c in commands]) if len(commands) > 1 else np.zeros(0)
    bridge = facts.get("statuses", {}).get("mavlink-bridge", {}).get("counters", {})

    def ms(name: str) -> float | None:
        v = bridge.get(f"e2e_latency_{name}_us")
        return None if v is None else v / 1000.0

    stale_forwarded = sum(stale_by_instance.values())
    statuses: dict[str, int] = {}
    for c in scored:
        statuses[c.status.value] = statuses.get(c.status.value, 0) + 1
    stand_off_m = NominalConfig(
        d_min_m=d_min if math.isfinite(d_min) else args.filter.d_min_m,
        d_follow_m=getattr(args, "stand_off", None),  # the container recorder sets none
    ).stand_off_m
    close = (
        closeness_metrics(series.t_s, series.distance_m, stand_off_m, d_min)
        if series is not None
        else closeness_metrics(np.zeros(0), np.zeros(0), stand_off_m, d_min)
    )
    smooth = smoothness_metrics(
        tf, vf, pf,
        interpolate_positions(tf, tt, pt) if tt.size else pf,
        np.array([c.stamp for c in scored]),
        np.array([c.velocity_ned_mps for c in scored]).reshape(-1, 3),
        np.array(active, dtype=bool),
    )
    metrics = {
        **dm,
        **bounds,
        "closeness": close,
        "smoothness": smooth,
        "filter_target_out_of_bounds_ticks": (
            reported.out_of_bounds_ticks if reported is not None else None
        ),
        "response_time_s": (ms("p50") or float("nan")) / 1000.0,
        "filter_active_fraction": float(np.mean(active)) if active else float("nan"),
        "qp_solve_us": {k: v for k, v in percentiles(solve).items() if k in ("p50", "p99")},
        "e2e_latency_ms": {"p50": ms("p50"), "p99": ms("p99"), "max": ms("max")},
        "commands": {
            "published": len(scored),
            "by_status": statuses,
            "barrier_rows_checked": checked,
            "barrier_row_violations": int(violated),
            "barrier_rows_unverifiable": unverifiable,
            "worst_row_violation_mps": worst if checked else None,
            "robust_replay_moved": moved,
            "safe_command_max_gap_ms": float(gaps.max() * 1000) if gaps.size else None,
            "setpoint_max_gap_ms": bridge.get("setpoint_max_gap_ms"),
            "stale_blocked_at_bridge": bridge.get("bridge.cmd.stale_blocked"),
            "forwarded_with_stale_inputs": stale_forwarded,
            "barrier_rows_mode": row_config.mode.value if row_config is not None else None,
        },
        "run": {
            k: facts.get(k)
            for k in ("wall_s", "landed", "landing", "error", "recorded", "exit_codes", "ports")
        },
        "config": {
            "scenario": args.scenario,
            "track": getattr(args, "track", None),
            "source": args.source,
            # as the safety filter reported them in its status (None: it never did)
            "mode": reported.mode.value if reported is not None else None,
            "alpha_per_s": reported.alpha_per_s if reported is not None else None,
            "d_min_m": reported.d_min_m if reported is not None else None,
            "filter": reported.model_dump(mode="json") if reported is not None else None,
            "requested_filter": safety_overrides(args),
            "law": args.law,
            "seed": args.seed,
            "filter_rate_hz": args.filter_rate,
            "prefix": args.prefix,
        },
    }
    # How long until PX4 let the vehicle arm: from the run's start (launch included), and how
    # long PX4 refused the bridge's ARM requests (its estimator converging).
    armed_at = [s.stamp for s in telemetry.values() if s.armed]
    start_unix = facts.get("start_unix")
    metrics["run"]["time_to_arm_s"] = (
        min(armed_at) - start_unix if armed_at and start_unix is not None else None
    )
    wait_ms = bridge.get("arm_wait_ms")
    metrics["run"]["arm_refused_s"] = wait_ms / 1000.0 if wait_ms is not None else None
    metrics["run"]["autopilot_clock_skew_ppm"] = bridge.get("clock.skew_ppm")
    if facts.get("faults"):
        # The autopilot's own failsafe (it left OFFBOARD) is a safe state too: it is what
        # holds the vehicle while the bridge is dead.
        autopilot_failsafe = [
            (m.stamp, BridgePhase.HOLD)
            for m in truth["follower"]
            if m.mode not in (None, "OFFBOARD") and t0 <= m.stamp <= t1  # not the landing
        ]
        metrics["faults"] = fault_metrics(
            facts["faults"],
            series,
            t0,
            commands,
            bridge_phases + autopilot_failsafe,
            stale_forwarded,
        )
    metrics["run"]["error"] = facts.get("error")
    metrics = summarise(metrics)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    if series is not None:
        t_cmd = np.array([c.stamp - t0 for c in scored])
        run_series = RunSeries(
            tf,
            pf,
            vf,
            tt,
            pt,
            vt,
            series.t_s,
            series.distance_m,
            t_cmd,
            np.array(active, dtype=float),
            cmd_status=[c.status.value for c in scored],
            cmd_h_m=np.array([c.h_m for c in scored]),
            events=fault_events(facts.get("faults"), t0)
            + source_switch_events(((tr.stamp, tr.source) for tr in tracks.values()), t0),
            t0_unix=t0,
        )
        title = f"{args.scenario} / {args.source} / {metrics['config']['mode']}"
        images = make_plots(run_series, d_min, out_dir, title)
        write_html(out_dir, f"safefollow run: {title}", images, metrics, run_series)
    return metrics


SAFE_STATUSES = {
    "brake_stale_input",
    "retreat_infeasible",
    "retreat_solver_error",
    "retreat_bad_input",
    "retreat_coincident",
}
NORMAL_STATUSES = {"unchanged", "filtered"}


def fault_metrics(
    faults: list[dict[str, Any]],
    series: Any,
    t0: float,
    commands: list[SafeCommand],
    bridge_phases: list[tuple[float, BridgePhase]],
    stale_forwarded: int,
) -> list[dict[str, Any]]:
    """Per fault: min distance during it, time to a safe state, time to normal following."""
    out = []
    for f in faults:
        start, end = f.get("started_unix"), f.get("ended_unix")
        row: dict[str, Any] = {
            **f,
            "min_distance_during": None,
            "time_to_safe_s": None,
            "time_to_resume_s": None,
            "commands_forwarded_with_stale_inputs": stale_forwarded,
        }
        if start is None:
            out.append(row)
            continue
        end = end if end is not None else start
        if series is not None and series.t_s.size:
            t_abs = series.t_s + t0
            during = (t_abs >= start) & (t_abs <= max(end, start + 1.0))
            if during.any():
                row["min_distance_during"] = float(series.distance_m[during].min())
        # Safe state: the filter braking/retreating, or the bridge holding/braking.
        safe_times = [
            c.stamp for c in commands if c.stamp >= start and c.status.value in SAFE_STATUSES
        ]
        safe_times += [t for t, ph in bridge_phases if t >= start and ph is BridgePhase.HOLD]
        if safe_times:
            row["time_to_safe_s"] = min(safe_times) - start
        # Normal following: the bridge in FOLLOW after the fault's own hold (not the landing's)
        # and the filter's commands normal again.
        row["time_to_resume_s"] = resume_time_s(
            start,
            end,
            bridge_phases,
            [c.stamp for c in commands if c.status.value in NORMAL_STATUSES],
        )
        out.append(row)
    return out
