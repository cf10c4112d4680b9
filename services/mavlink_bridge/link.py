"""The bridge's MAVLink output: the connection and every message it sends the autopilot
(our HEARTBEAT as an onboard computer, the velocity setpoint, COMMAND_LONG). One lock: the
loop, the reader thread's parameter requests and the shutdown all send on one connection."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import Any

from services.mavlink_common import mavutil

mavlink = mavutil.mavlink

# Velocity-only setpoint: ignore position (bits 0-2), acceleration (6-8), yaw (10), yaw rate (11).
TYPE_MASK_VELOCITY_ONLY = 0x0DC7


def open_connection(autopilot: str, system_id: int, component_id: int) -> Any:
    """``autopilot``: a pymavlink URL (udpin:, udpout:, tcp:) or a serial device, ",BAUD"."""
    device, baud = autopilot, 57600
    if not device.startswith(("udp", "tcp")) and "," in device:
        device, _, baud_text = device.partition(",")
        baud = int(baud_text)
    return mavutil.mavlink_connection(
        device,
        baud=baud,
        source_system=system_id,
        source_component=component_id,
        dialect="common",
        robust_parsing=True,
        # udpin sends to every address that ever sent to it; forget silent ones after 2 s so
        # one stray datagram does not buy a copy of the setpoint stream for ever.
        udp_timeout=2,
    )


class AutopilotLink:
    """The connection, the autopilot's system id (0 until heard, then the first PX4) and the
    send lock."""

    def __init__(self, conn: Any, target_sysid: int) -> None:
        self.conn = conn
        self.send_lock = threading.Lock()
        self.target_sysid = target_sysid
        self._t0_mono = time.monotonic()

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._t0_mono) * 1000) & 0xFFFFFFFF

    def send_heartbeat(self) -> None:
        with self.send_lock:
            self.conn.mav.heartbeat_send(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink.MAV_STATE_ACTIVE,
            )

    def send_setpoint(self, velocity_ned_mps: tuple[float, float, float]) -> None:
        vx, vy, vz = (float(v) for v in velocity_ned_mps)
        with self.send_lock:
            self.conn.mav.set_position_target_local_ned_send(
                self._boot_ms(),
                self.target_sysid or 1,
                1,
                mavlink.MAV_FRAME_LOCAL_NED,
                TYPE_MASK_VELOCITY_ONLY,
                0,
                0,
                0,
                vx,
                vy,
                vz,
                0,
                0,
                0,
                0,
                0,
            )

    def send_command(self, command: int, params: Sequence[float]) -> None:
        with self.send_lock:
            self.conn.mav.command_long_send(self.target_sysid or 1, 1, command, 0, *params)
