"""What ``safefollow run`` watches while it flies: the target's and the follower's truth, the
bridge's phase and the autopilot's own word, filled from zenoh callbacks."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from schemas import BridgePhase, ServiceStatus, TargetState, VehicleState
from schemas.codec import PayloadError, decode
from schemas.keys import Keys


@dataclass
class LiveView:
    """What the run watches while flying (filled from zenoh callbacks)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    target_mode: str = TargetState.WAITING
    target_position: tuple[float, float, float] | None = None
    follower_position: tuple[float, float, float] | None = None
    bridge_phase: BridgePhase | None = None  # None: no bridge status heard yet
    bridge_detail: str = ""  # for people: nothing parses it
    min_distance: float = float("inf")
    first_flying_unix: float | None = None
    finished_unix: float | None = None
    statuses: dict[str, ServiceStatus] = field(default_factory=dict)
    # The autopilot's own word (bridge telemetry): armed, landed state, mode, when heard.
    follower_armed: bool | None = None
    follower_landed_state: str = "unknown"
    follower_mode: str = ""
    telemetry_mono: float = -float("inf")
    ever_armed: bool = False

    def distance(self) -> float | None:
        if self.target_position is None or self.follower_position is None:
            return None
        return float(np.linalg.norm(np.subtract(self.target_position, self.follower_position)))


def _subscribe_view(
    session: zenoh.Session, keys: Keys, follower: str, target: str, view: LiveView
) -> list[Any]:
    def on_truth(sample: zenoh.Sample) -> None:
        try:
            st = decode(sample.payload.to_bytes(), VehicleState)
        except PayloadError:
            return
        with view.lock:
            if st.vehicle == target:
                view.target_position = st.position_ned_m
                view.target_mode = st.mode or ""
                if st.mode == TargetState.FLYING and view.first_flying_unix is None:
                    view.first_flying_unix = st.stamp
                if st.mode == TargetState.FINISHED and view.finished_unix is None:
                    view.finished_unix = st.stamp
            elif st.vehicle == follower:
                view.follower_position = st.position_ned_m
            d = view.distance()
            if d is not None and view.first_flying_unix is not None:
                view.min_distance = min(view.min_distance, d)

    def on_telemetry(sample: zenoh.Sample) -> None:
        try:
            st = decode(sample.payload.to_bytes(), VehicleState)
        except PayloadError:
            return
        with view.lock:
            view.follower_armed = st.armed
            view.ever_armed = view.ever_armed or bool(st.armed)
            view.follower_landed_state = st.landed_state
            view.follower_mode = st.mode or ""
            view.telemetry_mono = time.monotonic()

    def on_status(sample: zenoh.Sample) -> None:
        try:
            st = decode(sample.payload.to_bytes(), ServiceStatus)
        except PayloadError:
            return
        with view.lock:
            view.statuses[st.service] = st
            if st.service == "mavlink-bridge":
                view.bridge_phase, view.bridge_detail = st.bridge_phase, st.detail

    return [
        session.declare_subscriber(keys.truth("*"), on_truth),
        session.declare_subscriber(keys.status("*", "*"), on_status),
        session.declare_subscriber(keys.telemetry(follower), on_telemetry),
    ]



def _bridge_phase(view: LiveView) -> BridgePhase | None:
    """The bridge's last reported phase (None: not heard). Call with the view locked."""
    return view.bridge_phase
