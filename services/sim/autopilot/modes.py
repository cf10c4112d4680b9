"""PX4 flight modes, landed states and offboard-loss actions as the emulation reports them."""

from __future__ import annotations

import enum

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
    px4_custom_mode,
)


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
