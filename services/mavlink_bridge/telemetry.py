"""The follower's ``telemetry``: a VehicleState per LOCAL_POSITION_NED the autopilot streams,
with the latest ATTITUDE and the HEARTBEAT/EXTENDED_SYS_STATE the reader saw, stamped by the
autopilot's boot clock mapped to Unix time (:class:`BootClock`)."""

from __future__ import annotations

import math
import threading
import time
from typing import Any

from schemas import StateSource, VehicleState
from services.mavlink_bridge.clock import BootClock
from services.mavlink_bridge.core import (
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    AutopilotView,
)
from services.runtime import ServiceRuntime

_LANDED_NAMES = {
    LANDED_ON_GROUND: "on_ground",
    LANDED_IN_AIR: "in_air",
    LANDED_TAKEOFF: "takeoff",
    LANDED_LANDING: "landing",
}


class Telemetry:
    """Turns the reader thread's MAVLink into ``telemetry`` (its publisher, its seq)."""

    def __init__(
        self,
        rt: ServiceRuntime,
        follower: str,
        boot_clock: BootClock,
        view: AutopilotView,
        view_lock: threading.Lock,
    ) -> None:
        self.rt = rt
        self.follower = follower
        self._boot_clock = boot_clock
        self.view = view
        self._view_lock = view_lock
        self._attitude = (0.0, 0.0, 0.0)
        self._telemetry_seq = 0
        self._telemetry = rt.publisher(rt.topics.telemetry(follower))

    def on_attitude(self, msg: Any) -> None:
        values = (msg.roll, msg.pitch, msg.yaw)
        if all(math.isfinite(v) for v in values):
            self._attitude = values

    def on_local_position(self, msg: Any) -> None:
        position = (msg.x, msg.y, msg.z)
        velocity = (msg.vx, msg.vy, msg.vz)
        if not all(math.isfinite(v) for v in (*position, *velocity)):
            self.rt.count("mavlink.nonfinite_position")
            return
        with self._view_lock:
            self.view.altitude_m = -float(msg.z)
            armed, mode = self.view.armed, self.view.mode_name
            landed = _LANDED_NAMES.get(self.view.landed_state, "unknown")
        self._telemetry_seq += 1
        stamp = self._boot_clock.to_unix(int(msg.time_boot_ms), time.time())
        self._telemetry.put(
            VehicleState(
                stamp=stamp,
                seq=self._telemetry_seq,
                vehicle=self.follower,
                source=StateSource.AUTOPILOT,
                position_ned_m=position,
                velocity_ned_mps=velocity,
                attitude_rpy_rad=self._attitude,
                armed=armed,
                mode=mode,
                landed_state=landed,
            )
        )


def snapshot_view(view: AutopilotView, view_lock: threading.Lock) -> AutopilotView:
    """A copy of what the autopilot last said, for the loop (the reader keeps writing)."""
    with view_lock:
        v = view
        return AutopilotView(
            v.heartbeat_mono_s,
            v.armed,
            v.main_mode,
            v.sub_mode,
            v.landed_state,
            v.altitude_m,
            list(v.statustexts),
        )
