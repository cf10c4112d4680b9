"""The scenarios' names and geometry: where the target and the follower start (NED, metres).

Altitude 10 m (z = -10); the follower starts at (0, 0, -10) and the target 5 m north of it at
(5, 0, -10), or farther apart when the follow law's stand-off asks for it.
"""

from __future__ import annotations

import math

import numpy as np

from schemas.models import Scenario

SCENARIOS: tuple[Scenario, ...] = tuple(Scenario)  # the names, in order, for choices

ALTITUDE_M = 10.0
FOLLOWER_START_NED_M = (0.0, 0.0, -ALTITUDE_M)
TARGET_START_NED_M = (5.0, 0.0, -ALTITUDE_M)

START_DISTANCE_M = TARGET_START_NED_M[0] - FOLLOWER_START_NED_M[0]


def start_distance_m(stand_off_m: float | None = None) -> float:
    """How far south of the target's start the follower starts: the scenarios' 5 m, or the
    follow law's stand-off when that is larger (a d_min of 6 m cannot start 5 m apart)."""
    return START_DISTANCE_M if stand_off_m is None else max(START_DISTANCE_M, stand_off_m)


def initial_follower_position_ned_m(
    name: str, start_distance: float | None = None
) -> np.ndarray:
    """Where the follower starts following from: ``start_distance`` (default 5 m) south of the
    target's start, same altitude.

    For ``replay`` from a file the recording is expected in the same frame (target starting
    near (5, 0, -10)).
    """
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")
    d = START_DISTANCE_M if start_distance is None else float(start_distance)
    if not (math.isfinite(d) and d > 0.0):
        raise ValueError(f"start distance must be > 0 m, got {start_distance!r}")
    return np.array(TARGET_START_NED_M) - np.array([d, 0.0, 0.0])
