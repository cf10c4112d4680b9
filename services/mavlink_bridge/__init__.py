"""MAVLink bridge: the only link to the autopilot (offboard state machine, setpoints, telemetry)."""
