"""Commander: the mode state machine, offboard-loss failsafe, arming, land detector and
auto-disarm, and the COMMAND_LONG/INT handlers (Commander.cpp, UserModeIntention.cpp)."""

from __future__ import annotations

import logging
import math
from typing import Any

from services.mavlink_common import mavlink2
from services.sim.autopilot.modes import (
    _LOSS_ACTION_MODE,
    FlightMode,
    OffboardLossAction,
    _mode_label,
)

# One logger for the whole emulation, named as before the split into modules.
log = logging.getLogger("services.sim.autopilot")

FORCE_DISARM_MAGIC = 21196


class CommanderMixin:
    """PX4 commander: modes, failsafe, arming and commands.

    Part of :class:`~services.sim.autopilot.core.Px4AutopilotCore`: the methods use its
    state (config, vehicle, counters, outbox, mode and failsafe fields).
    """

    # ------------------------------------------------------------------ state machine
    def _set_mode(self, mode: FlightMode, now_s: float, *, intended: bool = True) -> None:
        if intended:
            self._intended_mode = mode
        if mode is self._nav_mode:
            return
        prev = self._nav_mode
        self._nav_mode = mode
        log.info("mode %s -> %s", prev.name, mode.name)
        self.counters["mode_changes"] += 1
        pos = self._est_position()
        if mode in (
            FlightMode.POSCTL,
            FlightMode.ALTCTL,
            FlightMode.AUTO_LOITER,
            FlightMode.AUTO_READY,
            FlightMode.AUTO_LAND,
            FlightMode.AUTO_MISSION,
        ):
            self._hold_target_ned_m = pos.copy()
            self._hold_yaw_rad = self._truth_yaw()
        if mode is FlightMode.AUTO_RTL:
            self._rtl_phase = 0
            self._hold_yaw_rad = self._truth_yaw()
        if mode is FlightMode.OFFBOARD:
            self._offboard_entered_s = now_s
            self._hold_target_ned_m = pos.copy()
            self._hold_yaw_rad = self._truth_yaw()
        if mode is not FlightMode.OFFBOARD:
            self._clear_failsafe()

    def _clear_failsafe(self) -> None:
        self._failsafe_active = False
        self._failsafe_reason = None
        self._failsafe_action_done = False

    def _mode_can_run(self, mode: FlightMode, now_s: float) -> bool:
        if mode is FlightMode.OFFBOARD:
            return self.offboard_stream_ready(now_s)
        return mode not in (
            FlightMode.MANUAL,
            FlightMode.ACRO,
            FlightMode.STABILIZED,
            FlightMode.AUTO_MISSION,
        )

    def _update_state_machine(self, now_s: float) -> None:
        cfg = self.config
        if not self._estimator_ready_announced and self.estimator_ready(now_s):
            self._estimator_ready_announced = True
            self._statustext(mavlink2.MAV_SEVERITY_INFO, "Ready for takeoff!")

        # Latched intention (disarmed, or after the signal came back) becomes effective.
        if (
            self._intended_mode is not self._nav_mode
            and not self._failsafe_active
            and self._mode_can_run(self._intended_mode, now_s)
        ):
            self._set_mode(self._intended_mode, now_s)

        # Offboard loss detection and failsafe (COM_OF_LOSS_T, COM_OBL_RC_ACT).
        in_offboard = self._nav_mode is FlightMode.OFFBOARD or (
            self._failsafe_active and not self._failsafe_action_done
        )
        if in_offboard and not self.offboard_signal_ok(now_s):
            if not self._armed:
                if self._nav_mode is FlightMode.OFFBOARD:
                    # disarmed: no failsafe, the effective mode just falls back to Hold
                    self._set_mode(FlightMode.AUTO_LOITER, now_s, intended=False)
            elif not self._failsafe_active:
                self._failsafe_active = True
                self._failsafe_reason = "offboard control signal lost"
                self._failsafe_started_s = now_s
                self._failsafe_action_done = False
                self.counters["offboard_loss"] += 1
                self._hold_target_ned_m = self._est_position()
                self._hold_yaw_rad = self._truth_yaw()
                action = _LOSS_ACTION_MODE[OffboardLossAction(cfg.offboard_loss_action)]
                self._statustext(
                    mavlink2.MAV_SEVERITY_CRITICAL,
                    f"Failsafe activated: No offboard signal, {_mode_label(action)} "
                    f"in {cfg.failsafe_action_delay_s:g} s",
                )
                log.warning("offboard signal lost at t=%.3f", now_s)
                if cfg.failsafe_hold_mode_during_delay:
                    self._nav_mode_hold_during_failsafe(now_s)
        if self._failsafe_active and not self._failsafe_action_done:
            if self.offboard_signal_ok(now_s) and self._intended_mode is FlightMode.OFFBOARD:
                # signal back within the delay: PX4 cancels the pending failsafe
                self._clear_failsafe()
                if self._nav_mode is not FlightMode.OFFBOARD:
                    self._set_mode(FlightMode.OFFBOARD, now_s)
                self._statustext(mavlink2.MAV_SEVERITY_INFO, "Failsafe cleared: offboard signal")
            elif now_s - self._failsafe_started_s >= cfg.failsafe_action_delay_s:
                action = _LOSS_ACTION_MODE[OffboardLossAction(cfg.offboard_loss_action)]
                self._failsafe_action_done = True
                # the failsafe action overwrites the intention: no automatic return to OFFBOARD
                self._set_mode(action, now_s)
                self._failsafe_active = True
                self._failsafe_reason = "offboard control signal lost"
                self._failsafe_action_done = True
                self.counters["failsafe_actions"] += 1
                self._statustext(
                    mavlink2.MAV_SEVERITY_WARNING,
                    f"Failsafe: offboard signal lost, switching to {_mode_label(action)}",
                )

        # Takeoff completion → Hold (navigator takeoff.cpp behaviour).
        if (
            self._nav_mode is FlightMode.AUTO_TAKEOFF
            and self._armed
            and self._takeoff_target_ned_m is not None
        ):
            z = float(self._est_position()[2])
            if abs(z - float(self._takeoff_target_ned_m[2])) < cfg.takeoff_acceptance_m:
                self._set_mode(FlightMode.AUTO_LOITER, now_s)

        # Land detector + auto-disarm (COM_DISARM_LAND, COM_DISARM_PRFLT).
        if self._armed:
            landed = self._landed()
            if not landed:
                self._has_flown_since_arm = True
                self._landed_since_s = None
            elif self._landed_since_s is None:
                self._landed_since_s = now_s
            if (
                landed
                and self._has_flown_since_arm
                and cfg.disarm_land_delay_s > 0
                and self._landed_since_s is not None
                and now_s - self._landed_since_s >= cfg.disarm_land_delay_s
            ):
                self._statustext(mavlink2.MAV_SEVERITY_INFO, "Landing detected")
                self._disarm(now_s, "auto disarm after landing")
            elif (
                landed
                and not self._has_flown_since_arm
                and cfg.disarm_preflight_s > 0
                and now_s - self._armed_at_s >= cfg.disarm_preflight_s
            ):
                self._disarm(now_s, "auto disarm: no takeoff")

    def _nav_mode_hold_during_failsafe(self, now_s: float) -> None:
        self._set_mode(FlightMode.AUTO_LOITER, now_s, intended=False)
        # _set_mode clears the failsafe for non-offboard modes; restore it
        self._failsafe_active = True
        self._failsafe_reason = "offboard control signal lost"
        self._failsafe_started_s = now_s

    def _disarm(self, now_s: float, reason: str) -> None:
        self._armed = False
        self._landed_since_s = None
        self.counters["disarms"] += 1
        log.info("disarmed (%s) at t=%.3f", reason, now_s)
        self._statustext(mavlink2.MAV_SEVERITY_INFO, f"Disarmed by {reason}")
        if self._nav_mode is FlightMode.OFFBOARD and not self.offboard_signal_ok(now_s):
            self._set_mode(FlightMode.AUTO_LOITER, now_s, intended=False)
        self._clear_failsafe()

    # ------------------------------------------------------------------ commands
    def _handle_command(self, msg: Any, command: int, p: list[float]) -> None:
        self.counters["rx_commands"] += 1
        cfg = self.config
        if command in (
            mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
            mavlink2.MAV_CMD_REQUEST_PROTOCOL_VERSION,
        ):
            target_ok = msg.target_system in (0, cfg.system_id)  # any component
        else:
            target_ok = self._for_us(msg.target_system, msg.target_component)
        if not target_ok:
            self.counters["rx_cmd_other_target"] += 1
            return
        result: int
        if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._cmd_arm_disarm(p[0], p[1])
        elif command == mavlink2.MAV_CMD_DO_SET_MODE:
            result = self._cmd_set_mode(p[0], p[1], p[2])
        elif command == mavlink2.MAV_CMD_NAV_TAKEOFF:
            result = self._cmd_request_mode(FlightMode.AUTO_TAKEOFF)
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                self._begin_takeoff(float(p[6]))
        elif command == mavlink2.MAV_CMD_NAV_LAND:
            self._set_mode(FlightMode.AUTO_LAND, self._t_s)  # always allowed (force)
            self._statustext(mavlink2.MAV_SEVERITY_INFO, "Landing at current position")
            result = mavlink2.MAV_RESULT_ACCEPTED
        elif command == mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = self._cmd_request_mode(FlightMode.AUTO_RTL)
        elif command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            result = self._cmd_request_message(int(p[0]))
        elif command == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._outbox.append(self._msg_autopilot_version(self._t_s))
            result = mavlink2.MAV_RESULT_ACCEPTED
        elif command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._cmd_set_message_interval(int(p[0]), float(p[1]))
        elif command == mavlink2.MAV_CMD_GET_HOME_POSITION:
            self._outbox.append(self._msg_home_position(self._t_s))
            result = mavlink2.MAV_RESULT_ACCEPTED
        else:
            self.counters["rx_cmd_unsupported"] += 1
            result = mavlink2.MAV_RESULT_UNSUPPORTED
        self._ack(msg, command, result)

    def _ack(self, msg: Any, command: int, result: int) -> None:
        self._outbox.append(
            mavlink2.MAVLink_command_ack_message(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _cmd_arm_disarm(self, p1: float, p2: float) -> int:
        now_s = self._t_s
        if not (math.isfinite(p1) and math.isfinite(p2 if math.isfinite(p2) else 0.0)):
            return mavlink2.MAV_RESULT_DENIED
        action = round(p1)
        forced = math.isfinite(p2) and round(p2) == FORCE_DISARM_MAGIC
        if action == 1:
            if self._armed:
                return mavlink2.MAV_RESULT_ACCEPTED
            reason = self._arming_denied_reason(now_s)
            if reason is not None:
                self.counters["arm_denied"] += 1
                if self.config.arming_denied_statustext:
                    self._statustext(mavlink2.MAV_SEVERITY_CRITICAL, f"Arming denied: {reason}")
                return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
            self._armed = True
            self._armed_at_s = now_s
            self._has_flown_since_arm = False
            self._landed_since_s = None
            self.counters["arms"] += 1
            self._hold_target_ned_m = self._est_position()
            self._hold_yaw_rad = self._truth_yaw()
            if self._nav_mode is FlightMode.AUTO_TAKEOFF and self._takeoff_target_ned_m is None:
                self._begin_takeoff(math.nan)
            self._statustext(mavlink2.MAV_SEVERITY_INFO, "Armed by external command")
            log.info("armed at t=%.3f in %s", now_s, self._nav_mode.name)
            return mavlink2.MAV_RESULT_ACCEPTED
        if action == 0:
            if not self._armed:
                return mavlink2.MAV_RESULT_ACCEPTED
            if not self._landed() and not forced:
                self._statustext(mavlink2.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
            self._disarm(now_s, "external command")
            return mavlink2.MAV_RESULT_ACCEPTED
        self._statustext(mavlink2.MAV_SEVERITY_CRITICAL, f"Unsupported ARM_DISARM param: {p1:.3f}")
        return mavlink2.MAV_RESULT_DENIED

    def _arming_denied_reason(self, now_s: float) -> str | None:
        if not self.estimator_ready(now_s):
            return "Resolve system health failures first"
        if not self._landed():
            return "vehicle not landed"
        if self._intended_mode is FlightMode.OFFBOARD and not self.offboard_stream_ready(now_s):
            return "No offboard signal"
        if self._intended_mode in (FlightMode.MANUAL, FlightMode.ACRO, FlightMode.STABILIZED):
            return "No manual control input"
        return None

    def _cmd_set_mode(self, p1: float, p2: float, p3: float) -> int:
        if not (math.isfinite(p1) and math.isfinite(p2) and math.isfinite(p3)):
            return mavlink2.MAV_RESULT_DENIED
        base_mode = int(p1)
        if not base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self.counters["set_mode_base_only"] += 1
            return mavlink2.MAV_RESULT_UNSUPPORTED
        mode = FlightMode.from_px4(int(p2), int(p3))
        if mode is None:
            self._statustext(mavlink2.MAV_SEVERITY_CRITICAL, "Unsupported auto mode")
            return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        if mode is FlightMode.AUTO_LAND:
            self._set_mode(mode, self._t_s)
            return mavlink2.MAV_RESULT_ACCEPTED
        if mode is FlightMode.AUTO_TAKEOFF:
            result = self._cmd_request_mode(mode)
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                self._begin_takeoff(math.nan)
            return result
        return self._cmd_request_mode(mode)

    def _cmd_request_mode(self, mode: FlightMode) -> int:
        """UserModeIntention::change: always allowed disarmed, armed only if it can run."""
        now_s = self._t_s
        can_run = self._mode_can_run(mode, now_s)
        if self._armed and not can_run and self.config.reject_unavailable_mode_when_armed:
            self._statustext(
                mavlink2.MAV_SEVERITY_CRITICAL,
                f"Switching to {_mode_label(mode)} is currently not available",
            )
            return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        self._intended_mode = mode
        if self._failsafe_active:
            self._clear_failsafe()  # a user mode change clears the offboard-loss failsafe
        if can_run:
            self._set_mode(mode, now_s)
        else:
            log.info("mode %s latched as intention (cannot run yet)", mode.name)
        return mavlink2.MAV_RESULT_ACCEPTED
