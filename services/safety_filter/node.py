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

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from schemas.models import FilterStatus, TrackState, VehicleState, VelocityCommand
from services.safety_filter.cbf import FilterConfig, FilterInputs, FilterResult, SafetyFilter


class FilterNodeConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: str = Field("aware", pattern="^(paper|aware|robust)$")
    alpha_per_s: float = Field(1.0, gt=0.0, le=100.0)
    d_min_m: float = Field(3.0, gt=0.0, le=1000.0)
    v_xy_max_mps: float = Field(12.0, gt=0.0, le=50.0, description="PX4 MPC_XY_VEL_MAX")
    v_z_up_max_mps: float = Field(3.0, gt=0.0, le=20.0, description="PX4 MPC_Z_VEL_MAX_UP")
    v_z_dn_max_mps: float = Field(1.5, gt=0.0, le=20.0, description="PX4 MPC_Z_VEL_MAX_DN")
    limit_shape: str = Field("norm", pattern="^(norm|box)$")
    retreat_speed_mps: float = Field(2.0, ge=0.0, le=20.0)
    rate_hz: float = Field(50.0, ge=1.0, le=1000.0)
    track_deadline_s: float = Field(
        0.5, gt=0.0, le=5.0, description="oldest target measurement the filter will act on"
    )
    state_deadline_s: float = Field(0.3, gt=0.0, le=5.0, description="oldest follower state")
    desired_deadline_s: float = Field(0.3, gt=0.0, le=5.0, description="oldest nominal command")
    valid_for_s: float = Field(
        0.3, gt=0.0, le=5.0, description="how long the bridge may use a published command"
    )
    # robust mode (docs/robust-cbf.md); paper/aware ignore these
    a_target_max_mps2: float = Field(
        3.5, gt=0.0, le=50.0, description="assumed bound on |target acceleration| (m/s²)"
    )
    max_age_s: float = Field(
        0.5,
        gt=0.0,
        le=5.0,
        description="robust: oldest track the guarantee covers; older tracks retreat (s)",
    )
    stale_retreat_limit_s: float = Field(
        10.0,
        gt=0.0,
        le=120.0,
        description="robust: a stale track younger than this makes the follower back away "
        "from where the target may be; older than this it only brakes (s)",
    )
    k_sigma_pos: float = Field(
        2.5, ge=0.0, le=10.0, description="k-sigma of the track position covariance along n"
    )
    k_sigma_vel: float = Field(
        # 1.5: with 0.5, 7 % of 200 GPS Monte Carlo runs came inside d_min (GPS tracks carry
        # ~2 m/s of velocity uncertainty); 1.5 cleared every one of them.
        1.5, ge=0.0, le=10.0, description="k-sigma of the track velocity covariance along n"
    )
    v_follower_err_mps: float = Field(
        0.6, ge=0.0, le=5.0, description="bound on the autopilot's velocity-estimate error"
    )
    follower_gain_per_s: float = Field(
        1.8, gt=0.0, le=20.0, description="velocity-loop gain K: a ≈ K(u − v_f) (MPC_XY_VEL_P_ACC)"
    )
    follower_accel_err_mps2: float = Field(
        2.0, ge=0.0, le=20.0, description="bound on the loop's deviation from a = K(u − v_f)"
    )
    a_brake_mps2: float = Field(
        3.0, gt=0.0, le=20.0, description="relative braking deceleration the barrier plans with"
    )
    dead_time_s: float = Field(
        0.3, gt=0.0, le=2.0, description="tick + bridge hold + PX4 loop latency + attitude lag"
    )
    robust_alpha_per_s: float = Field(
        8.0, gt=0.0, le=100.0, description="class-K gain of the robust barrier (1/s)"
    )
    # every mode
    altitude_floor_m: float | None = Field(
        # A retreat straight down from a target above must not end in the ground.
        2.0, ge=-1000.0, le=10000.0, description="keep altitude (−z, NED) at or above this (m)"
    )
    geofence_ned_m: tuple[tuple[float, float, float], tuple[float, float, float]] | None = Field(
        None, description="box geofence ((min n, e, d), (max n, e, d)) in the local NED frame (m)"
    )

    @model_validator(mode="after")
    def _fence_ordered(self) -> FilterNodeConfig:
        if self.geofence_ned_m is not None:
            lo, hi = self.geofence_ned_m
            if not all(a < b for a, b in zip(lo, hi, strict=True)):
                raise ValueError(
                    f"geofence_ned_m needs min < max per axis, got {self.geofence_ned_m}"
                )
        return self

    @property
    def effective_track_deadline_s(self) -> float:
        """Robust mode never acts on a track older than the age its guarantee covers."""
        if self.mode == "robust":
            return min(self.track_deadline_s, self.max_age_s)
        return self.track_deadline_s

    def filter_config(self) -> FilterConfig:
        return FilterConfig(
            mode=self.mode,  # type: ignore[arg-type]
            alpha_per_s=self.alpha_per_s,
            d_min_m=self.d_min_m,
            v_xy_max_mps=self.v_xy_max_mps,
            v_z_up_max_mps=self.v_z_up_max_mps,
            v_z_dn_max_mps=self.v_z_dn_max_mps,
            limit_shape=self.limit_shape,  # type: ignore[arg-type]
            retreat_speed_mps=self.retreat_speed_mps,
            a_target_max_mps2=self.a_target_max_mps2,
            max_age_s=self.max_age_s,
            k_sigma_pos=self.k_sigma_pos,
            k_sigma_vel=self.k_sigma_vel,
            v_follower_err_mps=self.v_follower_err_mps,
            follower_gain_per_s=self.follower_gain_per_s,
            follower_accel_err_mps2=self.follower_accel_err_mps2,
            a_brake_mps2=self.a_brake_mps2,
            dead_time_s=self.dead_time_s,
            robust_alpha_per_s=self.robust_alpha_per_s,
            altitude_floor_m=self.altitude_floor_m,
            geofence_ned_m=self.geofence_ned_m,
        )


@dataclass(frozen=True)
class NodeOutput:
    velocity_ned_mps: tuple[float, float, float]
    desired_velocity_ned_mps: tuple[float, float, float]
    status: FilterStatus
    h_m: float
    active_constraints: tuple[str, ...]
    solver_status: str
    solve_time_us: float
    input_ages_s: dict[str, float]
    input_stamp: float
    stale_inputs: tuple[str, ...]
    track_seq: int | None = None
    state_seq: int | None = None


ZERO = (0.0, 0.0, 0.0)


def _t3(v: np.ndarray | tuple[float, ...]) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


class FilterNode:
    def __init__(self, config: FilterNodeConfig) -> None:
        self.config = config
        self.filter = SafetyFilter(config.filter_config())
        self.last_result: FilterResult | None = None

    def step(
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
        if desired is None or ages["desired"] > c.desired_deadline_s:
            stale.append("desired")
        else:
            u_des = desired.velocity_ned_mps

        # e2e latency is measured from the localisation sample the track rests on.
        if track is not None:
            input_stamp = track.oldest_input_stamp
        else:
            input_stamp = follower.stamp if follower is not None else now_unix_s

        if (
            c.mode == "robust"
            and track is not None
            and "track" in stale
            and "state" not in stale
            and ages["track"] <= c.stale_retreat_limit_s
        ):
            return self._stale_track_retreat(now_unix_s, track, follower, ages, tuple(stale))
        if "track" in stale or "state" in stale:
            return self._brake(track, follower, u_des, ages, now_unix_s, tuple(stale))

        assert track is not None and follower is not None
        target_ned_m = np.asarray(track.position_ned_m, dtype=float)
        follower_ned_m = np.asarray(follower.position_ned_m, dtype=float)
        inputs = FilterInputs(
            follower_position_ned_m=follower_ned_m,
            target_position_ned_m=target_ned_m,
            target_velocity_ned_mps=np.asarray(track.velocity_ned_mps),
            u_des_ned_mps=np.asarray(u_des),
        )
        if c.mode == "robust":
            # Both estimates are brought to the tick along their own velocities (constant-
            # velocity prediction, as the tracker does), and the track's age is the full age
            # of its newest measurement at the tick: the margins grow with it.
            v_t = np.asarray(track.velocity_ned_mps, dtype=float)
            v_f = np.asarray(follower.velocity_ned_mps, dtype=float)
            track_lead_s = max(0.0, now_unix_s - track.stamp)
            state_lead_s = max(0.0, now_unix_s - follower.stamp)
            inputs = FilterInputs(
                follower_position_ned_m=follower_ned_m + v_f * state_lead_s,
                target_position_ned_m=target_ned_m + v_t * track_lead_s,
                target_velocity_ned_mps=v_t,
                u_des_ned_mps=np.asarray(u_des),
                follower_velocity_ned_mps=v_f,
                target_covariance=np.asarray(track.covariance, dtype=float).reshape(6, 6),
                target_age_s=ages["track"],
            )
        result = self.filter.filter(inputs)
        self.last_result = result
        return NodeOutput(
            velocity_ned_mps=_t3(result.u_safe_ned_mps),
            desired_velocity_ned_mps=_t3(u_des),
            status=FilterStatus(result.status.value),
            h_m=result.h_m if math.isfinite(result.h_m) else -c.d_min_m,
            active_constraints=result.active_constraints,
            solver_status="ok" if result.barrier_satisfied else "barrier_unsatisfiable",
            solve_time_us=result.solve_time_us,
            input_ages_s=ages,
            input_stamp=input_stamp,
            stale_inputs=tuple(stale),
            track_seq=track.seq,
            state_seq=follower.seq,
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
            c.v_xy_max_mps, float(np.linalg.norm(v_t)) + c.a_target_max_mps2 * ages["track"] + 0.5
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
            )
        )
        self.last_result = result
        return NodeOutput(
            velocity_ned_mps=_t3(result.u_safe_ned_mps),
            desired_velocity_ned_mps=_t3(u_retreat),
            status=FilterStatus.BRAKE_STALE_INPUT,
            h_m=result.h_m if math.isfinite(result.h_m) else -c.d_min_m,
            active_constraints=result.active_constraints,
            solver_status=f"stale_track_retreat:{result.status.value}"[:64],
            solve_time_us=result.solve_time_us,
            input_ages_s=ages,
            input_stamp=now_unix_s,  # a fresh decision, made because the track is old
            stale_inputs=stale,
            track_seq=track.seq,
            state_seq=follower.seq,
        )

    def brake_output(self, now_unix_s: float, reason: str) -> NodeOutput:
        """Zero velocity when the node itself failed (the shell's last line of defence)."""
        return NodeOutput(
            velocity_ned_mps=ZERO,
            desired_velocity_ned_mps=ZERO,
            status=FilterStatus.RETREAT_SOLVER_ERROR,
            h_m=0.0,
            active_constraints=(),
            solver_status=reason[:64],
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
                velocity = _t3(v)
        return NodeOutput(
            velocity_ned_mps=velocity,
            desired_velocity_ned_mps=u_des,
            status=FilterStatus.BRAKE_STALE_INPUT,
            h_m=h_m if math.isfinite(h_m) else 0.0,
            active_constraints=(),
            solver_status="not_run:stale_" + "+".join(stale),
            solve_time_us=0.0,
            input_ages_s=ages,
            # A brake is a fresh decision made because inputs are missing: stamped now, so the
            # bridge's stale-input gate lets it through (it would brake anyway).
            input_stamp=input_stamp,
            stale_inputs=stale,
        )
