"""The safety filter's node in the dataflow (schemas/dataflow.py)."""

from schemas.dataflow import Port, ServiceDataflow
from schemas.topics import (
    AUTOPILOT_PARAMS,
    DESIRED_COMMAND,
    SAFE_COMMAND,
    TAKEOFF_REQUEST,
    TELEMETRY,
    TRACK,
)

DATAFLOW = ServiceDataflow(
    service="safety-filter",
    summary="CBF-QP (piqp) on every new track; the only producer of cmd/safe",
    inputs=(
        Port(TRACK, "newest kept; each new one runs the filter at once"),
        Port(TELEMETRY, "newest kept", "follower state"),
        Port(DESIRED_COMMAND, "newest kept"),
        Port(
            TAKEOFF_REQUEST,
            "newest kept",
            "authenticated; the nominal instead of cmd/desired while fresh",
        ),
        Port(AUTOPILOT_PARAMS, "newest kept", "PX4's velocity limits: the filter plans with them"),
    ),
    outputs=(
        Port(
            SAFE_COMMAND,
            "each new track at once, with its nominal (waits <= 2 ms for it); 50 Hz deadline "
            "(rate_hz) without one (trigger = clock: a fixed loop); brake when an input is stale",
            "signed when a command key is configured",
        ),
    ),
)
