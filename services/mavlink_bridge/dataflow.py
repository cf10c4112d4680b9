"""The MAVLink bridge's node in the dataflow (schemas/dataflow.py)."""

from schemas.dataflow import Port, ServiceDataflow
from schemas.topics import (
    AUTOPILOT_PARAMS,
    OPERATOR,
    ORIGIN,
    SAFE_COMMAND,
    TAKEOFF_REQUEST,
    TELEMETRY,
)

DATAFLOW = ServiceDataflow(
    service="mavlink-bridge",
    summary="the only link to the autopilot: offboard state machine, command gate, telemetry",
    inputs=(
        Port(SAFE_COMMAND, "newest kept; each new one forwarded at once", "authenticated"),
        Port(OPERATOR, "on request", "authenticated; land / follow / hold"),
    ),
    outputs=(
        Port(
            TAKEOFF_REQUEST,
            "setpoint rate (20 Hz) while taking off",
            "signed; the climb the filter must clear before it flies",
        ),
        Port(TELEMETRY, "each LOCAL_POSITION_NED the autopilot streams", "boot clock mapped"),
        Port(ORIGIN, "on change and 1 Hz", "from GPS_GLOBAL_ORIGIN or HOME_POSITION"),
        Port(
            AUTOPILOT_PARAMS,
            "once the parameter check ends, then 1 Hz",
            "PX4's safety parameters as read back (and set, by policy)",
        ),
    ),
    links=("MAVLink 2 (UDP or serial): a setpoint per cmd/safe, 20 Hz keep-alive, HEARTBEAT 1 Hz",),
)
