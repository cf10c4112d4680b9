"""PX4 autopilot emulation core: commander state machine + MAVLink message handling.

Pure core: no sockets, no threads, no wall clock. Time is injected as ``now_s`` (monotonic
seconds) into every call, so the same code runs in lock-step tests and behind the real-time
UDP endpoint (:mod:`services.sim.mavlink_endpoint`).

Inputs are decoded pymavlink (MAVLink 2, dialect ``common``) message objects; outputs are
pymavlink message objects queued in an outbox that the caller drains with
:meth:`Px4AutopilotCore.take_outgoing` and packs/sends itself.

What is emulated, and the PX4 source each behaviour follows, is listed in the module-level
docs of each handler; the summary lives in ``Px4AutopilotCore``'s docstring.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
import struct
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import pymap3d

from services.mavlink_common import mavlink2
from services.px4_modes import (
    PX4_MAIN_ACRO,
    PX4_MAIN_ALTCTL,
    PX4_MAIN_AUTO,
    PX4_MAIN_MANUAL,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_MAIN_STABILIZED,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    PX4_SUB_AUTO_MISSION,
    PX4_SUB_AUTO_READY,
    PX4_SUB_AUTO_RTL,
    PX4_SUB_AUTO_TAKEOFF,
    decode_px4_custom_mode,
    px4_custom_mode,
)
from services.sim.vehicle import MulticopterModel

__all__ = [
    "AutopilotConfig",
    "AutopilotStatus",
    "FlightMode",
    "LandedState",
    "OffboardLossAction",
    "OffboardSetpoint",
    "Px4AutopilotCore",
    "decode_px4_custom_mode",
    "ned_to_geodetic",
    "px4_custom_mode",
]

log = logging.getLogger(__name__)

_EARTH_RADIUS_M = 6_378_137.0

# POSITION_TARGET_TYPEMASK bits (MAVLink common.xml)
_TM_X, _TM_Y, _TM_Z = 1, 2, 4
_TM_VX, _TM_VY, _TM_VZ = 8, 16, 32
_TM_AX, _TM_AY, _TM_AZ = 64, 128, 256
_TM_FORCE = 512
_TM_YAW = 1024
_TM_YAW_RATE = 2048

FORCE_DISARM_MAGIC = 21196
MAV_COMP_ID_ALL = 0

# PX4 release 1.15.4 encoded as in AUTOPILOT_VERSION: major<<24 | minor<<16 | patch<<8 | type
_PX4_SW_VERSION = (1 << 24) | (15 << 16) | (4 << 8) | 0xFF


class FlightMode(enum.Enum):
    """PX4 navigation states that this emulation can report, as (main_mode, sub_mode)."""

    MANUAL = (PX4_MAIN_MANUAL, 0)
    ALTCTL = (PX4_MAIN_ALTCTL, 0)
    POSCTL = (PX4_MAIN_POSCTL, 0)
    AUTO_READY = (PX4_MAIN_AUTO, PX4_SUB_AUTO_READY)
    AUTO_TAKEOFF = (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF)
    AUTO_LOITER = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
    AUTO_MISSION = (PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION)
    AUTO_RTL = (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL)
    AUTO_LAND = (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND)
    ACRO = (PX4_MAIN_ACRO, 0)
    OFFBOARD = (PX4_MAIN_OFFBOARD, 0)
    STABILIZED = (PX4_MAIN_STABILIZED, 0)

    @property
    def main_mode(self) -> int:
        return self.value[0]

    @property
    def sub_mode(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(self.main_mode, self.sub_mode)

    @classmethod
    def from_px4(cls, main_mode: int, sub_mode: int) -> FlightMode | None:
        """Map DO_SET_MODE params like Commander::handle_command (None = unsupported)."""
        if main_mode == PX4_MAIN_AUTO:
            if sub_mode == 0:
                return cls.AUTO_MISSION  # PX4: AUTO without sub mode means mission
            for m in cls:
                if m.value == (main_mode, sub_mode):
                    return m
            return None
        for m in cls:
            if m.main_mode == main_mode:
                return m
        return None


class LandedState(enum.IntEnum):
    """MAV_LANDED_STATE values."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class OffboardLossAction(enum.IntEnum):
    """COM_OBL_RC_ACT values (PX4 parameter reference). Only the listed ones are modelled."""

    POSITION = 0
    ALTITUDE = 1
    LAND = 4
    HOLD = 5


_LOSS_ACTION_MODE: dict[OffboardLossAction, FlightMode] = {
    OffboardLossAction.POSITION: FlightMode.POSCTL,
    OffboardLossAction.ALTITUDE: FlightMode.ALTCTL,
    OffboardLossAction.LAND: FlightMode.AUTO_LAND,
    OffboardLossAction.HOLD: FlightMode.AUTO_LOITER,
}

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


# PX4 parameters the emulation models, by PX4 name: the AutopilotConfig field holding the
# value (the config is the only copy of the defaults) and whether PX4 stores it as INT32.
_CONFIG_PARAMS: dict[str, tuple[str, bool]] = {
    "MAV_SYS_ID": ("system_id", True),
    "COM_OF_LOSS_T": ("offboard_loss_timeout_s", False),
    "COM_OBL_RC_ACT": ("offboard_loss_action", True),
    "COM_DISARM_LAND": ("disarm_land_delay_s", False),
    "COM_DISARM_PRFLT": ("disarm_preflight_s", False),
    "MIS_TAKEOFF_ALT": ("takeoff_alt_m", False),
    "MPC_XY_CRUISE": ("xy_cruise_mps", False),
    "MPC_TKO_SPEED": ("takeoff_speed_mps", False),
    "MPC_LAND_SPEED": ("land_speed_mps", False),
    "MPC_Z_VEL_MAX_UP": ("z_vel_max_up_mps", False),
    "MPC_Z_VEL_MAX_DN": ("z_vel_max_down_mps", False),
    "MPC_XY_P": ("xy_p_gain", False),
    "MPC_Z_P": ("z_p_gain", False),
}
# Read at boot only (PX4: reboot required); PARAM_SET stores them without effect.
_READ_ONLY_PARAMS = frozenset({"MAV_SYS_ID"})
# Limits of the vehicle model (services.sim.vehicle.Px4MulticopterParams), same PX4 names.
_VEHICLE_PARAMS = ("MPC_XY_VEL_MAX", "MPC_TILTMAX_AIR", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN")
# SIH's home: INT32 degrees x 1e7 and REAL32 metres, applied by SIH at boot only.
_SIH_HOME_PARAMS = ("SIH_LOC_LAT0", "SIH_LOC_LON0", "SIH_LOC_H0")
# Further PX4 v1.15.4 defaults a companion reads (read from SITL with PARAM_REQUEST_READ);
# the emulation's behaviour does not depend on them.
_PX4_EXTRA_PARAMS: dict[str, tuple[float, bool]] = {
    "COM_FAIL_ACT_T": (5.0, False),  # held and reported; see failsafe_action_delay_s
    "MPC_ACC_HOR": (3.0, False),
    "MPC_ACC_HOR_MAX": (5.0, False),
    "MPC_ACC_UP_MAX": (4.0, False),
    "MPC_ACC_DOWN_MAX": (3.0, False),
    "MPC_JERK_AUTO": (4.0, False),
    "MPC_JERK_MAX": (8.0, False),
    "NAV_DLL_ACT": (0.0, True),
    "COM_RC_IN_MODE": (1.0, True),
    "COM_ARM_WO_GPS": (1.0, True),
    "EKF2_HGT_REF": (1.0, True),
}


def encode_param_value(value: float, is_int: bool) -> float:
    """PX4's PARAM_VALUE encoding: INT32 parameters travel bytewise in the float field
    (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE: MAV_SYS_ID 1 arrives as 1.4e-45)."""
    if not is_int:
        return float(value)
    return struct.unpack("<f", struct.pack("<i", round(value)))[0]


def decode_param_value(raw: float, param_type: int) -> float:
    """Inverse of :func:`encode_param_value` for MAV_PARAM_TYPE_INT32 / REAL32."""
    if param_type == mavlink2.MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", raw))[0])
    return float(raw)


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


def ned_to_geodetic(
    lat0_deg: float, lon0_deg: float, alt0_m: float, position_ned_m: np.ndarray
) -> tuple[float, float, float]:
    """Local NED (m) about a home point to (lat deg, lon deg, alt AMSL m) on WGS-84.

    The single place the simulator converts; pymap3d, as the localisation adapters use for
    the inverse, so both sides of a MAVLink position agree exactly.
    """
    n, e, d = (float(v) for v in position_ned_m)
    lat, lon, alt = pymap3d.ned2geodetic(n, e, d, lat0_deg, lon0_deg, alt0_m)
    return float(lat), float(lon), float(alt)


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _finite_or_nan(v: float) -> float:
    return float(v) if math.isfinite(v) else math.nan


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


class Px4AutopilotCore:
    """Emulates the parts of PX4's commander, navigator and mavlink modules a companion sees.

    Follows (PX4-Autopilot, v1.14/1.15 era):
      * ``src/modules/mavlink/mavlink_receiver.cpp``: SET_POSITION_TARGET_LOCAL_NED decoding
        (type-mask bits → NaN, LOCAL_NED and BODY_NED with velocity rotated by yaw only,
        other frames rejected with STATUSTEXT, all-NaN setpoints "invalid" and not counted as
        offboard signal, target sysid/compid 0 = broadcast); COMMAND_LONG/INT dispatch;
        REQUEST_MESSAGE / REQUEST_AUTOPILOT_CAPABILITIES / SET_MESSAGE_INTERVAL; SET_MODE.
      * ``src/modules/commander/Commander.cpp`` handle_command: DO_SET_MODE reads param1
        (custom-mode flag), param2 (main mode), param3 (sub mode); ARM_DISARM with 21196 force;
        NAV_TAKEOFF / NAV_LAND; commands for another sysid/compid ignored.
      * ``UserModeIntention.cpp``: disarmed mode changes always accepted (intention latched,
        effective mode follows once the mode can run); armed: TEMPORARILY_REJECTED if it
        cannot run.
      * ``HealthAndArmingChecks/checks/offboardCheck.cpp``: offboard signal = a valid setpoint
        newer than COM_OF_LOSS_T; COM_OBL_RC_ACT failsafe after a further delay.
      * docs.px4.io "Offboard Mode": stream >= 2 Hz before switching, loss failsafe.
    """

    def __init__(
        self,
        vehicle: MulticopterModel,
        config: AutopilotConfig | None = None,
        *,
        boot_time_s: float = 0.0,
    ) -> None:
        self.config = config or AutopilotConfig()
        self.vehicle = vehicle
        self._boot_s = boot_time_s
        self._t_s = boot_time_s
        self._outbox: list[Any] = []
        self.counters: Counter[str] = Counter()

        self._armed = False
        self._armed_at_s = boot_time_s
        self._has_flown_since_arm = False
        self._landed_since_s: float | None = None
        self._nav_mode = FlightMode.AUTO_LOITER  # PX4 SITL multicopter boots in Hold
        self._intended_mode = FlightMode.AUTO_LOITER
        self._hold_target_ned_m: np.ndarray | None = None
        self._hold_yaw_rad = float(self._truth_yaw())
        self._takeoff_target_ned_m: np.ndarray | None = None
        self._rtl_phase = 0

        self._sp_times: deque[float] = deque(maxlen=64)
        self._last_sp: OffboardSetpoint | None = None
        self._offboard_entered_s = -math.inf

        self._failsafe_active = False
        self._failsafe_reason: str | None = None
        self._failsafe_started_s = 0.0
        self._failsafe_action_done = False

        self._estimator_ready_announced = False
        # Estimator error: three slow sinusoids (periods ~ estimate_error_period_s) with
        # seeded phases, and a pre-fix dead-reckoning drift in a seeded horizontal direction.
        err_rng = np.random.default_rng([self.config.estimate_seed, self.config.system_id])
        self._err_phase = err_rng.uniform(0.0, 2.0 * math.pi, size=3)
        self._err_w = (2.0 * math.pi / self.config.estimate_error_period_s) * np.array(
            [1.0, 0.77, 1.29]
        )
        heading = err_rng.uniform(0.0, 2.0 * math.pi)
        self._drift_dir = np.array([math.cos(heading), math.sin(heading), 0.0])
        self._param_store: dict[str, float] = {}  # extra/SIH parameters set at run time
        self._home_ned_m: np.ndarray | None = None
        self._statustext_id = 0
        self._streams: dict[int, _Stream] = {}
        builders: dict[str, Callable[[float], Any]] = {
            "HEARTBEAT": self._msg_heartbeat,
            "SYS_STATUS": self._msg_sys_status,
            "EXTENDED_SYS_STATE": self._msg_extended_sys_state,
            "LOCAL_POSITION_NED": self._msg_local_position_ned,
            "ATTITUDE": self._msg_attitude,
            "GLOBAL_POSITION_INT": self._msg_global_position_int,
            "HOME_POSITION": self._msg_home_position,
        }
        self._builders_by_id = {_STREAM_MSG_IDS[n]: b for n, b in builders.items()}
        self._builders_by_id[mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION] = (
            self._msg_autopilot_version
        )
        self._builders_by_id[mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN] = (
            self._msg_gps_global_origin
        )
        for name, rate in self.config.stream_rates_hz.items():
            self._streams[_STREAM_MSG_IDS[name]] = _Stream(
                name, _STREAM_MSG_IDS[name], rate, builders[name]
            )
        self._default_periods = {k: s.period_s for k, s in self._streams.items()}

    # ------------------------------------------------------------------ public API
    @property
    def t_s(self) -> float:
        return self._t_s

    @property
    def mode(self) -> FlightMode:
        return self._nav_mode

    @property
    def armed(self) -> bool:
        return self._armed

    def estimator_ready(self, now_s: float | None = None) -> bool:
        t = self._t_s if now_s is None else now_s
        return t - self._boot_s >= self.config.estimator_ready_delay_s

    def offboard_signal_ok(self, now_s: float | None = None) -> bool:
        """PX4 offboardCheck: a valid setpoint newer than COM_OF_LOSS_T."""
        t = self._t_s if now_s is None else now_s
        return bool(self._sp_times) and t - self._sp_times[-1] < self.config.offboard_loss_timeout_s

    def offboard_stream_ready(self, now_s: float | None = None) -> bool:
        """Entry condition: signal fresh and >= offboard_min_rate_hz over the last second."""
        t = self._t_s if now_s is None else now_s
        if not self.offboard_signal_ok(t):
            return False
        window = 1.0
        n = sum(1 for ts in self._sp_times if t - ts <= window)
        return n >= max(1, math.ceil(self.config.offboard_min_rate_hz * window))

    def setpoint_rate_hz(self, now_s: float | None = None) -> float:
        t = self._t_s if now_s is None else now_s
        return float(sum(1 for ts in self._sp_times if t - ts <= 1.0))

    def status(self) -> AutopilotStatus:
        return AutopilotStatus(
            t_s=self._t_s,
            mode=self._nav_mode,
            intended_mode=self._intended_mode,
            custom_mode=self._nav_mode.custom_mode,
            armed=self._armed,
            landed_state=self._landed_state(),
            estimator_ready=self.estimator_ready(),
            offboard_signal_ok=self.offboard_signal_ok(),
            offboard_setpoint_rate_hz=self.setpoint_rate_hz(),
            failsafe_active=self._failsafe_active,
            failsafe_reason=self._failsafe_reason,
            counters=dict(self.counters),
        )

    def take_outgoing(self) -> list[Any]:
        """Return and clear the queued outgoing MAVLink messages (pymavlink objects)."""
        out, self._outbox = self._outbox, []
        return out

    def handle_message(self, msg: Any, now_s: float) -> None:
        """Handle one decoded incoming MAVLink message. Never raises on bad content."""
        self._t_s = max(self._t_s, now_s)
        self.counters["rx_total"] += 1
        try:
            mtype = msg.get_type()
            handler = self._rx_handlers.get(mtype)
            if handler is None:
                if mtype == "BAD_DATA":
                    self.counters["rx_bad_data"] += 1
                else:
                    self.counters["rx_unhandled"] += 1
                return
            handler(self, msg)
        except Exception:
            self.counters["rx_errors"] += 1
            log.exception("error handling %r", msg)

    def step(self, now_s: float) -> None:
        """Advance the vehicle and the state machine to ``now_s`` and queue due streams."""
        dt_total = now_s - self._t_s
        if dt_total < 0:
            return
        if dt_total > self.config.max_catchup_s:
            # e.g. a core built with boot_time_s=0 driven by a monotonic clock, or a stalled
            # host: do not simulate the gap, treat it as a pause
            log.warning("time jump of %.3f s: not simulated", dt_total)
            self.counters["time_jumps"] += 1
            self._t_s = now_s - self.config.max_catchup_s
            dt_total = self.config.max_catchup_s
        n_sub = max(1, math.ceil(dt_total / self.config.max_physics_dt_s - 1e-9))
        dt = dt_total / n_sub
        for i in range(n_sub):
            t = self._t_s + dt * (i + 1) if i < n_sub - 1 else now_s
            self._update_state_machine(t)
            if dt > 0:
                self._step_vehicle(dt, t)
        self._t_s = now_s
        self._update_state_machine(now_s)
        self._emit_streams(now_s)

    # ------------------------------------------------------------------ vehicle access
    def _truth(self) -> Any:
        return self.vehicle.state

    def _truth_yaw(self) -> float:
        return float(self.vehicle.state.yaw_rad)

    def estimate_error_ned_m(self, t_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(position error, its rate) of PX4's estimate against the truth at ``t_s``."""
        cfg = self.config
        t = self._t_s if t_s is None else t_s
        tb = t - self._boot_s
        amp = np.array([cfg.estimate_error_xy_m, cfg.estimate_error_xy_m, cfg.estimate_error_z_m])
        arg = self._err_w * tb + self._err_phase
        err = amp * np.sin(arg)
        rate = amp * self._err_w * np.cos(arg)
        if not self.estimator_ready(t):
            err = err + self._drift_dir * (cfg.prefix_drift_mps * tb)
            rate = rate + self._drift_dir * cfg.prefix_drift_mps
        return err, rate

    def _estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """PX4's estimate (position, velocity) in its local NED frame: what it reports and flies."""
        est = self.vehicle.estimate()
        err, rate = self.estimate_error_ned_m()
        return (
            np.asarray(est.position_ned_m, dtype=float) + err,
            np.asarray(est.velocity_ned_mps, dtype=float) + rate,
        )

    def _est_position(self) -> np.ndarray:
        return self._estimate()[0]

    def _landed(self) -> bool:
        return bool(self.vehicle.state.landed)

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

    # ---------------------------------------------------------------- parameters
    def param_names(self) -> list[str]:
        names = (
            set(_CONFIG_PARAMS)
            | set(_VEHICLE_PARAMS)
            | set(_SIH_HOME_PARAMS)
            | set(self.config.extra_params)
        )
        return sorted(names)

    def param_value(self, name: str) -> tuple[float, bool] | None:
        """(value, is INT32) of a PX4 parameter as this emulated PX4 holds it; None: unknown."""
        cfg = self.config
        if name in _CONFIG_PARAMS:
            attr, is_int = _CONFIG_PARAMS[name]
            return float(getattr(cfg, attr)), is_int
        if name in _VEHICLE_PARAMS:
            return float(getattr(self.vehicle.params, name)), False
        if name in _SIH_HOME_PARAMS:
            home = {
                "SIH_LOC_LAT0": (float(round(cfg.home_lat_deg * 1e7)), True),
                "SIH_LOC_LON0": (float(round(cfg.home_lon_deg * 1e7)), True),
                "SIH_LOC_H0": (float(cfg.home_alt_amsl_m), False),
            }[name]
            return self._param_store.get(name, home[0]), home[1]
        if name in cfg.extra_params:
            value, is_int = cfg.extra_params[name]
            return self._param_store.get(name, float(value)), bool(is_int)
        return None

    def set_param(self, name: str, value: float) -> bool:
        """PARAM_SET semantics: True if stored. Behaviour follows the new value at once,
        except boot-time parameters (MAV_SYS_ID, SIH_LOC_*), which are stored only."""
        current = self.param_value(name)
        if current is None or not math.isfinite(value):
            return False
        _, is_int = current
        if is_int:
            value = float(round(value))
        if name in _READ_ONLY_PARAMS:
            return False
        if name in _SIH_HOME_PARAMS or (
            name in self.config.extra_params and name not in _CONFIG_PARAMS
        ):
            self._param_store[name] = value
            return True
        try:
            if name in _CONFIG_PARAMS:
                attr, _ = _CONFIG_PARAMS[name]
                if attr == "offboard_loss_action":
                    new: Any = OffboardLossAction(int(value))  # unmodelled actions: refused
                elif value < 0:
                    return False
                else:
                    new = value
                self.config = dataclasses.replace(self.config, **{attr: new})
            if name in _VEHICLE_PARAMS:
                self.vehicle.params = dataclasses.replace(self.vehicle.params, **{name: value})
        except (ValueError, TypeError) as exc:
            log.info("PARAM_SET %s=%r refused: %s", name, value, exc)
            return False
        self.counters["params_set"] += 1
        return True

    def _param_value_msg(self, name: str) -> Any:
        value, is_int = self.param_value(name) or (math.nan, False)
        names = self.param_names()
        return mavlink2.MAVLink_param_value_message(
            name.encode("ascii"),
            encode_param_value(value, is_int),
            mavlink2.MAV_PARAM_TYPE_INT32 if is_int else mavlink2.MAV_PARAM_TYPE_REAL32,
            len(names),
            names.index(name),
        )

    @staticmethod
    def _param_id(raw: Any) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", "replace")
        return str(raw).split("\x00", 1)[0].strip()

    def _rx_param_request_read(self, msg: Any) -> None:
        if msg.target_system not in (0, self.config.system_id):
            return
        names = self.param_names()
        index = int(msg.param_index)
        name = self._param_id(msg.param_id) if index < 0 else (
            names[index] if index < len(names) else ""
        )
        if name not in names:
            self.counters["rx_param_unknown"] += 1  # PX4 1.15 does not answer unknown names
            return
        self._outbox.append(self._param_value_msg(name))

    def _rx_param_request_list(self, msg: Any) -> None:
        if msg.target_system not in (0, self.config.system_id):
            return
        for name in self.param_names():
            self._outbox.append(self._param_value_msg(name))

    def _rx_param_set(self, msg: Any) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = self._param_id(msg.param_id)
        if name not in self.param_names():
            self.counters["rx_param_unknown"] += 1
            return
        value = decode_param_value(float(msg.param_value), int(msg.param_type))
        if not self.set_param(name, value):
            self.counters["param_set_refused"] += 1
        # PX4 answers every PARAM_SET with the value it now holds (the old one if refused)
        self._outbox.append(self._param_value_msg(name))

    _rx_handlers: ClassVar[dict[str, Callable[[Px4AutopilotCore, Any], None]]] = {
        "SET_POSITION_TARGET_LOCAL_NED": _rx_set_position_target_local_ned,
        "COMMAND_LONG": _rx_command_long,
        "COMMAND_INT": _rx_command_int,
        "SET_MODE": _rx_set_mode,
        "HEARTBEAT": _rx_heartbeat,
        "TIMESYNC": _rx_timesync,
        "PARAM_REQUEST_READ": _rx_param_request_read,
        "PARAM_REQUEST_LIST": _rx_param_request_list,
        "PARAM_SET": _rx_param_set,
    }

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


def _mode_label(mode: FlightMode) -> str:
    return {
        FlightMode.POSCTL: "Position",
        FlightMode.ALTCTL: "Altitude",
        FlightMode.AUTO_LOITER: "Hold",
        FlightMode.AUTO_LAND: "Land",
        FlightMode.AUTO_RTL: "Return",
        FlightMode.AUTO_TAKEOFF: "Takeoff",
        FlightMode.OFFBOARD: "Offboard",
    }.get(mode, mode.name.title())
