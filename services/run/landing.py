"""However a run ends, leave the vehicle landing or landed (:class:`LandOnExit`).

It asks the bridge to land (or, with the bridge dead, sends MAV_CMD_NAV_LAND to the autopilot
itself), waits for landed and disarmed within ``LAND_DEADLINE_S`` and records which
:class:`LandingOutcome` it got.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from enum import StrEnum
from typing import Any

import zenoh

from schemas import BridgePhase, OperatorRequest, encode, encoding_for
from schemas.keys import Keys
from services.px4_modes import decode_px4_custom_mode
from services.run.launcher import Launcher
from services.run.live import LiveView, _bridge_phase
from services.runtime.auth import CommandSigner

# Landing from the 10 m follow altitude at PX4's MPC_LAND_SPEED (0.7 m/s) takes ~15 s, then
# COM_DISARM_LAND 2 s; the rest is margin for a loaded 2-core machine.
LAND_DEADLINE_S = 45.0
# The bridge had this long to start landing before the run talks to the autopilot itself.
BRIDGE_LAND_GRACE_S = 5.0
# A bridge without a process this long is dead, not restarting (launcher back-off 0.5 s).
BRIDGE_DEAD_S = 2.0
# Resend the land request this often while the bridge has not acted on it (lost sample).
LAND_REQUEST_EVERY_S = 2.0
# An autopilot silent this long on a direct link is not there.
DIRECT_HEARTBEAT_S = 3.0
MAV_CMD_NAV_LAND = 21
LANDED_ON_GROUND = 1


def request_land(
    session: zenoh.Session, keys: Keys, signer: CommandSigner | None, requested_by: str
) -> None:
    """Ask the follower's bridge to land (signed when a command key is in use)."""
    request = encode(OperatorRequest(stamp=time.time(), follower="follower", action="land",
                                     requested_by=requested_by))
    session.put(keys.operator("follower"), request, encoding=encoding_for(OperatorRequest),
                attachment=signer.tag(OperatorRequest.schema_id(), request) if signer else None)


class LandingOutcome(StrEnum):
    LANDED = "landed"  # on the ground and disarmed, confirmed by the autopilot
    LANDING = "landing"  # the autopilot is landing (AUTO.LAND) at the deadline
    NOT_FLYING = "not_flying"  # disarmed on the ground: it never took off, or landed itself
    UNCONFIRMED = "unconfirmed"  # landing was asked for; nothing confirmed it
    SKIPPED = "skipped"  # --no-land on a successful run: left as it was, as asked


def _landed(view: LiveView, fresh_s: float = 2.0) -> bool | None:
    """True: disarmed on the ground (bridge LANDED, or fresh telemetry says so); None:
    unknown. Call with the view locked."""
    if _bridge_phase(view) is BridgePhase.LANDED:
        return True
    if time.monotonic() - view.telemetry_mono > fresh_s or view.follower_armed is None:
        return None
    return not view.follower_armed and view.follower_landed_state in ("on_ground", "unknown")


def take_over_bridge(launcher: Launcher, name: str = "mavlink-bridge") -> None:
    """Stop the bridge for good (no restart) so the run may use its MAVLink address."""
    for _ in range(2):  # twice: a restart may have been in its back-off the first time
        run = launcher.running.pop(name, None)
        if run is not None and run.proc.poll() is None:
            os.kill(run.proc.pid, signal.SIGCONT)  # a frozen process cannot die cleanly
            run.proc.kill()
            run.proc.wait(5)
            launcher.event(f"{name} killed: the run lands the vehicle itself")
        time.sleep(1.0)


class DirectLander:
    """MAV_CMD_NAV_LAND straight to the autopilot when the bridge is dead (the run binds the
    bridge's own MAVLink address, free once the bridge is gone)."""

    def __init__(self, url: str) -> None:
        from services.mavlink_common import mavutil

        self.mavlink = mavutil.mavlink
        self.conn = mavutil.mavlink_connection(
            url, source_system=1, source_component=191, dialect="common", robust_parsing=True
        )
        self.armed: bool | None = None
        self.landed_state = 0
        self.mode = (0, 0)
        self.heard_mono = -float("inf")
        self.sysid = 0

    def poll(self, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while (left := end - time.monotonic()) > 0:
            msg = self.conn.recv_match(blocking=True, timeout=min(left, 0.1))
            if msg is None:
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT" and msg.autopilot == self.mavlink.MAV_AUTOPILOT_PX4:
                self.sysid = msg.get_srcSystem()
                self.armed = bool(msg.base_mode & self.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self.mode = decode_px4_custom_mode(msg.custom_mode)
                self.heard_mono = time.monotonic()
            elif kind == "EXTENDED_SYS_STATE":
                self.landed_state = int(msg.landed_state)

    def alive(self) -> bool:
        return time.monotonic() - self.heard_mono < DIRECT_HEARTBEAT_S

    def landing(self) -> bool:
        return self.mode == (4, 6)  # AUTO.LAND

    def land(self) -> None:
        self.conn.mav.command_long_send(self.sysid or 1, 1, MAV_CMD_NAV_LAND, 0, 0, 0, 0,
                                        float("nan"), float("nan"), float("nan"), float("nan"))

    def close(self) -> None:
        self.conn.close()


class LandOnExit:
    """Context manager: however the block ends, leave the vehicle landing or landed and say
    which (``report``). Exceptions are not swallowed."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        signer: CommandSigner | None,
        view: LiveView,
        requested_by: str,
        *,
        skip_if_ok: bool = False,
        autopilot_url: str | None = None,
        bridge_running: Callable[[], bool] = lambda: True,
        take_over: Callable[[], None] | None = None,
        before: Callable[[], None] | None = None,
        abort: threading.Event | None = None,
        deadline_s: float = LAND_DEADLINE_S,
    ) -> None:
        self.session, self.keys, self.signer, self.view = session, keys, signer, view
        self.requested_by = requested_by
        self.skip_if_ok = skip_if_ok
        self.autopilot_url = autopilot_url
        self.bridge_running = bridge_running
        self.take_over = take_over
        self.before = before
        self.abort = abort or threading.Event()
        self.deadline_s = deadline_s
        self.outcome: LandingOutcome | None = None
        self.via: str | None = None
        self.detail = ""
        self.seconds = 0.0
        self.error: str | None = None  # set by the block when the run failed

    def __enter__(self) -> LandOnExit:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 _tb: object) -> bool:
        if exc is not None and self.error is None:
            self.error = f"{exc_type.__name__ if exc_type else 'error'}: {exc}"
        if self.before is not None:
            try:
                self.before()
            except Exception as before_exc:  # never skip the landing for it
                self.detail = f"before landing: {before_exc!r}; "
        t0 = time.monotonic()
        try:
            if self.skip_if_ok and self.error is None:
                self.outcome = LandingOutcome.SKIPPED
            else:
                self.outcome = self._land()
        except Exception as land_exc:
            self.outcome = LandingOutcome.UNCONFIRMED
            self.detail += f"landing failed: {land_exc!r}"
        self.seconds = time.monotonic() - t0
        if not self.abort.is_set():
            print(f"\nsafefollow run: vehicle {self.outcome.value}"
                  f"{f' (via {self.via})' if self.via else ''} {self.detail}".rstrip(),
                  file=sys.stderr)
        return False

    def report(self) -> dict[str, Any]:
        return {
            "outcome": self.outcome.value if self.outcome else None,
            "via": self.via,
            "seconds": round(self.seconds, 2),
            "detail": self.detail.strip(),
        }

    def _land(self) -> LandingOutcome:
        t0 = time.monotonic()
        deadline = t0 + self.deadline_s
        asked = -float("inf")
        dead_since: float | None = None
        while time.monotonic() < deadline and not self.abort.is_set():
            now = time.monotonic()
            with self.view.lock:
                landed, phase = _landed(self.view), _bridge_phase(self.view)
                ever_armed = self.view.ever_armed
            if landed:
                self.via = self.via or "bridge"
                return LandingOutcome.LANDED if ever_armed else LandingOutcome.NOT_FLYING
            if self.bridge_running():
                dead_since = None
            elif dead_since is None:
                dead_since = now
            bridge_dead = dead_since is not None and now - dead_since > BRIDGE_DEAD_S
            stuck = (
                phase not in (BridgePhase.LANDING, BridgePhase.LANDED)
                and now - t0 > BRIDGE_LAND_GRACE_S
            )
            if (bridge_dead or stuck) and self.take_over is not None:
                self.detail += "bridge dead; " if bridge_dead else f"bridge stuck in {phase}; "
                self.take_over()
                return self._land_direct(deadline)
            if phase not in ("landing", "landed") and now - asked >= LAND_REQUEST_EVERY_S:
                request_land(self.session, self.keys, self.signer, self.requested_by)
                asked = now
                self.via = "bridge"
            time.sleep(0.1)
        with self.view.lock:
            mode, landed = self.view.follower_mode, _landed(self.view)
        if landed:
            return LandingOutcome.LANDED
        self.detail += "abandoned by a signal; " if self.abort.is_set() else "deadline passed; "
        if mode in ("AUTO.LAND", "LAND"):
            return LandingOutcome.LANDING
        return LandingOutcome.UNCONFIRMED

    def _land_direct(self, deadline: float) -> LandingOutcome:
        """The bridge is gone: talk to the autopilot on the bridge's own address."""
        self.via = "mavlink"
        if self.autopilot_url is None:
            self.detail += "bridge dead and no autopilot address; "
            return LandingOutcome.UNCONFIRMED
        lander = DirectLander(self.autopilot_url)
        try:
            lander.poll(DIRECT_HEARTBEAT_S)
            if not lander.alive():
                self.detail += "bridge dead and the autopilot silent; "
                return LandingOutcome.UNCONFIRMED
            if not lander.armed:
                return LandingOutcome.NOT_FLYING
            while time.monotonic() < deadline and not self.abort.is_set():
                if not lander.armed and lander.landed_state == LANDED_ON_GROUND:
                    return LandingOutcome.LANDED
                if not lander.landing():
                    lander.land()
                lander.poll(0.5)
            if not lander.armed:
                return LandingOutcome.LANDED
            return LandingOutcome.LANDING if lander.landing() else LandingOutcome.UNCONFIRMED
        finally:
            lander.close()


def land_and_wait(
    session: zenoh.Session,
    keys: Keys,
    signer: CommandSigner | None,
    view: LiveView,
    stop: threading.Event,
    requested_by: str,
) -> bool:
    """Ask the bridge to land; True once it reports landed (within LAND_DEADLINE_S)."""
    lander = LandOnExit(session, keys, signer, view, requested_by)
    with lander:
        pass
    return lander.outcome in (LandingOutcome.LANDED, LandingOutcome.NOT_FLYING)
