"""The tracker's node in the dataflow (schemas/dataflow.py)."""

from schemas.dataflow import Port, ServiceDataflow
from schemas.topics import DESIRED_COMMAND, POSE, SOURCE_SELECTION, TELEMETRY, TRACK

DATAFLOW = ServiceDataflow(
    service="tracker",
    summary="Kalman track of the target (late samples replayed), source switch, nominal law",
    inputs=(
        Port(POSE, "every sample (bounded inbox), handled on arrival", "target, any source"),
        Port(TELEMETRY, "newest kept", "follower state for the nominal law"),
        Port(SOURCE_SELECTION, "put or query", "switches the active source"),
    ),
    outputs=(
        Port(
            TRACK,
            "each fused sample at once; 50 Hz deadline (rate_hz) without one",
            "predicted to now",
        ),
        Port(DESIRED_COMMAND, "with each track, given a fresh follower state", "u_des"),
    ),
)
