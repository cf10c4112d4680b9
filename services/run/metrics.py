"""Launcher-specific run metrics: how long a fault's effect lasted in a distributed run.

The metrics both the distributed run and the lock-step sweep compute (distances, violation time,
percentiles, the barrier row) are in :mod:`services.evaluation.metrics`.
"""

from __future__ import annotations

from collections.abc import Sequence

from schemas import BridgePhase

# A bridge "follow" counts as following again only if no hold shows up within this long after
# it (a status sample of the bridge can lead the autopilot's own mode change by up to ~1 s).
RESUME_STABLE_S = 1.0
# A hold that begins this long after a fault's end is not the fault's (a killed filter: brake,
# HOLD after the bridge's 1 s, a restart; the run lands only 6 s after the last fault).
HOLD_ATTRIBUTION_S = 4.0


def resume_time_s(
    start_unix: float,
    end_unix: float,
    phases: Sequence[tuple[float, BridgePhase]],
    normal_command_stamps: Sequence[float],
) -> float | None:
    """Seconds from a fault's end until normal following again, or None if it never resumed.

    ``phases``: (Unix time, BridgePhase) from the bridge's status and the autopilot's own
    mode (a failsafe is a HOLD). Only the hold episode that began with the
    fault counts: it ends at the first "follow" with no hold in the ``RESUME_STABLE_S`` after
    it. A hold after that (the landing at the end of the run) is not the fault's. Resumed =
    that follow, and a normal (unchanged/filtered) safety-filter command, both after the end.
    """
    timeline = sorted((t, ph) for t, ph in phases if t >= start_unix)
    holds = [t for t, ph in timeline if ph is BridgePhase.HOLD]
    follow_from = end_unix
    if holds and holds[0] <= end_unix + HOLD_ATTRIBUTION_S:
        last_hold = holds[0]
        follow_from = None
        for t, ph in timeline:
            if t < last_hold:
                continue
            if ph is BridgePhase.HOLD:
                last_hold = t
            elif ph is BridgePhase.FOLLOW and not any(t < h <= t + RESUME_STABLE_S for h in holds):
                follow_from = max(t, end_unix)
                break
        if follow_from is None:
            return None
    normal = [t for t in normal_command_stamps if t >= follow_from]
    if not normal:
        return None
    return max(0.0, min(normal) - end_unix)
