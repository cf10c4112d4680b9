"""PX4 parameters of the emulation: which exist, their PARAM_VALUE encoding, and the
PARAM_REQUEST_READ / PARAM_REQUEST_LIST / PARAM_SET handlers."""

from __future__ import annotations

import dataclasses
import logging
import math
import struct
from typing import Any

from services.mavlink_common import mavlink2
from services.sim.autopilot.modes import OffboardLossAction

# One logger for the whole emulation, named as before the split into modules.
log = logging.getLogger("services.sim.autopilot")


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


class ParameterMixin:
    """PX4's parameter protocol over the emulation's config and vehicle parameters.

    Part of :class:`~services.sim.autopilot.core.Px4AutopilotCore`: the methods use its
    state (config, vehicle, counters, outbox, mode and failsafe fields).
    """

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
