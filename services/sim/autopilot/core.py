"""The emulated PX4 (:class:`Px4AutopilotCore`): its state, the public API and the step
loop; the behaviour lives in the mixins of the sibling modules, one role each."""

from __future__ import annotations

import logging
import math
from collections import Counter, deque
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from services.mavlink_common import mavlink2
from services.sim.autopilot.commander import CommanderMixin
from services.sim.autopilot.config import (
    _STREAM_MSG_IDS,
    AutopilotConfig,
    AutopilotStatus,
    OffboardSetpoint,
)
from services.sim.autopilot.control import ControlMixin
from services.sim.autopilot.mavlink_rx import MavlinkRxMixin
from services.sim.autopilot.mavlink_tx import MavlinkTxMixin, _Stream
from services.sim.autopilot.modes import FlightMode
from services.sim.autopilot.params import ParameterMixin
from services.sim.vehicle import MulticopterModel

# One logger for the whole emulation, named as before the split into modules.
log = logging.getLogger("services.sim.autopilot")


class Px4AutopilotCore(
    CommanderMixin, ControlMixin, MavlinkRxMixin, MavlinkTxMixin, ParameterMixin
):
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
        """Handle one decoded incoming MAVLink message at ``now_s``. Never raises on bad
        content. The vehicle is first flown up to ``now_s``: moving the clock without it would
        drop the time since the last step from the simulation (each setpoint between two
        physics ticks slowed the vehicle; at 120 Hz setpoints by about a fifth)."""
        if now_s > self._t_s:
            self.step(now_s)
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

    _rx_handlers: ClassVar[dict[str, Callable[[Px4AutopilotCore, Any], None]]] = {
        "SET_POSITION_TARGET_LOCAL_NED": MavlinkRxMixin._rx_set_position_target_local_ned,
        "COMMAND_LONG": MavlinkRxMixin._rx_command_long,
        "COMMAND_INT": MavlinkRxMixin._rx_command_int,
        "SET_MODE": MavlinkRxMixin._rx_set_mode,
        "HEARTBEAT": MavlinkRxMixin._rx_heartbeat,
        "TIMESYNC": MavlinkRxMixin._rx_timesync,
        "PARAM_REQUEST_READ": ParameterMixin._rx_param_request_read,
        "PARAM_REQUEST_LIST": ParameterMixin._rx_param_request_list,
        "PARAM_SET": ParameterMixin._rx_param_set,
    }
