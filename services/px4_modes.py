"""PX4's custom modes as a HEARTBEAT's ``custom_mode`` and DO_SET_MODE's params carry them
(PX4 ``src/modules/commander/px4_custom_mode.h``): the one copy for the bridge, the sim's
PX4 emulation and the run's direct lander. Pure: no pymavlink."""

from __future__ import annotations

# Main modes.
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_MAIN_RATTITUDE = 8
# Sub modes of AUTO.
PX4_SUB_AUTO_READY = 1
PX4_SUB_AUTO_TAKEOFF = 2
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_MISSION = 4
PX4_SUB_AUTO_RTL = 5
PX4_SUB_AUTO_LAND = 6

_MAIN_NAMES = {
    PX4_MAIN_MANUAL: "MANUAL",
    PX4_MAIN_ALTCTL: "ALTCTL",
    PX4_MAIN_POSCTL: "POSCTL",
    PX4_MAIN_AUTO: "AUTO",
    PX4_MAIN_ACRO: "ACRO",
    PX4_MAIN_OFFBOARD: "OFFBOARD",
    PX4_MAIN_STABILIZED: "STABILIZED",
    PX4_MAIN_RATTITUDE: "RATTITUDE",
}
_AUTO_SUB_NAMES = {
    PX4_SUB_AUTO_READY: "READY",
    PX4_SUB_AUTO_TAKEOFF: "TAKEOFF",
    PX4_SUB_AUTO_LOITER: "LOITER",
    PX4_SUB_AUTO_MISSION: "MISSION",
    PX4_SUB_AUTO_RTL: "RTL",
    PX4_SUB_AUTO_LAND: "LAND",
}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """Pack PX4's HEARTBEAT custom_mode: ``(sub_mode << 24) | (main_mode << 16)``."""
    return ((sub_mode & 0xFF) << 24) | ((main_mode & 0xFF) << 16)


def decode_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """Inverse of :func:`px4_custom_mode`: returns ``(main_mode, sub_mode)``."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_mode_name(main_mode: int, sub_mode: int) -> str:
    """Human name of a PX4 custom mode, e.g. ``OFFBOARD`` or ``AUTO.LOITER``."""
    name = _MAIN_NAMES.get(main_mode, f"MODE{main_mode}")
    if main_mode == PX4_MAIN_AUTO:
        name += "." + _AUTO_SUB_NAMES.get(sub_mode, str(sub_mode))
    return name
