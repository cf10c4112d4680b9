"""The tracker's node in the dataflow (schemas/dataflow.py)."""

from schemas.dataflow import Port, ServiceDataflow
from schemas.topics import DESIRED_COMMAND, POSE, SOURCE_SELECTION, TELEMETRY, TRACK

DATAFLOW = ServiceDataflow(
    service="tracker",
    summary="Kalman track of the target (late samples replayed), source switch, nominal law",
    inputs=(
        Port(POSE, "every sample (bounded inbox, drained each tick)", "target, any source"),
        Port(TELEMETRY, "newest kept", "follower state for the nominal law"),
        Port(SOURCE_SELECTION, "put or query", "switches the active source"),
    ),
    outputs=(
        Port(TRACK, "50 Hz tick (rate_hz), once a track exists", "predicted to now"),
        Port(DESIRED_COMMAND, "50 Hz tick, with a fresh follower state", "u_des"),
    ),
)
