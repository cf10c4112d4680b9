"""The emulated PX4's frozen config (its parameters, with the only copy of the defaults) and
the small records it reads and reports."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.mavlink_common import mavlink2
from services.sim.autopilot.modes import FlightMode, LandedState, OffboardLossAction
from services.sim.autopilot.params import _PX4_EXTRA_PARAMS

# Message ids of the periodic streams (PX4 "onboard" mavlink mode rates by default).
_DEFAULT_STREAM_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 5.0,
    "LOCAL_POSITION_NED": 30.0,
    "ATTITUDE": 100.0,
    "GLOBAL_POSITION_INT": 50.0,
    "HOME_POSITION": 0.5,
}
_STREAM_MSG_IDS: dict[str, int] = {
    "HEARTBEAT": mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": mavlink2.MAVLINK_MSG_ID_SYS_STATUS,
    "EXTENDED_SYS_STATE": mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "LOCAL_POSITION_NED": mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ATTITUDE": mavlink2.MAVLINK_MSG_ID_ATTITUDE,
    "GLOBAL_POSITION_INT": mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "HOME_POSITION": mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
}


@dataclass(frozen=True)
class AutopilotConfig:
    """Emulated PX4 parameters. Names in comments are the PX4 parameters they stand for."""

    system_id: int = 1  # MAV_SYS_ID
    component_id: int = 1  # MAV_COMP_ID_AUTOPILOT1
    estimator_ready_delay_s: float = 2.0  # real SITL: ~45 s until EKF2 lets you arm
    offboard_loss_timeout_s: float = 1.0  # COM_OF_LOSS_T
    offboard_loss_action: OffboardLossAction = OffboardLossAction.POSITION  # COM_OBL_RC_ACT
    # Offboard loss -> failsafe action (Position): measured on v1.15.4 SITL without RC, PX4
    # switched 0.7-0.9 s after declaring the loss (POSCTL 1.88 s after the last setpoint
    # with COM_OF_LOSS_T 1, 1.17 s with 0.5), whatever COM_FAIL_ACT_T (5 s or 0) said: the
    # failsafe hold delay applies only when a user can take over.
    failsafe_action_delay_s: float = 0.8
    # True: heartbeat shows AUTO_LOITER (Hold) during the failsafe delay, as PX4 >= 1.14's
    # failsafe framework does; False: still OFFBOARD until the action (what was observed).
    failsafe_hold_mode_during_delay: bool = False
    offboard_min_rate_hz: float = 2.0  # setpoints must arrive >= 2 Hz before the switch
    # PX4 code rejects a switch to a mode that cannot run while ARMED (TEMPORARILY_REJECTED);
    # while disarmed it always ACCEPTs and latches the intention (UserModeIntention.cpp).
    reject_unavailable_mode_when_armed: bool = True
    disarm_land_delay_s: float = 2.0  # COM_DISARM_LAND
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT (armed but never took off)
    takeoff_alt_m: float = 2.5  # MIS_TAKEOFF_ALT
    xy_cruise_mps: float = 5.0  # MPC_XY_CRUISE
    takeoff_speed_mps: float = 1.5  # MPC_TKO_SPEED
    land_speed_mps: float = 0.7  # MPC_LAND_SPEED
    z_vel_max_up_mps: float = 3.0  # MPC_Z_VEL_MAX_UP
    z_vel_max_down_mps: float = 1.5  # MPC_Z_VEL_MAX_DN
    xy_p_gain: float = 0.95  # MPC_XY_P
    z_p_gain: float = 1.0  # MPC_Z_P
    takeoff_acceptance_m: float = 0.3
    # PX4 v1.15.4 SIH's default home (SIH_LOC_LAT0/LON0/H0 when no parameter is set)
    home_lat_deg: float = 45.467116
    home_lon_deg: float = -73.757837
    home_alt_amsl_m: float = 32.34
    # --- PX4's realities, measured on v1.15.4 SITL (SIH) on a 2-core machine (docs/px4.md).
    # PX4 boot-clock seconds per wall second: SIH's lock-step loop ran 1.3-1.9 % slow, so
    # time_boot_ms (and TIMESYNC) fall behind wall time by 13-19 ms every second.
    clock_rate: float = 0.985
    # The estimate PX4 reports and flies (LOCAL_POSITION_NED, GLOBAL_POSITION_INT) differs
    # from the truth by a slowly varying error of these amplitudes (measured in flight:
    # altitude -1.1..+1.8 m). Periods near estimate_error_period_s, phases from the seed.
    estimate_error_xy_m: float = 0.5
    estimate_error_z_m: float = 1.0
    estimate_error_period_s: float = 120.0  # slow: at most ~0.07 m/s of apparent drift
    estimate_seed: int = 0
    # Before the estimator is ready (no GPS fix yet) the position dead-reckons away at this
    # speed and resets when it becomes ready (measured: 60-80 m drift, then a reset).
    prefix_drift_mps: float = 1.0
    # PX4 >= 1.13 reports health/arming failures as events (MAVLink EVENT), not STATUSTEXT:
    # on the offboard link a refused ARM is only a COMMAND_ACK TEMPORARILY_REJECTED.
    arming_denied_statustext: bool = False
    # PX4 answers TIMESYNC requests (tc1 = 0) with its boot clock in ns.
    answer_timesync: bool = True
    # Parameters that exist but do not change what this emulation does (value, is_int).
    extra_params: Mapping[str, tuple[float, bool]] = field(
        default_factory=lambda: dict(_PX4_EXTRA_PARAMS)
    )
    stream_rates_hz: Mapping[str, float] = field(
        default_factory=lambda: dict(_DEFAULT_STREAM_RATES_HZ)
    )
    max_physics_dt_s: float = 0.01  # longer steps are subdivided
    max_catchup_s: float = 0.5  # longer gaps are treated as a pause, not simulated

    @classmethod
    def ideal(cls, **overrides: Any) -> AutopilotConfig:
        """PX4's realities switched off (clock exact, estimate = truth, no pre-fix drift), for
        tests that check one exact behaviour; every other value is the default."""
        values: dict[str, Any] = {
            "clock_rate": 1.0,
            "estimate_error_xy_m": 0.0,
            "estimate_error_z_m": 0.0,
            "prefix_drift_mps": 0.0,
        }
        return cls(**{**values, **overrides})

    def __post_init__(self) -> None:
        if not 1 <= self.system_id <= 255:
            raise ValueError("system_id must be 1..255")
        OffboardLossAction(self.offboard_loss_action)  # raises for unmodelled actions
        if not 0.5 <= self.clock_rate <= 2.0:
            raise ValueError("clock_rate must be in [0.5, 2]")
        if min(self.estimate_error_xy_m, self.estimate_error_z_m, self.prefix_drift_mps) < 0:
            raise ValueError("estimate errors and drift must be >= 0")
        if self.estimate_error_period_s <= 0:
            raise ValueError("estimate_error_period_s must be > 0")
        unknown = set(self.stream_rates_hz) - set(_STREAM_MSG_IDS)
        if unknown:
            raise ValueError(f"unknown streams: {sorted(unknown)}")


@dataclass(frozen=True)
class OffboardSetpoint:
    """A decoded SET_POSITION_TARGET_LOCAL_NED in the local NED frame; NaN = not controlled."""

    t_s: float
    position_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    acceleration_ned_mps2: np.ndarray
    yaw_rad: float
    yaw_rate_radps: float


@dataclass(frozen=True)
class AutopilotStatus:
    """Small typed snapshot for shells and tests."""

    t_s: float
    mode: FlightMode
    intended_mode: FlightMode
    custom_mode: int
    armed: bool
    landed_state: LandedState
    estimator_ready: bool
    offboard_signal_ok: bool
    offboard_setpoint_rate_hz: float
    failsafe_active: bool
    failsafe_reason: str | None
    counters: Mapping[str, int]
