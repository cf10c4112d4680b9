"""The one way a filter output becomes a ``cmd/safe`` message (the zenoh shell and the
lock-step evaluator both build it here, so what they publish cannot drift apart)."""

from __future__ import annotations

from schemas import FilterMode, SafeCommand
from services.safety_filter.node import NodeOutput


def safe_command(
    result: NodeOutput,
    *,
    stamp: float,
    seq: int,
    follower: str,
    mode: FilterMode,
    valid_for_s: float,
) -> SafeCommand:
    """``result`` as the message; text fields cut to the schema's lengths."""
    return SafeCommand(
        stamp=stamp,
        seq=seq,
        follower=follower,
        velocity_ned_mps=result.velocity_ned_mps,
        desired_velocity_ned_mps=result.desired_velocity_ned_mps,
        nominal_law=result.nominal_law,
        filter_mode=mode,
        status=result.status,
        h_m=result.h_m,
        active_constraints=result.active_constraints[:256],
        solver_status=result.solver_status,
        stale_inputs=result.stale_inputs[:8],
        solve_time_us=result.solve_time_us,
        input_ages_s=result.input_ages_s,
        input_stamp=result.input_stamp,
        valid_for_s=valid_for_s,
        track_seq=result.track_seq,
        state_seq=result.state_seq,
        target_out_of_bounds=result.target_out_of_bounds,
        a_target_used_mps2=result.a_target_used_mps2,
        certificate_m=result.certificate_m,
        backup_escape_ned=result.escape_ned,
    )
