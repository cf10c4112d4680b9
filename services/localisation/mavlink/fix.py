"""What one MAVLink message becomes before it is a PoseEstimate, and why it may be refused."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any

import numpy as np

SenderTime = tuple[tuple[Any, ...], float]
"""(clock epoch: sender, domain and reset count; the sender's time of the fix in s)."""


class RejectReason(enum.StrEnum):
    UNMAPPED_SYSID = "unmapped_sysid"
    UNMAPPED_ICAO = "unmapped_icao"
    NOT_FINITE = "not_finite"  # NaN/inf in a field the position needs
    UNKNOWN_SENTINEL = "unknown_sentinel"  # INT32_MAX "unknown" values
    OUT_OF_RANGE = "out_of_range"  # |lat| > 90, |lon| > 180
    NO_FIX = "no_fix"  # lat = lon = 0 (what autopilots send without a fix)
    MISSING_FIELDS = "missing_fields"  # ADSB flags: coordinates or altitude not valid
    UNSUPPORTED_FRAME = "unsupported_frame"  # ODOMETRY frame_id other than LOCAL_NED/FRD
    ESTIMATOR_FAILED = "estimator_failed"  # ODOMETRY quality == -1
    TOO_FAR = "too_far"  # farther from the origin than max_distance_from_origin_m
    OUT_OF_ORDER = "out_of_order"  # stamp not after the last accepted one of that stream
    JUMP = "jump"  # faster than max_speed_mps since the last accepted fix
    INVALID = "invalid"  # the PoseEstimate would not validate (last safety net)


class RejectedError(Exception):
    def __init__(self, reason: RejectReason, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


@dataclass
class Fix:
    """One position in our NED frame, with its covariance, velocity and stamp (Unix s)."""

    vehicle: str
    position_ned_m: np.ndarray
    covariance: tuple[float, ...]
    velocity_ned_mps: np.ndarray | None
    stamp_s: float
    reset_counter: int | None = None  # ODOMETRY: the sender's estimator reset counter
    bias_covariance: tuple[float, ...] | None = None  # the slowly varying part of covariance
    sender_time: SenderTime | None = None  # to order fixes on the sender's own clock
