"""Pure per-tick logic of the safety-filter service (no I/O; the lock-step evaluator runs it too).

Each tick takes the latest target track, follower state and nominal command, checks each
against its deadline (by *stamp*: when the quantity was true, so a backlog delivered after a
partition is stale however recently it arrived), and returns the command to publish:

- all inputs fresh: the CBF-QP result for ``u_des``;
- nominal command stale or missing: ``u_des = 0`` — still filtered, so a closing target is
  still escaped;
- track or follower state stale or missing: brake (zero velocity), or, if the last known
  geometry is already inside ``d_min``, retreat along −n at the retreat speed. Never the old
  command again.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from schemas.models import (
    FilterMode,
    FilterParameters,
    FilterStatus,
    NominalLaw,
    SolverOutcome,
    TrackState,
    VehicleState,
    VelocityCommand,
    as_vec3,
)
from services.safety_filter.cbf import FilterInputs, FilterResult, SafetyFilter
from services.safety_filter.config import (
    AUTOPILOT_LIMITS,
    FilterConfig,
    follow_autopilot_limits,
)

# The node and the core share one configuration (services/safety_filter/config.py); the old
# name stays for callers not yet moved.
FilterNodeConfig = FilterConfig


class BoundsMonitor:
    """Live check of the target track against the configured target bounds.

    The track is an estimate: a bound counts as broken only when the estimate breaks it by
    more than ``bounds_k_sigma`` of its own velocity uncertainty (speed: |v̂| − k·σ_v;
    acceleration: the velocity change over ``bounds_window_s``, less k·σ of both ends). The
    figures are lower bounds on what the target did, so a breach is a fact, not noise. On a
    breach the barrier plans with ``max(bound, seen) × bounds_widen_factor``, for speed and
    acceleration both, for ``bounds_hold_s`` after the last breach (never less than the
    configured bounds). Jerk is
    not observable from a velocity estimate at these rates; it is checked against the truth
    only (services/evaluation/bounds.py).
    """

    def __init__(self, config: FilterConfig) -> None:
        self.config = config
        self._history: deque[tuple[float, np.ndarray, float]] = deque()
        self._last_seq: int | None = None
        self._last_breach_s = -math.inf
        self.out_of_bounds = False
        self.out_of_bounds_ticks = 0
        self.v_seen_mps = 0.0
        self.a_seen_mps2 = 0.0
        self.a_used_mps2 = config.a_target_max_mps2
        self.v_used_mps = config.v_target_max_mps

    def update(self, now_s: float, track: TrackState | None) -> tuple[float, float]:
        """Feed the latest track (once per new seq); returns the (speed, acceleration) bounds
        the barrier is to plan with."""
        c = self.config
        if track is not None and track.seq != self._last_seq:
            self._last_seq = track.seq
            v = np.asarray(track.velocity_ned_mps, dtype=float)
            cov_v = np.asarray(track.covariance, dtype=float).reshape(6, 6)[3:, 3:]
            sigma_v = math.sqrt(max(0.0, float(np.linalg.eigvalsh(cov_v).max())))
            k = c.bounds_k_sigma
            speed_lo = max(0.0, float(np.linalg.norm(v)) - k * sigma_v)
            accel_lo = 0.0
            if self._history and track.stamp <= self._history[-1][0]:
                self._history.clear()  # the tracker restarted: a new history
            self._history.append((track.stamp, v, sigma_v))
            while len(self._history) > 1 and self._history[1][0] <= track.stamp - c.bounds_window_s:
                self._history.popleft()
            t0, v0, s0 = self._history[0]
            span = track.stamp - t0
            if span >= 0.5 * c.bounds_window_s:
                dv = float(np.linalg.norm(v - v0)) - k * math.hypot(sigma_v, s0)
                accel_lo = max(0.0, dv / span)
            self.v_seen_mps = max(self.v_seen_mps, speed_lo)
            self.a_seen_mps2 = max(self.a_seen_mps2, accel_lo)
            self.out_of_bounds = speed_lo > c.v_target_max_mps or accel_lo > c.a_target_max_mps2
            if self.out_of_bounds:
                self._last_breach_s = now_s
                # A target that breaks its speed bound breaks the model behind the accel one.
                seen = max(accel_lo, c.a_target_max_mps2)
                self.a_used_mps2 = max(self.a_used_mps2, seen * c.bounds_widen_factor)
                fast = max(speed_lo, c.v_target_max_mps)
                self.v_used_mps = max(self.v_used_mps, fast * c.bounds_widen_factor)
        if self.out_of_bounds:
            self.out_of_bounds_ticks += 1
        if now_s - self._last_breach_s > c.bounds_hold_s:
            self.a_used_mps2 = c.a_target_max_mps2
            self.v_used_mps = c.v_target_max_mps
        return self.v_used_mps, self.a_used_mps2


@dataclass(frozen=True)
class NodeOutput:
    velocity_ned_mps: tuple[float, float, float]
    desired_velocity_ned_mps: tuple[float, float, float]
    status: FilterStatus
    h_m: float
    active_constraints: tuple[str, ...]
    solver_status: SolverOutcome
    solve_time_us: float
    input_ages_s: dict[str, float]
    input_stamp: float
    stale_inputs: tuple[str, ...]
    track_seq: int | None = None
    state_seq: int | None = None
    target_out_of_bounds: bool = False
    a_target_used_mps2: float | None = None  # the bound the barrier planned with
    certificate_m: float | None = None  # robust: the backup certificate (m past d_min)
    escape_ned: tuple[float, float, float] | None = None  # robust: the escape that certified
    nominal_law: NominalLaw | None = None  # the law u_des came from; None: the filter's own


ZERO = (0.0, 0.0, 0.0)


def _certified_by(result: FilterResult) -> dict[str, Any]:
    """The robust core's certificate and escape, for the message (None in paper/aware)."""
    return {
        "certificate_m": result.certificate_m if math.isfinite(result.certificate_m) else None,
        "escape_ned": None if result.escape_ned is None else as_vec3(result.escape_ned),
    }


def choose_nominal(
    desired: VelocityCommand | None,
    takeoff: VelocityCommand | None,
    now_unix_s: float,
    deadline_s: float,
) -> VelocityCommand | None:
    """The nominal to filter: the bridge's take-off climb while it asks for one (fresh), else
    the tracker's command. The climb is filtered like any nominal: a target hovering over the
    take-off spot is kept d_min away, which an unfiltered climb would not do."""
    if takeoff is not None and now_unix_s - takeoff.stamp <= deadline_s:
        return takeoff
    return desired


class FilterNode:
    def __init__(self, config: FilterConfig) -> None:
        self.config = config
        self.filter = SafetyFilter(config)
        self.bounds = BoundsMonitor(config)
        self.last_result: FilterResult | None = None
        self.limits_from_autopilot: tuple[str, ...] = ()

    def parameters(self) -> FilterParameters:
        """The safety parameters in use now, for the service's status."""
        c, b = self.config, self.bounds
        return FilterParameters(
            mode=c.mode,
            d_min_m=c.d_min_m,
            alpha_per_s=c.alpha_per_s,
            robust_alpha_per_s=c.robust_alpha_per_s,
            k_sigma_pos=c.k_sigma_pos,
            k_sigma_vel=c.k_sigma_vel,
            v_target_max_mps=c.v_target_max_mps,
            a_target_max_mps2=c.a_target_max_mps2,
            j_target_max_mps3=c.j_target_max_mps3,
            a_target_used_mps2=self.filter.config.a_target_max_mps2,
            v_target_used_mps=self.filter.config.v_target_max_mps,
            target_out_of_bounds=b.out_of_bounds,
            out_of_bounds_ticks=b.out_of_bounds_ticks,
            v_target_seen_mps=b.v_seen_mps,
            a_target_seen_mps2=b.a_seen_mps2,
            v_xy_max_mps=c.v_xy_max_mps,
            v_z_up_max_mps=c.v_z_up_max_mps,
            v_z_dn_max_mps=c.v_z_dn_max_mps,
            limits_from_autopilot=self.limits_from_autopilot,
            rate_hz=c.rate_hz,
            trigger=c.trigger,
            dead_time_s=c.dead_time_s,
            correction_carry=c.correction_carry,
            carry_release=c.carry_release,
        )

    def follow_autopilot(self, values: Mapping[str, float]) -> dict[str, str]:
        """Plan with the autopilot's own velocity limits (its parameters as the bridge read
        them back). Returns the limits it could not take, with why; those stay configured."""
        new, refused = follow_autopilot_limits(self.config, values)
        self.limits_from_autopilot = tuple(p for p in AUTOPILOT_LIMITS if p not in refused)
        if new != self.config:
            self.config = new
            self._rebuild(new.model_copy(update={
                "v_target_max_mps": self.filter.config.v_target_max_mps,
                "a_target_max_mps2": self.filter.config.a_target_max_mps2,
            }))
        return refused

    def _rebuild(self, config: FilterConfig) -> None:
        old = self.filter
        self.filter = SafetyFilter(config)
        # The core's memory (commands still in flight through the dead time, last escape)
        # is about the vehicle, not the bound or the limits: it carries over.
        self.filter.carry_memory_from(old)

    def _plan_with(self, bounds: tuple[float, float]) -> None:
        """Rebuild the core when the target bounds it plans with change (rare: on a breach of
        the configured bounds, and when the widening expires)."""
        v_target_mps, a_target_mps2 = bounds
        used = self.filter.config
        if (v_target_mps, a_target_mps2) != (used.v_target_max_mps, used.a_target_max_mps2):
            self._rebuild(
                self.config.model_copy(
                    update={"v_target_max_mps": v_target_mps, "a_target_max_mps2": a_target_mps2}
                )
            )

    def step(
        self,
        now_unix_s: float,
        track: TrackState | None,
        follower: VehicleState | None,
        desired: VelocityCommand | None,
    ) -> NodeOutput:
        self._plan_with(self.bounds.update(now_unix_s, track))
        out = self._step(now_unix_s, track, follower, desired)
        return dataclasses.replace(
            out,
            target_out_of_bounds=self.bounds.out_of_bounds,
            a_target_used_mps2=self.filter.config.a_target_max_mps2,
        )

    def _step(
        self,
        now_unix_s: float,
        track: TrackState | None,
        follower: VehicleState | None,
        desired: VelocityCommand | None,
    ) -> NodeOutput:
        c = self.config
        ages: dict[str, float] = {}
        stale: list[str] = []
        if track is not None:
            ages["track"] = max(0.0, now_unix_s - track.newest_measurement_stamp)
        if follower is not None:
            ages["state"] = max(0.0, now_unix_s - follower.stamp)
        if desired is not None:
            ages["desired"] = max(0.0, now_unix_s - desired.stamp)
        if track is None or ages["track"] > c.effective_track_deadline_s:
            stale.append("track")
        if follower is None or ages["state"] > c.state_deadline_s:
            stale.append("state")
        u_des = ZERO
        law: NominalLaw | None = None
        if desired is None or ages["desired"] > c.desired_deadline_s:
            stale.append("desired")
        else:
            u_des, law = desired.velocity_ned_mps, desired.law

        # e2e latency is measured from the localisation sample the track rests on.
        if track is not None:
            input_stamp = track.oldest_input_stamp
        else:
            input_stamp = follower.stamp if follower is not None else now_unix_s

        if (
            c.mode is FilterMode.ROBUST
            and track is not None
            and "track" in stale
            and "state" not in stale
            and ages["track"] <= c.stale_retreat_limit_s
        ):
            return self._stale_track_retreat(now_unix_s, track, follower, ages, tuple(stale))
        if "track" in stale or "state" in stale:
            return self._brake(track, follower, u_des, ages, now_unix_s, tuple(stale))

        assert track is not None and follower is not None
        inputs = filter_inputs(c, now_unix_s, track, follower, u_des, ages["track"])
        result = self.filter.filter(inputs)
        self.last_result = result
        return NodeOutput(
            velocity_ned_mps=as_vec3(result.u_safe_ned_mps),
            desired_velocity_ned_mps=as_vec3(u_des),
            status=result.status,
            h_m=result.h_m if math.isfinite(result.h_m) else -c.d_min_m,
            active_constraints=result.active_constraints,
            solver_status=(
                SolverOutcome.OK
                if result.barrier_satisfied
                else SolverOutcome.BARRIER_UNSATISFIABLE
            ),
            solve_time_us=result.solve_time_us,
            input_ages_s=ages,
            input_stamp=input_stamp,
            stale_inputs=tuple(stale),
            track_seq=track.seq,
            state_seq=follower.seq,
            nominal_law=law,
            **_certified_by(result),
        )

    def _stale_track_retreat(
        self,
        now_unix_s: float,
        track: TrackState,
        follower: VehicleState | None,
        ages: dict[str, float],
        stale: tuple[str, ...],
    ) -> NodeOutput:
        """Robust mode with a track older than ``max_age_s``: braking is not safe against a
        target that keeps flying (it may be coming). Back away from where it was predicted to
        be, as fast as it could be coming (|v̂_t| + A·age), through the same QP: the robust
        row's age margins grow with the age, and floor/geofence rows still hold."""
        c = self.config
        assert follower is not None
        v_t = np.asarray(track.velocity_ned_mps, dtype=float)
        v_f = np.asarray(follower.velocity_ned_mps, dtype=float)
        p_t = np.asarray(track.position_ned_m, dtype=float) + v_t * max(
            0.0, now_unix_s - track.stamp
        )
        p_f = np.asarray(follower.position_ned_m, dtype=float) + v_f * max(
            0.0, now_unix_s - follower.stamp
        )
        r = p_t - p_f
        lam = float(np.linalg.norm(r))
        n = r / lam if lam > 1e-6 else np.array([0.0, 0.0, 1.0])
        speed = min(
            c.v_xy_max_mps, float(np.linalg.norm(v_t))
            + self.filter.config.a_target_max_mps2 * ages["track"]
            + 0.5
        )
        u_retreat = -n * speed
        result = self.filter.filter(
            FilterInputs(
                follower_position_ned_m=p_f,
                target_position_ned_m=p_t,
                target_velocity_ned_mps=v_t,
                u_des_ned_mps=u_retreat,
                follower_velocity_ned_mps=v_f,
                target_covariance=np.asarray(track.covariance, dtype=float).reshape(6, 6),
                target_age_s=ages["track"],
                stamp_s=now_unix_s,
            )
        )
        self.last_result = result
        return NodeOutput(
            velocity_ned_mps=as_vec3(result.u_safe_ned_mps),
            desired_velocity_ned_mps=as_vec3(u_retreat),
            status=FilterStatus.BRAKE_STALE_INPUT,
            h_m=result.h_m if math.isfinite(result.h_m) else -c.d_min_m,
            active_constraints=result.active_constraints,
            solver_status=SolverOutcome.STALE_TRACK_RETREAT,
            solve_time_us=result.solve_time_us,
            input_ages_s=ages,
            input_stamp=now_unix_s,  # a fresh decision, made because the track is old
            stale_inputs=stale,
            track_seq=track.seq,
            state_seq=follower.seq,
            **_certified_by(result),
        )

    def brake_output(self, now_unix_s: float) -> NodeOutput:
        """Zero velocity when the node itself failed (the shell's last line of defence; it
        logs why)."""
        return NodeOutput(
            velocity_ned_mps=ZERO,
            desired_velocity_ned_mps=ZERO,
            status=FilterStatus.RETREAT_SOLVER_ERROR,
            h_m=0.0,
            active_constraints=(),
            solver_status=SolverOutcome.NOT_RUN_NODE_ERROR,
            solve_time_us=0.0,
            input_ages_s={},
            input_stamp=now_unix_s,
            stale_inputs=(),
        )

    def _brake(
        self,
        track: TrackState | None,
        follower: VehicleState | None,
        u_des: tuple[float, float, float],
        ages: dict[str, float],
        input_stamp: float,
        stale: tuple[str, ...],
    ) -> NodeOutput:
        c = self.config
        velocity = ZERO
        h_m = math.nan
        if track is not None and follower is not None:
            r = np.asarray(track.position_ned_m) - np.asarray(follower.position_ned_m)
            lam = float(np.linalg.norm(r))
            h_m = lam - c.d_min_m
            if h_m < 0.0 and lam > 1e-3:
                v = -r / lam * min(c.retreat_speed_mps, c.v_xy_max_mps)
                v[2] = min(max(v[2], -c.v_z_up_max_mps), c.v_z_dn_max_mps)
                velocity = as_vec3(v)
        return NodeOutput(
            velocity_ned_mps=velocity,
            desired_velocity_ned_mps=u_des,
            status=FilterStatus.BRAKE_STALE_INPUT,
            h_m=h_m if math.isfinite(h_m) else 0.0,
            active_constraints=(),
            solver_status=SolverOutcome.NOT_RUN_STALE_INPUT,
            solve_time_us=0.0,
            input_ages_s=ages,
            # A brake is a fresh decision made because inputs are missing: stamped now, so the
            # bridge's stale-input gate lets it through (it would brake anyway).
            input_stamp=input_stamp,
            stale_inputs=stale,
        )


def filter_inputs(
    config: FilterConfig,
    now_unix_s: float,
    track: TrackState,
    follower: VehicleState,
    u_des_ned_mps: tuple[float, float, float],
    track_age_s: float,
) -> FilterInputs:
    """The core's inputs at a tick from the messages it rests on (also used to check a
    recorded command against its barrier rows)."""
    target_ned_m = np.asarray(track.position_ned_m, dtype=float)
    follower_ned_m = np.asarray(follower.position_ned_m, dtype=float)
    if config.mode is not FilterMode.ROBUST:
        return FilterInputs(
            follower_position_ned_m=follower_ned_m,
            target_position_ned_m=target_ned_m,
            target_velocity_ned_mps=np.asarray(track.velocity_ned_mps, dtype=float),
            u_des_ned_mps=np.asarray(u_des_ned_mps, dtype=float),
        )
    # Both estimates are brought to the tick along their own velocities (constant-velocity
    # prediction, as the tracker does), and the track's age is the full age of its newest
    # measurement at the tick: the margins grow with it.
    v_t = np.asarray(track.velocity_ned_mps, dtype=float)
    v_f = np.asarray(follower.velocity_ned_mps, dtype=float)
    track_lead_s = max(0.0, now_unix_s - track.stamp)
    state_lead_s = max(0.0, now_unix_s - follower.stamp)
    return FilterInputs(
        follower_position_ned_m=follower_ned_m + v_f * state_lead_s,
        target_position_ned_m=target_ned_m + v_t * track_lead_s,
        target_velocity_ned_mps=v_t,
        u_des_ned_mps=np.asarray(u_des_ned_mps, dtype=float),
        follower_velocity_ned_mps=v_f,
        target_covariance=np.asarray(track.covariance, dtype=float).reshape(6, 6),
        target_age_s=track_age_s,
        stamp_s=now_unix_s,  # the plan places the commands in flight by their issue times
    )


class CommandReplay:
    """Checks recorded commands against the filter's own safety condition, in its mode.

    The robust core is stateful (it replays the commands still in flight through the dead
    time, and tries last tick's escape first), so a command is checked by replaying the
    recorded commands, in order, through a fresh core with the inputs rebuilt from the
    recorded track and telemetry each was computed from: each recorded command is put to the
    core as the desired velocity. A safe one comes back unchanged (the core keeps a u_des that
    meets its conditions, and so builds the same history the live core had); an unsafe one is
    moved, by the distance :meth:`check` returns (m/s; 0 when accepted as it is). Feed every
    command the live core computed (all but the node's own brakes), in order. The configured
    target bounds are used: a widened bound only shrinks what the core accepts.
    """

    def __init__(self, config: FilterConfig) -> None:
        self.config = config
        # the replay asks whether a command is certified, so the command itself must be its
        # reference: with a carry, a certified command would come back moved by the last
        # tick's correction and count as a violation
        self.filter = SafetyFilter(config.model_copy(update={"correction_carry": 0.0}))

    def check(
        self,
        command_stamp: float,
        track: TrackState,
        follower: VehicleState,
        command_ned_mps: tuple[float, float, float],
        escape_ned: tuple[float, float, float] | None = None,
    ) -> float:
        if escape_ned is not None:  # recorded: start from the escape the live core tried
            self.filter.prefer_escape(escape_ned)
        age_s = max(0.0, command_stamp - track.newest_measurement_stamp)
        inputs = filter_inputs(self.config, command_stamp, track, follower, command_ned_mps, age_s)
        result = self.filter.filter(inputs)
        u = np.asarray(command_ned_mps, dtype=float)
        self.filter.record_flown(u)  # what flew is the recorded command, not the replay's
        return float(np.linalg.norm(result.u_safe_ned_mps - u))


def computed_by_core(solver_status: SolverOutcome) -> bool:
    """Whether the live core computed a command (the node's own brakes it did not)."""
    return solver_status.computed_by_core
