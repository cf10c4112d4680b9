"""Incoming MAVLink: setpoints (SET_POSITION_TARGET_LOCAL_NED as mavlink_receiver.cpp
decodes it), COMMAND_LONG/INT and SET_MODE to the commander, HEARTBEAT, TIMESYNC."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.mavlink_common import mavlink2
from services.px4_modes import (
    decode_px4_custom_mode,
)
from services.sim.autopilot.config import OffboardSetpoint

# POSITION_TARGET_TYPEMASK bits (MAVLink common.xml)
_TM_X, _TM_Y, _TM_Z = 1, 2, 4
_TM_VX, _TM_VY, _TM_VZ = 8, 16, 32
_TM_AX, _TM_AY, _TM_AZ = 64, 128, 256
_TM_FORCE = 512
_TM_YAW = 1024
_TM_YAW_RATE = 2048

MAV_COMP_ID_ALL = 0


def _finite_or_nan(v: float) -> float:
    return float(v) if math.isfinite(v) else math.nan


class MavlinkRxMixin:
    """Handlers of incoming MAVLink messages (parameters: :mod:`.params`).

    Part of :class:`~services.sim.autopilot.core.Px4AutopilotCore`: the methods use its
    state (config, vehicle, counters, outbox, mode and failsafe fields).
    """

    # ------------------------------------------------------------------ rx handlers
    def _for_us(self, target_system: int, target_component: int) -> bool:
        cfg = self.config
        return target_system in (0, cfg.system_id) and target_component in (
            MAV_COMP_ID_ALL,
            cfg.component_id,
        )

    def _rx_set_position_target_local_ned(self, msg: Any) -> None:
        now_s = self._t_s
        if not self._for_us(msg.target_system, msg.target_component):
            self.counters["rx_setpoint_other_target"] += 1
            return
        tm = int(msg.type_mask)
        frame = int(msg.coordinate_frame)

        def pick(bit: int, value: float) -> float:
            return math.nan if tm & bit else _finite_or_nan(value)

        nan3 = np.full(3, math.nan)
        if frame == mavlink2.MAV_FRAME_LOCAL_NED:
            pos = np.array([pick(_TM_X, msg.x), pick(_TM_Y, msg.y), pick(_TM_Z, msg.z)])
            vel = np.array([pick(_TM_VX, msg.vx), pick(_TM_VY, msg.vy), pick(_TM_VZ, msg.vz)])
            acc = np.array([pick(_TM_AX, msg.afx), pick(_TM_AY, msg.afy), pick(_TM_AZ, msg.afz)])
        elif frame == mavlink2.MAV_FRAME_BODY_NED:
            yaw = self._truth_yaw()
            c, s = math.cos(yaw), math.sin(yaw)
            if tm & (_TM_VX | _TM_VY | _TM_VZ):
                vel = nan3.copy()
            else:
                bx, by, bz = (_finite_or_nan(v) for v in (msg.vx, msg.vy, msg.vz))
                # mavlink_receiver.cpp: rotate by yaw only (not roll/pitch)
                vel = np.array([c * bx - s * by, s * bx + c * by, bz])
            if tm & (_TM_AX | _TM_AY | _TM_AZ):
                acc = nan3.copy()
            else:
                ax, ay, az = (_finite_or_nan(v) for v in (msg.afx, msg.afy, msg.afz))
                acc = np.array([c * ax - s * ay, s * ax + c * ay, az])
            pos = nan3.copy()
        else:
            self.counters["rx_setpoint_bad_frame"] += 1
            self._statustext(
                mavlink2.MAV_SEVERITY_CRITICAL,
                f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {frame} unsupported",
            )
            return
        has_p = not bool(np.all(np.isnan(pos)))
        has_v = not bool(np.all(np.isnan(vel)))
        has_a = not bool(np.all(np.isnan(acc)))
        if has_a and tm & _TM_FORCE:
            self.counters["rx_setpoint_invalid"] += 1
            self._statustext(
                mavlink2.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED force not supported"
            )
            return
        if not (has_p or has_v or has_a):
            self.counters["rx_setpoint_invalid"] += 1
            self._statustext(
                mavlink2.MAV_SEVERITY_CRITICAL, "SET_POSITION_TARGET_LOCAL_NED invalid"
            )
            return
        sp = OffboardSetpoint(
            t_s=now_s,
            position_ned_m=pos,
            velocity_ned_mps=vel,
            acceleration_ned_mps2=acc,
            yaw_rad=pick(_TM_YAW, msg.yaw),
            yaw_rate_radps=pick(_TM_YAW_RATE, msg.yaw_rate),
        )
        self.counters["rx_setpoints"] += 1
        self._sp_times.append(now_s)  # offboard_control_mode heartbeat, in any mode
        self._last_sp = sp
        # A fresh signal can make a latched OFFBOARD intention effective right away.
        self._update_state_machine(now_s)

    def _rx_command_long(self, msg: Any) -> None:
        self._handle_command(
            msg,
            int(msg.command),
            [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7],
        )

    def _rx_command_int(self, msg: Any) -> None:
        self._handle_command(
            msg,
            int(msg.command),
            [msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7, msg.z],
        )

    def _rx_set_mode(self, msg: Any) -> None:
        if msg.target_system not in (0, self.config.system_id):
            self.counters["rx_cmd_other_target"] += 1
            return
        main, sub = decode_px4_custom_mode(int(msg.custom_mode))
        result = self._cmd_set_mode(float(msg.base_mode), float(main), float(sub))
        self._ack(msg, mavlink2.MAV_CMD_DO_SET_MODE, result)

    def _rx_heartbeat(self, msg: Any) -> None:
        self.counters["rx_heartbeat"] += 1

    def _rx_timesync(self, msg: Any) -> None:
        """PX4's mavlink_timesync: a request (tc1 == 0) is answered with tc1 = its boot clock
        in ns and ts1 echoed; replies to requests of others are not ours."""
        self.counters["rx_timesync"] += 1
        if int(msg.tc1) != 0 or not self.config.answer_timesync:
            return
        now_ns = int(self.boot_clock_s() * 1e9)
        self._outbox.append(mavlink2.MAVLink_timesync_message(now_ns, int(msg.ts1)))
        self.counters["tx_timesync"] += 1
