"""Target-only mode: the follower's true state from an external autopilot (real PX4 SITL or
hardware), read on its own thread from HIL_STATE_QUATERNION or, failing that, its telemetry."""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pymap3d

from schemas import StateSource, VehicleState
from schemas.models import GeoOrigin
from services.runtime import Mailbox
from services.sim.core import FollowerReading, SimConfig

log = logging.getLogger("safefollow.sim")


class ExternalFollower:
    """Target-only mode: the follower is flown by an external autopilot.

    Its true state comes from HIL_STATE_QUATERNION on ``follower_state`` when present (PX4's
    SIH sends it on UDP 19410), converted to NED against the autopilot's own local-frame
    origin (``origin``, from the bridge); until that origin is known, and without HIL state,
    from the autopilot's own telemetry on zenoh, marked ``source=autopilot`` so nobody
    mistakes it for ground truth.
    """

    def __init__(
        self,
        cfg: SimConfig,
        telemetry: Mailbox[VehicleState],
        origin: Mailbox[GeoOrigin],
    ) -> None:
        from services.mavlink_common import mavutil

        self._cfg = cfg
        self._telemetry = telemetry
        self._origin = origin
        self._conn = mavutil.mavlink_connection(cfg.follower_state, robust_parsing=True)
        self._lock = threading.Lock()
        self._hil: tuple[float, np.ndarray, np.ndarray, np.ndarray, tuple[float, ...]] | None = None
        self.counters = {"hil.rx": 0, "hil.without_origin": 0, "hil.bad": 0, "origin.changes": 0}
        self._origin_used: tuple[float, float, float] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name="hil-state", daemon=True)
        self._thread.start()

    def origin(self) -> tuple[float, float, float] | None:
        o = self._origin.get()
        if o is None or o.vehicle != self._cfg.follower:
            return None
        return (o.latitude_deg, o.longitude_deg, o.altitude_amsl_m)

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._conn.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=0.1)
                if msg is None:
                    continue
                self.counters["hil.rx"] += 1
                origin = self.origin()
                if origin is None:
                    self.counters["hil.without_origin"] += 1
                    continue
                if origin != self._origin_used:
                    log.info("follower truth converted against the autopilot's origin %s", origin)
                    self.counters["origin.changes"] += 1
                    self._origin_used = origin
                n, e, d = pymap3d.geodetic2ned(
                    msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0, *origin
                )
                w, x, y, z = msg.attitude_quaternion
                rpy = (
                    math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                    math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
                    math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)),
                )
                g = 9.80665 / 1000.0
                values = (
                    np.array([n, e, d]),
                    np.array([msg.vx, msg.vy, msg.vz]) / 100.0,
                    np.array([msg.xacc, msg.yacc, msg.zacc]) * g,
                )
                if all(np.all(np.isfinite(v)) for v in values):
                    with self._lock:
                        self._hil = (time.monotonic(), *values, rpy)
                else:
                    self.counters["hil.bad"] += 1
            except Exception as exc:  # a bad datagram must not end the world
                self.counters["hil.bad"] += 1
                log.warning("bad HIL state: %r", exc)

    def read(self) -> FollowerReading | None:
        tel, arrival = self._telemetry.get_with_arrival()
        if tel is not None and time.monotonic() - arrival > self._cfg.telemetry_fresh_s:
            estimate = None
        else:
            estimate = -float(tel.position_ned_m[2]) if tel is not None else None
        armed = bool(tel.armed) if tel is not None else False
        mode = (tel.mode or "unknown") if tel is not None else "unknown"
        landed = tel.landed_state != "in_air" if tel is not None else True
        with self._lock:
            hil = self._hil
        if hil is not None and time.monotonic() - hil[0] < 0.5:
            _t, p, v, a, rpy = hil
            return FollowerReading(
                p, v, a, rpy, armed, mode, mode == "OFFBOARD", landed, StateSource.SIM, estimate
            )
        if tel is None:
            return None
        return FollowerReading(
            np.asarray(tel.position_ned_m),
            np.asarray(tel.velocity_ned_mps),
            np.zeros(3),
            tel.attitude_rpy_rad,
            armed,
            mode,
            mode == "OFFBOARD",
            landed,
            StateSource.AUTOPILOT,
            estimate,
        )

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self._conn.close()
