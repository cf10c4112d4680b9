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
from pydantic import BaseModel, ConfigDict, Field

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

    def filter_config(self) -> FilterConfig:
        mode = "aware" if self.mode == "robust" else self.mode  # robust: see issue 6
        return FilterConfig(
            mode=mode,  # type: ignore[arg-type]
            alpha_per_s=self.alpha_per_s,
            d_min_m=self.d_min_m,
            v_xy_max_mps=self.v_xy_max_mps,
            v_z_up_max_mps=self.v_z_up_max_mps,
            v_z_dn_max_mps=self.v_z_dn_max_mps,
            limit_shape=self.limit_shape,  # type: ignore[arg-type]
            retreat_speed_mps=self.retreat_speed_mps,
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
        if track is None or ages["track"] > c.track_deadline_s:
            stale.append("track")
        if follower is None or ages["state"] > c.state_deadline_s:
            stale.append("state")
        u_des = ZERO
        if desired is None or ages["desired"] > c.desired_deadline_s:
            stale.append("desired")
        else:
            u_des = desired.velocity_ned_mps

        stamps = [m.stamp for m in (follower,) if m is not None]
        if track is not None:
            stamps.append(track.oldest_input_stamp)
        input_stamp = min(stamps) if stamps else now_unix_s

        if "track" in stale or "state" in stale:
            return self._brake(track, follower, u_des, ages, input_stamp, tuple(stale))

        assert track is not None and follower is not None
        result = self.filter.filter(
            FilterInputs(
                follower_position_ned_m=np.asarray(follower.position_ned_m),
                target_position_ned_m=np.asarray(track.position_ned_m),
                target_velocity_ned_mps=np.asarray(track.velocity_ned_mps),
                u_des_ned_mps=np.asarray(u_des),
            )
        )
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
            input_stamp=input_stamp,
            stale_inputs=stale,
        )
