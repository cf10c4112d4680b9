"""PX4 autopilot emulation core: commander state machine + MAVLink message handling.

Pure core: no sockets, no threads, no wall clock. Time is injected as ``now_s`` (monotonic
seconds) into every call, so the same code runs in lock-step tests and behind the real-time
UDP endpoint (:mod:`services.sim.mavlink_endpoint`).

Inputs are decoded pymavlink (MAVLink 2, dialect ``common``) message objects; outputs are
pymavlink message objects queued in an outbox that the caller drains with
:meth:`Px4AutopilotCore.take_outgoing` and packs/sends itself.

What is emulated, and the PX4 source each behaviour follows, is listed in the module-level
docs of each handler; the summary lives in ``Px4AutopilotCore``'s docstring.

Modules, one role each: :mod:`.core` (the class: state, public API, step loop),
:mod:`.commander` (modes, failsafe, arming, commands), :mod:`.control` (setpoints per mode),
:mod:`.mavlink_rx` / :mod:`.mavlink_tx` (incoming handlers / streams and builders),
:mod:`.params` (the parameter protocol), :mod:`.config`, :mod:`.modes`, :mod:`.geodesy`.
"""

from services.px4_modes import decode_px4_custom_mode, px4_custom_mode
from services.sim.autopilot.config import AutopilotConfig, AutopilotStatus, OffboardSetpoint
from services.sim.autopilot.core import Px4AutopilotCore
from services.sim.autopilot.geodesy import ned_to_geodetic
from services.sim.autopilot.modes import FlightMode, LandedState, OffboardLossAction
from services.sim.autopilot.params import decode_param_value, encode_param_value

__all__ = [
    "AutopilotConfig",
    "AutopilotStatus",
    "FlightMode",
    "LandedState",
    "OffboardLossAction",
    "OffboardSetpoint",
    "Px4AutopilotCore",
    "decode_param_value",
    "decode_px4_custom_mode",
    "encode_param_value",
    "ned_to_geodetic",
    "px4_custom_mode",
]
