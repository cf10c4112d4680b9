"""The simulator's node in the dataflow (schemas/dataflow.py)."""

from schemas.dataflow import Port, ServiceDataflow
from schemas.topics import ORIGIN, TELEMETRY, TRUTH

DATAFLOW = ServiceDataflow(
    service="sim",
    summary="world clock, target trajectory, follower vehicle model behind a PX4-like "
    "MAVLink endpoint",
    inputs=(
        Port(TELEMETRY, "newest kept", "the autopilot's altitude estimate starts the target"),
        Port(ORIGIN, "newest kept", "external autopilot only: converts its true state to NED"),
    ),
    outputs=(Port(TRUTH, "100 Hz tick (truth_rate_hz)", "both vehicles of every pair"),),
    links=("MAVLink 2 / UDP: emulates the autopilot (internal mode)",),
)
