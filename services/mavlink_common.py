"""pymavlink, set up once for every MAVLink user in ``services``: import ``mavlink2`` (the
MAVLink 2 common dialect) and ``mavutil`` from here, never from pymavlink directly.

pymavlink's ``mavutil`` chooses MAVLink 1 or 2 framing from the environment, when it is first
imported and again in every ``mavlink_connection(dialect=...)``: without ``MAVLINK20`` it
speaks MAVLink 1, which cannot carry the messages and extensions PX4 and this project use
(ODOMETRY, message ids above 255). Setting it here, before pymavlink is imported, is the one
place it is set; a value the user exported first is kept.

``mavutil`` is imported on first use (it costs about a second on a loaded 2-core host), so the
cores that only pack and parse with the dialect start fast.
"""

import os
from typing import TYPE_CHECKING, Any

os.environ.setdefault("MAVLINK20", "1")

# after the environment is set, on purpose
from pymavlink.dialects.v20 import common as mavlink2

if TYPE_CHECKING:
    from pymavlink import mavutil

__all__ = ["mavlink2", "mavutil"]


def __getattr__(name: str) -> Any:
    if name == "mavutil":
        from pymavlink import mavutil

        return mavutil
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
