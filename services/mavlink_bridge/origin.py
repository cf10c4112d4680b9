"""The autopilot's local origin: asked for (PX4 sends GPS_GLOBAL_ORIGIN only on request),
taken from GPS_GLOBAL_ORIGIN or HOME_POSITION, and published on ``origin`` on change and
at 1 Hz."""

from __future__ import annotations

import math
import time
from typing import Any

from schemas.models import GeoOrigin
from services.mavlink_bridge.frame import (
    Origin,
    origin_from_gps_global_origin,
    origin_from_home_position,
)
from services.mavlink_bridge.link import AutopilotLink
from services.runtime import ServiceRuntime

MAV_CMD_REQUEST_MESSAGE = 512
MSG_ID_GPS_GLOBAL_ORIGIN = 49
MSG_ID_HOME_POSITION = 242
# PX4 sends GPS_GLOBAL_ORIGIN only on request; ask again this often (it moves on an EKF reset).
ORIGIN_REQUEST_EVERY_S = 5.0


class OriginIO:
    """The origin the autopilot last gave, its publisher and when it was last asked for."""

    def __init__(self, rt: ServiceRuntime, follower: str, link: AutopilotLink) -> None:
        self.rt = rt
        self.follower = follower
        self.link = link
        self._origin_pub = rt.publisher(rt.topics.origin(follower))
        self._origin: Origin | None = None
        self._origin_seq = 0
        self._origin_requested_mono = -math.inf

    def on_gps_global_origin(self, msg: Any) -> None:
        origin = origin_from_gps_global_origin(msg.latitude, msg.longitude, msg.altitude)
        if origin is not None:
            self._set_origin(origin)

    def on_home_position(self, msg: Any) -> None:
        home = self._origin.home_ned_m if self._origin is not None else None
        origin = origin_from_home_position(
            msg.latitude, msg.longitude, msg.altitude, msg.x, msg.y, msg.z
        )
        if origin is not None and (
            self._origin is None or self._origin.source is origin.source
        ):
            self._set_origin(origin)
        elif origin is not None and home != origin.home_ned_m:
            self._set_origin(
                Origin(
                    self._origin.latitude_deg,
                    self._origin.longitude_deg,
                    self._origin.altitude_amsl_m,
                    self._origin.source,
                    origin.home_ned_m,
                )
            )

    def _set_origin(self, origin: Origin) -> None:
        old = self._origin
        if old is None or (old.latitude_deg, old.longitude_deg, old.altitude_amsl_m) != (
            origin.latitude_deg,
            origin.longitude_deg,
            origin.altitude_amsl_m,
        ):
            self.rt.log.info(
                "autopilot's local origin %.7f %.7f %.2f m AMSL (%s)",
                origin.latitude_deg,
                origin.longitude_deg,
                origin.altitude_amsl_m,
                origin.source.value,
            )
            self.rt.count("origin.changes")
        self._origin = origin
        self.publish_origin()

    def publish_origin(self) -> None:
        o = self._origin
        if o is None:
            return
        self._origin_seq += 1
        self._origin_pub.put(
            GeoOrigin(
                stamp=time.time(),
                seq=self._origin_seq,
                vehicle=self.follower,
                latitude_deg=o.latitude_deg,
                longitude_deg=o.longitude_deg,
                altitude_amsl_m=o.altitude_amsl_m,
                source=o.source,
                home_ned_m=o.home_ned_m,
            )
        )

    def request_origin(self, now_mono: float) -> None:
        """Ask for GPS_GLOBAL_ORIGIN (and HOME_POSITION until either came)."""
        if now_mono - self._origin_requested_mono < ORIGIN_REQUEST_EVERY_S:
            return
        self._origin_requested_mono = now_mono
        self.link.send_command(
            MAV_CMD_REQUEST_MESSAGE, (MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0)
        )
        if self._origin is None:
            self.link.send_command(
                MAV_CMD_REQUEST_MESSAGE, (MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
            )
