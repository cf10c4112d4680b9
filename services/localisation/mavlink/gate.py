"""The jump gate: per (vehicle, message type), a fix must come after the last accepted one and
be reachable from it at ``max_speed_mps``; ``jump_confirm_count`` mutually consistent rejected
fixes re-anchor it, so one bad first fix cannot lock a vehicle out. Pure: no I/O, no clock."""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass

import numpy as np

from services.localisation.mavlink.fix import Fix, RejectedError, RejectReason, SenderTime
from services.localisation.mavlink.settings import ConverterSettings

log = logging.getLogger("safefollow.localisation.mavlink")


@dataclass
class _Gate:
    position: np.ndarray | None = None
    stamp_s: float = 0.0
    candidate: np.ndarray | None = None
    candidate_stamp_s: float = 0.0
    candidate_count: int = 0
    reset_counter: int | None = None
    sender_time: SenderTime | None = None


def _plausible(a: np.ndarray, b: np.ndarray, dt_s: float, s: ConverterSettings) -> bool:
    return float(np.linalg.norm(a - b)) <= s.max_speed_mps * dt_s + s.jump_margin_m


class JumpGates:
    """:meth:`check` a fix (raises :class:`RejectedError`), then :meth:`commit` it once the
    PoseEstimate is built; notes go to the shared ``counters``."""

    def __init__(self, settings: ConverterSettings, counters: collections.Counter[str]) -> None:
        self.settings = settings
        self.counters = counters
        self._gates: dict[tuple[str, str], _Gate] = {}

    def check(self, fix: Fix, mtype: str) -> None:
        if fix.stamp_s < 0.0 or not math.isfinite(fix.stamp_s):
            raise RejectedError(RejectReason.INVALID, f"stamp {fix.stamp_s!r}")
        gate = self._gates.setdefault((fix.vehicle, mtype), _Gate())
        if (
            fix.reset_counter is not None
            and gate.reset_counter is not None
            and fix.reset_counter != gate.reset_counter
        ):
            self.counters["odometry_resets"] += 1
            gate.position = None  # the sender's local frame jumped on purpose
            gate.candidate = None
        if gate.position is None:
            return
        if (
            fix.sender_time is not None
            and gate.sender_time is not None
            and fix.sender_time[0] == gate.sender_time[0]
        ):
            dt_s = fix.sender_time[1] - gate.sender_time[1]  # the sender's clock orders them
        else:
            dt_s = fix.stamp_s - gate.stamp_s
        if dt_s <= 0.0:
            raise RejectedError(RejectReason.OUT_OF_ORDER, f"stamp {dt_s * 1e3:+.1f} ms after last")
        s = self.settings
        if _plausible(fix.position_ned_m, gate.position, dt_s, s):
            return
        if (
            gate.candidate is not None
            and fix.stamp_s > gate.candidate_stamp_s
            and _plausible(
                fix.position_ned_m, gate.candidate, fix.stamp_s - gate.candidate_stamp_s, s
            )
        ):
            gate.candidate_count += 1
        else:
            gate.candidate_count = 1
        gate.candidate = fix.position_ned_m
        gate.candidate_stamp_s = fix.stamp_s
        if gate.candidate_count >= s.jump_confirm_count:
            self.counters["jump_reanchored"] += 1
            log.warning(
                "%s: %d consistent fixes after a jump: re-anchored",
                fix.vehicle,
                gate.candidate_count,
            )
            return
        dist = float(np.linalg.norm(fix.position_ned_m - gate.position))
        raise RejectedError(RejectReason.JUMP, f"{dist:.1f} m in {dt_s:.3f} s")

    def commit(self, fix: Fix, mtype: str) -> None:
        gate = self._gates[(fix.vehicle, mtype)]
        gate.position = fix.position_ned_m
        gate.stamp_s = fix.stamp_s
        gate.sender_time = fix.sender_time
        gate.candidate = None
        gate.candidate_count = 0
        if fix.reset_counter is not None:
            gate.reset_counter = fix.reset_counter
