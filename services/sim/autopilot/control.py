"""The emulated PX4's position and velocity setpoints per mode (hold, offboard, takeoff,
land, return) handed to the vehicle model."""

from __future__ import annotations

import math

import numpy as np

from services.sim.autopilot.modes import FlightMode, LandedState


class ControlMixin:
    """Setpoints of the flight modes (navigator / mc_pos_control stand-in).

    Part of :class:`~services.sim.autopilot.core.Px4AutopilotCore`: the methods use its
    state (config, vehicle, counters, outbox, mode and failsafe fields).
    """

    # ------------------------------------------------------------------ control
    def _position_controller(
        self, target_ned_m: np.ndarray, *, vz_up_max: float, vz_down_max: float
    ) -> np.ndarray:
        cfg = self.config
        pos = self._est_position()
        err = target_ned_m - pos
        v = np.array([cfg.xy_p_gain * err[0], cfg.xy_p_gain * err[1], cfg.z_p_gain * err[2]])
        vxy = float(np.hypot(v[0], v[1]))
        if vxy > cfg.xy_cruise_mps:
            v[:2] *= cfg.xy_cruise_mps / vxy
        v[2] = float(np.clip(v[2], -vz_up_max, vz_down_max))
        return v

    def _hold_velocity(self) -> np.ndarray:
        if self._hold_target_ned_m is None:
            self._hold_target_ned_m = self._est_position()
        if self._landed() and self._hold_target_ned_m[2] >= self._est_position()[2] - 0.05:
            return np.zeros(3)
        return self._position_controller(
            self._hold_target_ned_m,
            vz_up_max=self.config.z_vel_max_up_mps,
            vz_down_max=self.config.z_vel_max_down_mps,
        )

    def _offboard_command(self) -> tuple[np.ndarray, float | None, float | None]:
        sp = self._last_sp
        if (
            sp is None
            or sp.t_s < self._offboard_entered_s
            or (self._failsafe_active and not self._failsafe_action_done)
        ):
            return self._hold_velocity(), self._hold_yaw_rad, None
        v = sp.velocity_ned_mps.copy()
        pos = self._est_position()
        cfg = self.config
        for i, gain in ((0, cfg.xy_p_gain), (1, cfg.xy_p_gain), (2, cfg.z_p_gain)):
            p_sp = sp.position_ned_m[i]
            if math.isfinite(p_sp):
                ff = v[i] if math.isfinite(v[i]) else 0.0
                v[i] = ff + gain * (p_sp - pos[i])
            elif not math.isfinite(v[i]):
                v[i] = 0.0  # uncontrolled axis: PX4 would hold; we command zero velocity
        yaw_sp: float | None = None
        yaw_rate_sp: float | None = None
        if math.isfinite(sp.yaw_rad):
            yaw_sp = sp.yaw_rad
        elif math.isfinite(sp.yaw_rate_radps):
            yaw_rate_sp = sp.yaw_rate_radps
        else:
            yaw_sp = self._hold_yaw_rad
        return v, yaw_sp, yaw_rate_sp

    def _step_vehicle(self, dt_s: float, now_s: float) -> None:
        if not self._armed:
            self.vehicle.step(dt_s, None, armed=False)
            return
        cfg = self.config
        yaw_sp: float | None = self._hold_yaw_rad
        yaw_rate_sp: float | None = None
        mode = self._nav_mode
        if mode is FlightMode.OFFBOARD:
            v, yaw_sp, yaw_rate_sp = self._offboard_command()
            if yaw_rate_sp is not None:
                self._hold_yaw_rad = self._truth_yaw()
            elif yaw_sp is not None:
                self._hold_yaw_rad = yaw_sp
        elif mode is FlightMode.AUTO_TAKEOFF:
            if self._takeoff_target_ned_m is None:
                self._begin_takeoff(math.nan)
            assert self._takeoff_target_ned_m is not None
            v = self._position_controller(
                self._takeoff_target_ned_m,
                vz_up_max=cfg.takeoff_speed_mps,
                vz_down_max=cfg.z_vel_max_down_mps,
            )
        elif mode is FlightMode.AUTO_LAND:
            tgt = (
                self._hold_target_ned_m
                if self._hold_target_ned_m is not None
                else (self._est_position())
            )
            v = self._position_controller(tgt, vz_up_max=0.0, vz_down_max=0.0)
            v[2] = 0.0 if self._landed() else cfg.land_speed_mps
        elif mode is FlightMode.AUTO_RTL:
            v = self._rtl_velocity()
        else:  # POSCTL / ALTCTL / Hold / Ready / anything else: hold position
            v = self._hold_velocity()
        self.vehicle.step(
            dt_s,
            np.asarray(v, dtype=float),
            armed=True,
            yaw_setpoint_rad=yaw_sp,
            yaw_rate_setpoint_radps=yaw_rate_sp,
        )

    def _rtl_velocity(self) -> np.ndarray:
        cfg = self.config
        pos = self._est_position()
        home = np.array([0.0, 0.0, pos[2]])
        if self._rtl_phase == 0:
            if float(np.hypot(pos[0], pos[1])) < 0.5:
                self._rtl_phase = 1
            return self._position_controller(home, vz_up_max=0.0, vz_down_max=0.0)
        v = self._position_controller(home, vz_up_max=0.0, vz_down_max=0.0)
        v[2] = 0.0 if self._landed() else cfg.land_speed_mps
        return v

    def _begin_takeoff(self, alt_amsl_m: float) -> None:
        cfg = self.config
        pos = self._est_position()
        if math.isfinite(alt_amsl_m):
            z_target = -(alt_amsl_m - cfg.home_alt_amsl_m)
        else:
            z_target = min(float(pos[2]), 0.0) - cfg.takeoff_alt_m
        self._takeoff_target_ned_m = np.array([pos[0], pos[1], z_target])

    def _landed_state(self) -> LandedState:
        if self._landed():
            return LandedState.ON_GROUND
        if not self._armed:
            return LandedState.IN_AIR
        if self._nav_mode is FlightMode.AUTO_TAKEOFF:
            return LandedState.TAKEOFF
        if self._nav_mode is FlightMode.AUTO_LAND or (
            self._nav_mode is FlightMode.AUTO_RTL and self._rtl_phase == 1
        ):
            return LandedState.LANDING
        return LandedState.IN_AIR
