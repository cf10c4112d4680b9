"""Outgoing MAVLink: periodic streams and their rates (SET_MESSAGE_INTERVAL,
REQUEST_MESSAGE), STATUSTEXT, PX4's boot clock and the message builders."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from services.mavlink_common import mavlink2
from services.px4_modes import (
    PX4_MAIN_ACRO,
    PX4_MAIN_ALTCTL,
    PX4_MAIN_AUTO,
    PX4_MAIN_MANUAL,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_MAIN_STABILIZED,
)
from services.sim.autopilot.config import _STREAM_MSG_IDS
from services.sim.autopilot.geodesy import _wrap_pi, ned_to_geodetic

# One logger for the whole emulation, named as before the split into modules.
log = logging.getLogger("services.sim.autopilot")

# PX4 release 1.15.4 encoded as in AUTOPILOT_VERSION: major<<24 | minor<<16 | patch<<8 | type
_PX4_SW_VERSION = (1 << 24) | (15 << 16) | (4 << 8) | 0xFF


class _Stream:
    __slots__ = ("builder", "msg_id", "name", "next_due_s", "period_s")

    def __init__(
        self, name: str, msg_id: int, rate_hz: float, builder: Callable[[float], Any]
    ) -> None:
        self.name = name
        self.msg_id = msg_id
        self.period_s = 1.0 / rate_hz if rate_hz > 0 else math.inf
        self.next_due_s = -math.inf
        self.builder = builder


class MavlinkTxMixin:
    """What the emulated PX4 sends.

    Part of :class:`~services.sim.autopilot.core.Px4AutopilotCore`: the methods use its
    state (config, vehicle, counters, outbox, mode and failsafe fields).
    """

    def _cmd_request_message(self, msg_id: int) -> int:
        builder = self._builders_by_id.get(msg_id)
        if builder is None:
            return mavlink2.MAV_RESULT_DENIED
        self._outbox.append(builder(self._t_s))
        return mavlink2.MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, msg_id: int, interval_us: float) -> int:
        stream = self._streams.get(msg_id)
        if stream is None:
            builder = {
                i: b for i, b in self._builders_by_id.items() if i in _STREAM_MSG_IDS.values()
            }.get(msg_id)
            if builder is None:
                return mavlink2.MAV_RESULT_FAILED
            name = next(n for n, i in _STREAM_MSG_IDS.items() if i == msg_id)
            stream = _Stream(name, msg_id, 0.0, builder)
            self._streams[msg_id] = stream
            self._default_periods[msg_id] = math.inf
        if interval_us < 0:
            stream.period_s = math.inf
        elif interval_us == 0:
            stream.period_s = self._default_periods[msg_id]
        else:
            stream.period_s = max(interval_us * 1e-6, 0.002)
        stream.next_due_s = self._t_s
        return mavlink2.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ tx
    def _statustext(self, severity: int, text: str) -> None:
        self.counters["tx_statustext"] += 1
        log.info("STATUSTEXT[%d] %s", severity, text)
        data = text.encode("utf-8", "replace")
        if len(data) <= 50:
            self._outbox.append(mavlink2.MAVLink_statustext_message(severity, data, 0, 0))
            return
        # MAVLink 2 STATUSTEXT chunking: same id, increasing chunk_seq (max 50 bytes each)
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        for seq, i in enumerate(range(0, len(data), 50)):
            self._outbox.append(
                mavlink2.MAVLink_statustext_message(
                    severity, data[i : i + 50], self._statustext_id, seq
                )
            )

    def _emit_streams(self, now_s: float) -> None:
        for s in self._streams.values():
            if not math.isfinite(s.period_s) or now_s < s.next_due_s:
                continue
            self._outbox.append(s.builder(now_s))
            self.counters[f"tx_{s.name}"] += 1
            nxt = s.next_due_s + s.period_s
            s.next_due_s = nxt if nxt > now_s - s.period_s else now_s + s.period_s
            if s.next_due_s <= now_s:
                s.next_due_s = now_s + s.period_s

    def boot_clock_s(self, now_s: float | None = None) -> float:
        """PX4's own clock (time since boot, s) at host time ``now_s``: runs at clock_rate."""
        t = self._t_s if now_s is None else now_s
        return max(0.0, t - self._boot_s) * self.config.clock_rate

    def _boot_ms(self, now_s: float) -> int:
        return int(self.boot_clock_s(now_s) * 1000.0) & 0xFFFFFFFF

    def _msg_heartbeat(self, now_s: float) -> Any:
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        mode = self._nav_mode
        if self._armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        if mode.main_mode in (PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD):
            base |= mavlink2.MAV_MODE_FLAG_AUTO_ENABLED | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        if mode.main_mode in (
            PX4_MAIN_POSCTL,
            PX4_MAIN_ALTCTL,
            PX4_MAIN_MANUAL,
            PX4_MAIN_STABILIZED,
            PX4_MAIN_ACRO,
        ):
            base |= mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if mode.main_mode not in (PX4_MAIN_MANUAL, PX4_MAIN_ACRO):
            base |= mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self._failsafe_active and self._failsafe_action_done:
            status = mavlink2.MAV_STATE_CRITICAL
        elif self._armed:
            status = mavlink2.MAV_STATE_ACTIVE
        else:
            status = mavlink2.MAV_STATE_STANDBY
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_QUADROTOR,
            mavlink2.MAV_AUTOPILOT_PX4,
            base,
            mode.custom_mode,
            status,
            3,
        )

    def _msg_sys_status(self, now_s: float) -> Any:
        sensors = (
            mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
            | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink2.MAV_SYS_STATUS_SENSOR_GPS
            | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | mavlink2.MAV_SYS_STATUS_AHRS
            | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
            | mavlink2.MAV_SYS_STATUS_PREARM_CHECK
        )
        health = sensors
        if not self.estimator_ready(now_s):
            health &= ~(mavlink2.MAV_SYS_STATUS_AHRS | mavlink2.MAV_SYS_STATUS_PREARM_CHECK)
        return mavlink2.MAVLink_sys_status_message(
            sensors, sensors, health, 200, 16200, 500, 95, 0, 0, 0, 0, 0, 0, 0, 0, 0
        )

    def _msg_extended_sys_state(self, now_s: float) -> Any:
        return mavlink2.MAVLink_extended_sys_state_message(
            mavlink2.MAV_VTOL_STATE_MC, int(self._landed_state())
        )

    def _msg_local_position_ned(self, now_s: float) -> Any:
        p, v = self._estimate()
        return mavlink2.MAVLink_local_position_ned_message(
            self._boot_ms(now_s), p[0], p[1], p[2], v[0], v[1], v[2]
        )

    def _msg_attitude(self, now_s: float) -> Any:
        s = self.vehicle.state
        return mavlink2.MAVLink_attitude_message(
            self._boot_ms(now_s),
            float(s.roll_rad),
            float(s.pitch_rad),
            _wrap_pi(float(s.yaw_rad)),
            float(s.rollspeed_radps),
            float(s.pitchspeed_radps),
            float(s.yawspeed_radps),
        )

    def _msg_global_position_int(self, now_s: float) -> Any:
        cfg = self.config
        p, v = self._estimate()
        lat, lon, alt = ned_to_geodetic(cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_amsl_m, p)
        hdg = math.degrees(self._truth_yaw()) % 360.0
        return mavlink2.MAVLink_global_position_int_message(
            self._boot_ms(now_s),
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            round(-p[2] * 1000.0),
            int(np.clip(round(v[0] * 100.0), -32768, 32767)),
            int(np.clip(round(v[1] * 100.0), -32768, 32767)),
            int(np.clip(round(v[2] * 100.0), -32768, 32767)),
            round(hdg * 100.0) % 36000,
        )

    def _home_local_ned_m(self) -> np.ndarray:
        """PX4 keeps setting home to where the estimate is while disarmed on the ground
        (measured: HOME_POSITION moved by decimetres every 2 s before arming) and freezes it
        at arming: home is a local position, not the origin."""
        if self._home_ned_m is None or (not self._armed and self._landed()):
            self._home_ned_m = self._est_position().copy()
        return self._home_ned_m

    def _msg_home_position(self, now_s: float) -> Any:
        cfg = self.config
        x, y, z = (float(v) for v in self._home_local_ned_m())
        lat, lon, alt = ned_to_geodetic(
            cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_amsl_m, np.array([x, y, z])
        )
        return mavlink2.MAVLink_home_position_message(
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            x,
            y,
            z,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            int(self.boot_clock_s(now_s) * 1e6),
        )

    def _msg_gps_global_origin(self, now_s: float) -> Any:
        """The estimator's local-frame origin (sent on request): SIH's home here."""
        cfg = self.config
        return mavlink2.MAVLink_gps_global_origin_message(
            round(cfg.home_lat_deg * 1e7),
            round(cfg.home_lon_deg * 1e7),
            round(cfg.home_alt_amsl_m * 1000.0),
            int(self.boot_clock_s(now_s) * 1e6),
        )

    def _msg_autopilot_version(self, now_s: float) -> Any:
        caps = (
            mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        )
        uid = 0x5AFE_F011_0000_0000 | self.config.system_id
        return mavlink2.MAVLink_autopilot_version_message(
            caps,
            _PX4_SW_VERSION,
            _PX4_SW_VERSION,
            0,
            0,
            list(b"safefoll"),
            [0] * 8,
            [0] * 8,
            0,
            0,
            uid,
            [0] * 18,
        )
