"""``safefollow run`` and ``safefollow up``.

``run`` launches the stack from ``deploy/compose.yaml`` as local processes (its own zenoh router
and MAVLink ports, so runs do not collide), records every message under the prefix to MCAP,
waits while the bridge arms, takes off and follows and the target flies its trajectory, asks
the bridge to land, tears down, then computes ``metrics.json`` from the recording (truth, never
a service's claim) and writes the report (PNGs + HTML).

Every way a run ends — success, a failed bridge, a timeout, Ctrl-C/SIGTERM, an exception, a
dead bridge — goes through :class:`LandOnExit`: it asks the bridge to land (or, with the bridge
dead, sends MAV_CMD_NAV_LAND to the autopilot itself), waits for landed and disarmed within
``LAND_DEADLINE_S`` and records which :class:`LandingOutcome` it got in ``metrics.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from schemas import (
    BridgePhase,
    FilterMode,
    FilterParameters,
    OperatorRequest,
    SafeCommand,
    ServiceStatus,
    TargetState,
    TrackState,
    VehicleState,
    encode,
    encoding_for,
)
from schemas.codec import PayloadError, decode
from schemas.keys import Keys
from services.evaluation.bounds import TargetBounds, check_target_bounds
from services.evaluation.closeness import closeness_metrics, smoothness_metrics
from services.evaluation.metrics import (
    barrier_row_violation,
    distance_metrics,
    distance_series,
    interpolate_positions,
    percentiles,
    summarise,
)
from services.px4_modes import decode_px4_custom_mode
from services.run.faults import FaultContext, FaultScheduler, FaultSpec, FaultSpecError
from services.run.launcher import DEFAULT_COMPOSE, Launcher, load_stack, stack_environment
from services.run.metrics import resume_time_s
from services.run.recorder import McapRecorder, read_recording
from services.run.report import (
    RunSeries,
    fault_events,
    source_switch_events,
)
from services.run.report_html import write_html
from services.run.report_plots import make_plots
from services.runtime.args import _Parser
from services.runtime.auth import CommandSigner, load_key, write_key
from services.runtime.config import ConfigError, ZenohSettings, load_config
from services.runtime.service import build_zenoh_config
from services.safety_filter.config import (
    FilterConfig,
    add_safety_arguments,
    safety_compose_variables,
    safety_overrides,
)
from services.safety_filter.node import CommandReplay, computed_by_core
from services.safety_filter.service import SafetyFilterServiceConfig
from services.sim.trajectories import read_track_csv, start_distance_m
from services.tracker.nominal import NominalConfig
from services.view.core import ViewConfig

SCENARIOS = ("forward", "backward", "turns", "erratic", "replay")
SOURCES = ("gps", "mocap", "uips")
# A filter process starts its SafeCommand seq at 1: a lower seq than the last is a restart when
# small, else an old command replayed onto the key (a fault, an attack).
RESTART_SEQ = 25
# The robust replay (CommandReplay) starts each command from the escape the live core
# certified it with (SafeCommand.backup_escape_ned), so a command the core computed comes back
# unchanged; what can still move it a little is what the replay does not rebuild (target
# bounds the live node widened, limits read from the autopilot mid-flight). Beyond this it
# counts as a violation; every move counts in ``robust_replay_moved``.
ROBUST_REPLAY_TOL_MPS = 0.5
# How long after the trajectory ends the follower keeps being scored (it settles behind it).
SETTLE_S = 2.0
# After the last fault ends, keep flying this long so recovery can be measured.
FAULT_RECOVERY_S = 6.0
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


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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


def _bridge_phase(view: LiveView) -> BridgePhase | None:
    """The bridge's last reported phase (None: not heard). Call with the view locked."""
    return view.bridge_phase


def fly(args: argparse.Namespace, out_dir: Path) -> dict[str, Any]:
    """Launch, fly, record, tear down. Returns run facts for the metrics."""
    zenoh_port = free_port()
    bridge_port = free_port(socket.SOCK_DGRAM)
    sim_port = free_port(socket.SOCK_DGRAM)
    prefix = args.prefix
    env = {
        **stack_variables(args),
        "SOURCE": args.source,
        "SEED": str(args.seed),
        "LAW": args.law,
        "ZENOH_PORT": str(zenoh_port),
        "MAVLINK_PORT": str(bridge_port),
        "MAVLINK_SIM_PORT": str(sim_port),
        "PREFIX": prefix,
        "FILTER_RATE": str(args.filter_rate) if args.filter_rate is not None else "",
        "AUTOPILOT": args.autopilot or f"udpin:0.0.0.0:{bridge_port}",
        "FOLLOWER_AUTOPILOT": "external" if args.autopilot else "internal",
        "FOLLOWER_STATE": args.autopilot_state,
    }
    # A fresh command key per run, outside the repository: only the filter's commands steer.
    key_file = out_dir / "keys" / "command.key"
    if not key_file.exists():
        write_key(key_file)
    signer = CommandSigner(load_key(key_file))
    specs = load_stack(Path(args.compose), stack_environment(env))
    only = {
        "router",
        "sim",
        f"localisation-{args.source}",
        "tracker",
        "safety-filter",
        "mavlink-bridge",
        "view",  # only with COMPOSE_PROFILES=view (off by default): Foxglove while it flies
    }
    log_file = (out_dir / "services.log").open("w")
    sink = sys.stderr if args.verbose else log_file
    launcher = Launcher(
        specs,
        zenoh_endpoint=f"tcp/127.0.0.1:{zenoh_port}",
        prefix=prefix,
        log_sink=sink,
        log_dir=out_dir / "logs",
        only=only,
        extra_env={"SAFEFOLLOW__RUNTIME__COMMAND_KEY_FILE": str(key_file.resolve())},
    )
    keys = Keys(prefix)
    view = LiveView()
    facts: dict[str, Any] = {
        "ports": {"zenoh": zenoh_port, "mavlink_bridge": bridge_port, "mavlink_sim": sim_port}
    }
    stop = threading.Event()
    abort = threading.Event()  # a second signal: stop waiting for the landing too

    def on_signal(*_: object) -> None:
        (abort if stop.is_set() else stop).set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    session = zenoh.open(
        build_zenoh_config(ZenohSettings(connect=(f"tcp/127.0.0.1:{zenoh_port}",)))
    )
    recorder = None
    subs: list[Any] = []
    scheduler = FaultScheduler(FaultContext(session, keys, [], launcher.signal), [])
    t_start = time.monotonic()
    facts["start_unix"] = time.time()
    closed: list[bool] = []

    def close_faults() -> None:
        if not closed:
            closed.append(True)
            scheduler.close()
            facts["faults"] = scheduler.summary()

    landing = LandOnExit(
        session,
        keys,
        signer,
        view,
        "safefollow run",
        skip_if_ok=not args.land,
        autopilot_url=env["AUTOPILOT"],
        bridge_running=lambda: launcher.pid("mavlink-bridge") is not None,
        take_over=lambda: take_over_bridge(launcher),
        before=close_faults,
        abort=abort,
    )
    try:
        with landing:
            subs = _subscribe_view(session, keys, "follower", "target", view)
            launcher.start()
            recorder = McapRecorder(
                out_dir / "recording.mcap", session, keys.everything(),
                ViewConfig(prefix=prefix, d_min_m=args.filter.d_min_m),
            )
            services = [s.alive_name for s in launcher.specs if s.alive_name]
            scheduler = FaultScheduler(
                FaultContext(session, keys, services, launcher.signal), args.faults
            )
            deadline = t_start + args.timeout
            last_print = 0.0
            while not stop.is_set():
                now = time.monotonic()
                with view.lock:
                    finished_at = view.finished_unix
                    phase, mode, d, dmin = (
                        _bridge_phase(view),
                        view.target_mode,
                        view.distance(),
                        view.min_distance,
                    )
                if now - last_print >= 1.0 and not args.quiet:
                    last_print = now
                    dist = f"{d:5.2f} m" if d is not None else "  -   "
                    mins = f"{dmin:5.2f} m" if np.isfinite(dmin) else "  -  "
                    with view.lock:
                        why = view.bridge_detail[:70]
                    waiting = phase in (BridgePhase.PRESTREAM, BridgePhase.ARMING)
                    extra = f" {why}" if waiting else ""
                    print(
                        f"\r[{now - t_start:5.1f} s] bridge={phase or '?':<10} target={mode:<9} "
                        f"distance={dist} min={mins}{extra}\x1b[K",
                        end="",
                        file=sys.stderr,
                        flush=True,
                    )
                with view.lock:
                    flying_since = view.first_flying_unix
                if flying_since is not None:
                    scheduler.start(now - (time.time() - flying_since))
                faults_done = flying_since is None or (
                    time.time() > flying_since + scheduler.last_end_s() + FAULT_RECOVERY_S
                    if args.faults
                    else True
                )
                if finished_at is not None and time.time() > finished_at + SETTLE_S and faults_done:
                    break
                if phase is BridgePhase.FAILED:
                    facts["error"] = f"bridge failed: {view.bridge_detail}"
                    break
                if now > deadline:
                    facts["error"] = (
                        f"timed out after {args.timeout} s (bridge {phase or '?'}, target {mode})"
                    )
                    break
                stop.wait(0.1)
            if stop.is_set() and "error" not in facts:
                facts["error"] = "interrupted by a signal"
            facts["follow_end_unix"] = time.time()
            landing.error = facts.get("error")
        facts.setdefault("follow_end_unix", time.time())
        facts["landing"] = landing.report()
        facts["landed"] = landing.outcome in (LandingOutcome.LANDED, LandingOutcome.NOT_FLYING)
        with view.lock:
            facts["statuses"] = {k: v.model_dump(mode="json") for k, v in view.statuses.items()}
            facts["first_flying_unix"] = view.first_flying_unix
            facts["finished_unix"] = view.finished_unix
    finally:
        if not args.quiet:
            print(file=sys.stderr)
        for sub in subs:
            sub.undeclare()
        if recorder is not None:
            recorder.close()
            facts["recorded"] = dict(recorder.counts)
        facts["exit_codes"] = launcher.stop()
        facts["launcher_events"] = launcher.events
        session.close()
        log_file.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    facts["wall_s"] = time.monotonic() - t_start
    return facts


def analyse(out_dir: Path, args: argparse.Namespace, facts: dict[str, Any]) -> dict[str, Any]:
    """metrics.json and the report from the recording."""
    keys = Keys(args.prefix)
    truth: dict[str, list[VehicleState]] = {"follower": [], "target": []}
    tracks: dict[int, TrackState] = {}
    telemetry: dict[int, VehicleState] = {}
    commands: list[SafeCommand] = []
    bridge_phases: list[tuple[float, BridgePhase]] = []
    stale_by_instance: dict[str, int] = {}
    reported: FilterParameters | None = None
    for rec in read_recording(out_dir / "recording.mcap"):
        m = rec.message
        if isinstance(m, ServiceStatus) and m.filter_parameters is not None:
            reported = m.filter_parameters  # the last report: what the filter used
        if isinstance(m, ServiceStatus) and m.service == "mavlink-bridge":
            if m.bridge_phase is not None:
                bridge_phases.append((m.stamp, m.bridge_phase))
            stale_by_instance[m.instance] = max(
                stale_by_instance.get(m.instance, 0), m.counters.get("forwarded_stale_input", 0)
            )
        if isinstance(m, VehicleState) and rec.key == keys.truth(m.vehicle):
            truth.setdefault(m.vehicle, []).append(m)
        elif isinstance(m, VehicleState) and rec.key == keys.telemetry("follower"):
            telemetry[m.seq] = m
        elif isinstance(m, TrackState):
            tracks[m.seq] = m
        elif isinstance(m, SafeCommand):
            commands.append(m)
    t0 = facts.get("first_flying_unix")
    t1 = facts.get("follow_end_unix", float("inf"))
    if t0 is None:
        t0 = truth["target"][0].stamp if truth["target"] else 0.0

    def arrays(states: list[VehicleState]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sel = [s for s in states if t0 <= s.stamp <= t1]
        if not sel:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        return (
            np.array([s.stamp for s in sel]) - t0,
            np.array([s.position_ned_m for s in sel]),
            np.array([s.velocity_ned_mps for s in sel]),
        )

    tf, pf, vf = arrays(truth["follower"])
    tt, pt, vt = arrays(truth["target"])
    # Scored and checked with the parameters the filter reported it used, never the CLI's.
    # ``args.filter``: what the command asked for (resolve_stack_arguments), when it knows.
    expected: FilterConfig | None = getattr(args, "filter", None)
    base = expected if expected is not None else FilterConfig()
    if reported is None:
        facts.setdefault("error", "the safety filter reported no parameters")
    elif expected is not None and (reported.mode, reported.d_min_m, reported.alpha_per_s) != (
        expected.mode, expected.d_min_m, expected.alpha_per_s
    ):
        facts.setdefault(
            "error",
            f"the filter used mode={reported.mode} d_min={reported.d_min_m} "
            f"alpha={reported.alpha_per_s}, not the requested mode={expected.mode} "
            f"d_min={expected.d_min_m} alpha={expected.alpha_per_s}",
        )
    d_min = reported.d_min_m if reported is not None else float("nan")
    series = distance_series(tf, pf, tt, pt) if tf.size and tt.size else None
    dm = (
        distance_metrics(series, d_min)
        if series is not None
        else distance_metrics(
            distance_series(np.zeros(0), np.zeros((0, 3)), np.zeros(1), np.zeros((1, 3))),
            d_min,
        )
    )
    in_window = [s for s in truth["target"] if t0 <= s.stamp <= t1]
    bounds = check_target_bounds(
        np.array([s.stamp for s in in_window]),
        np.array([s.velocity_ned_mps for s in in_window]).reshape(-1, 3),
        np.array([s.acceleration_ned_mps2 for s in in_window]).reshape(-1, 3),
        TargetBounds(
            base.v_target_max_mps if reported is None else reported.v_target_max_mps,
            base.a_target_max_mps2 if reported is None else reported.a_target_max_mps2,
            base.j_target_max_mps3 if reported is None else reported.j_target_max_mps3,
        ),
    )

    scored = [c for c in commands if t0 <= c.stamp <= t1]
    active = [c.status.value != "unchanged" for c in scored]
    solve = [c.solve_time_us for c in scored if c.solve_time_us > 0]
    # The barrier rows of the mode the filter reported, checked from the recorded inputs:
    # paper/aware derived independently of the filter; robust by replaying the recorded
    # commands through a fresh core on the recorded inputs (services/safety_filter/node.py).
    row_config = (
        base.model_copy(update=reported.model_dump(include=set(FilterConfig.model_fields)))
        if reported is not None
        else None
    )
    checked = violated = 0
    worst = -float("inf")
    replay = CommandReplay(row_config) if row_config is not None else None
    last_seq = -1
    moved = unverifiable = 0
    # The robust replay needs every command the core computed, in order (its memory is the
    # commands in flight through the dead time). After one the recording lacks (a seq gap,
    # or a command whose track or telemetry was not recorded), the replay starts afresh and
    # the next dead time's worth of commands cannot be judged: counted, not checked.
    memory_n = (
        max(1, round(row_config.dead_time_s / row_config.tick_s)) if row_config is not None else 0
    )
    unverified_until_seq = -1
    for c in commands:
        if c.seq <= last_seq:
            if c.seq > RESTART_SEQ:
                continue  # an old command again (a replay attack, a duplicate): not computed now
            if row_config is not None:  # a restarted filter: a fresh core
                replay = CommandReplay(row_config)
        missed = 0 <= last_seq < c.seq - 1
        last_seq = c.seq
        tr, st = tracks.get(c.track_seq or -1), telemetry.get(c.state_seq or -1)
        if row_config is not None and (missed or tr is None or st is None):
            replay = CommandReplay(row_config)
            unverified_until_seq = c.seq + memory_n
        if tr is None or st is None or row_config is None or replay is None:
            continue
        if row_config.mode is FilterMode.ROBUST:
            if not computed_by_core(c.solver_status):
                continue  # the node's own brake: the core did not run
            # every command the core computed goes through the replay, in order (its history)
            v = replay.check(c.stamp, tr, st, c.velocity_ned_mps, c.backup_escape_ned)
        else:
            v = barrier_row_violation(
                np.array(st.position_ned_m),
                np.array(tr.position_ned_m),
                np.array(tr.velocity_ned_mps),
                np.array(c.velocity_ned_mps),
                row_config.alpha_per_s,
                row_config.d_min_m,
                row_config.mode.value,
            )
        if not (t0 <= c.stamp <= t1) or c.status.value not in ("unchanged", "filtered"):
            continue
        robust = row_config.mode is FilterMode.ROBUST
        if robust and c.seq <= unverified_until_seq:
            unverifiable += 1
            continue
        checked += 1
        worst = max(worst, v)
        violated += v > (ROBUST_REPLAY_TOL_MPS if robust else 1e-4)
        moved += robust and v > 1e-4
    gaps = np.diff([c.stamp for c in commands]) if len(commands) > 1 else np.zeros(0)
    bridge = facts.get("statuses", {}).get("mavlink-bridge", {}).get("counters", {})

    def ms(name: str) -> float | None:
        v = bridge.get(f"e2e_latency_{name}_us")
        return None if v is None else v / 1000.0

    stale_forwarded = sum(stale_by_instance.values())
    statuses: dict[str, int] = {}
    for c in scored:
        statuses[c.status.value] = statuses.get(c.status.value, 0) + 1
    stand_off_m = NominalConfig(
        d_min_m=d_min if math.isfinite(d_min) else args.filter.d_min_m,
        d_follow_m=getattr(args, "stand_off", None),  # the container recorder sets none
    ).stand_off_m
    close = (
        closeness_metrics(series.t_s, series.distance_m, stand_off_m, d_min)
        if series is not None
        else closeness_metrics(np.zeros(0), np.zeros(0), stand_off_m, d_min)
    )
    smooth = smoothness_metrics(
        tf, vf, pf,
        interpolate_positions(tf, tt, pt) if tt.size else pf,
        np.array([c.stamp for c in scored]),
        np.array([c.velocity_ned_mps for c in scored]).reshape(-1, 3),
        np.array(active, dtype=bool),
    )
    metrics = {
        **dm,
        **bounds,
        "closeness": close,
        "smoothness": smooth,
        "filter_target_out_of_bounds_ticks": (
            reported.out_of_bounds_ticks if reported is not None else None
        ),
        "response_time_s": (ms("p50") or float("nan")) / 1000.0,
        "filter_active_fraction": float(np.mean(active)) if active else float("nan"),
        "qp_solve_us": {k: v for k, v in percentiles(solve).items() if k in ("p50", "p99")},
        "e2e_latency_ms": {"p50": ms("p50"), "p99": ms("p99"), "max": ms("max")},
        "commands": {
            "published": len(scored),
            "by_status": statuses,
            "barrier_rows_checked": checked,
            "barrier_row_violations": int(violated),
            "barrier_rows_unverifiable": unverifiable,
            "worst_row_violation_mps": worst if checked else None,
            "robust_replay_moved": moved,
            "safe_command_max_gap_ms": float(gaps.max() * 1000) if gaps.size else None,
            "setpoint_max_gap_ms": bridge.get("setpoint_max_gap_ms"),
            "stale_blocked_at_bridge": bridge.get("bridge.cmd.stale_blocked"),
            "forwarded_with_stale_inputs": stale_forwarded,
            "barrier_rows_mode": row_config.mode.value if row_config is not None else None,
        },
        "run": {
            k: facts.get(k)
            for k in ("wall_s", "landed", "landing", "error", "recorded", "exit_codes", "ports")
        },
        "config": {
            "scenario": args.scenario,
            "track": getattr(args, "track", None),
            "source": args.source,
            # as the safety filter reported them in its status (None: it never did)
            "mode": reported.mode.value if reported is not None else None,
            "alpha_per_s": reported.alpha_per_s if reported is not None else None,
            "d_min_m": reported.d_min_m if reported is not None else None,
            "filter": reported.model_dump(mode="json") if reported is not None else None,
            "requested_filter": safety_overrides(args),
            "law": args.law,
            "seed": args.seed,
            "filter_rate_hz": args.filter_rate,
            "prefix": args.prefix,
        },
    }
    # How long until PX4 let the vehicle arm: from the run's start (launch included), and how
    # long PX4 refused the bridge's ARM requests (its estimator converging).
    armed_at = [s.stamp for s in telemetry.values() if s.armed]
    start_unix = facts.get("start_unix")
    metrics["run"]["time_to_arm_s"] = (
        min(armed_at) - start_unix if armed_at and start_unix is not None else None
    )
    wait_ms = bridge.get("arm_wait_ms")
    metrics["run"]["arm_refused_s"] = wait_ms / 1000.0 if wait_ms is not None else None
    metrics["run"]["autopilot_clock_skew_ppm"] = bridge.get("clock.skew_ppm")
    if facts.get("faults"):
        # The autopilot's own failsafe (it left OFFBOARD) is a safe state too: it is what
        # holds the vehicle while the bridge is dead.
        autopilot_failsafe = [
            (m.stamp, BridgePhase.HOLD)
            for m in truth["follower"]
            if m.mode not in (None, "OFFBOARD") and t0 <= m.stamp <= t1  # not the landing
        ]
        metrics["faults"] = fault_metrics(
            facts["faults"],
            series,
            t0,
            commands,
            bridge_phases + autopilot_failsafe,
            stale_forwarded,
        )
    metrics["run"]["error"] = facts.get("error")
    metrics = summarise(metrics)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    if series is not None:
        t_cmd = np.array([c.stamp - t0 for c in scored])
        run_series = RunSeries(
            tf,
            pf,
            vf,
            tt,
            pt,
            vt,
            series.t_s,
            series.distance_m,
            t_cmd,
            np.array(active, dtype=float),
            cmd_status=[c.status.value for c in scored],
            cmd_h_m=np.array([c.h_m for c in scored]),
            events=fault_events(facts.get("faults"), t0)
            + source_switch_events(((tr.stamp, tr.source) for tr in tracks.values()), t0),
            t0_unix=t0,
        )
        title = f"{args.scenario} / {args.source} / {metrics['config']['mode']}"
        images = make_plots(run_series, d_min, out_dir, title)
        write_html(out_dir, f"safefollow run: {title}", images, metrics, run_series)
    return metrics


SAFE_STATUSES = {
    "brake_stale_input",
    "retreat_infeasible",
    "retreat_solver_error",
    "retreat_bad_input",
    "retreat_coincident",
}
NORMAL_STATUSES = {"unchanged", "filtered"}


def fault_metrics(
    faults: list[dict[str, Any]],
    series: Any,
    t0: float,
    commands: list[SafeCommand],
    bridge_phases: list[tuple[float, BridgePhase]],
    stale_forwarded: int,
) -> list[dict[str, Any]]:
    """Per fault: min distance during it, time to a safe state, time to normal following."""
    out = []
    for f in faults:
        start, end = f.get("started_unix"), f.get("ended_unix")
        row: dict[str, Any] = {
            **f,
            "min_distance_during": None,
            "time_to_safe_s": None,
            "time_to_resume_s": None,
            "commands_forwarded_with_stale_inputs": stale_forwarded,
        }
        if start is None:
            out.append(row)
            continue
        end = end if end is not None else start
        if series is not None and series.t_s.size:
            t_abs = series.t_s + t0
            during = (t_abs >= start) & (t_abs <= max(end, start + 1.0))
            if during.any():
                row["min_distance_during"] = float(series.distance_m[during].min())
        # Safe state: the filter braking/retreating, or the bridge holding/braking.
        safe_times = [
            c.stamp for c in commands if c.stamp >= start and c.status.value in SAFE_STATUSES
        ]
        safe_times += [t for t, ph in bridge_phases if t >= start and ph is BridgePhase.HOLD]
        if safe_times:
            row["time_to_safe_s"] = min(safe_times) - start
        # Normal following: the bridge in FOLLOW after the fault's own hold (not the landing's)
        # and the filter's commands normal again.
        row["time_to_resume_s"] = resume_time_s(
            start,
            end,
            bridge_phases,
            [c.stamp for c in commands if c.status.value in NORMAL_STATUSES],
        )
        out.append(row)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="safefollow run", description=__doc__.splitlines()[0] if __doc__ else "")
    add_stack_arguments(p)
    p.add_argument("--source", choices=SOURCES, default="mocap")
    p.add_argument("--law", choices=["paper", "follow"], default="follow")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--filter-rate", type=float, default=None, help="filter tick rate (Hz)")
    p.add_argument("--out", default="out/run", help="output directory")
    p.add_argument("--prefix", default="safefollow")
    p.add_argument("--compose", default=str(DEFAULT_COMPOSE))
    p.add_argument("--timeout", type=float, default=120.0, help="give up after (s)")
    p.add_argument("--no-land", dest="land", action="store_false", help="skip landing")
    p.add_argument(
        "--autopilot",
        metavar="MAVLINK_URL",
        help="fly an external autopilot (PX4 SITL/hardware, or a second sim) instead of the "
        "built-in one: the bridge's connection, e.g. udpin:0.0.0.0:14540; the sim then only "
        "flies the target",
    )
    p.add_argument(
        "--autopilot-state",
        default="udpin:0.0.0.0:19410",
        metavar="MAVLINK_URL",
        help="with --autopilot: where the follower's true state arrives as "
        "HIL_STATE_QUATERNION (PX4 SIH display port); else its telemetry is used",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="inject a fault, e.g. kill:safety-filter@6s, freeze:safety-filter@6s+2s, "
        "dropout:gps@5s+3s, latency:gps@5s+3s=500ms, corrupt:follower/cmd/safe@5s+1s "
        "(repeatable; see services/run/faults.py)",
    )
    p.add_argument("--verbose", action="store_true", help="service logs to stderr")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def run_main(argv: Sequence[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(list(argv))
    resolve_stack_arguments(parser, args)
    try:
        args.faults = [FaultSpec.parse(text) for text in args.fault]
    except FaultSpecError as exc:
        parser.error(str(exc))
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    facts = fly(args, out_dir)
    metrics = analyse(out_dir, args, facts)
    fmt = lambda v: f"{v:.3f}" if isinstance(v, float) else str(v)  # noqa: E731
    print(
        f"scenario={args.scenario} source={args.source} mode={metrics['config']['mode']} "
        f"d_min={fmt(metrics['config']['d_min_m'])} "
        f"min_distance={fmt(metrics['min_distance'])} "
        f"mean_distance={fmt(metrics['mean_distance'])} "
        f"violation_time_s={fmt(metrics['violation_time_s'])} "
        f"e2e_p50_ms={fmt(metrics['e2e_latency_ms']['p50'])} out={out_dir}"
    )
    if facts.get("error"):
        print(f"safefollow run: {facts['error']}", file=sys.stderr)
        return 1
    return 0


def up_main(argv: Sequence[str]) -> int:
    p = _Parser(prog="safefollow up", description="start the stack as local processes")
    add_stack_arguments(p)
    p.add_argument("--source", choices=SOURCES, default="gps")
    p.add_argument("--compose", default=str(DEFAULT_COMPOSE))
    p.add_argument("--zenoh-port", type=int, default=7461)
    p.add_argument("--prefix", default="safefollow")
    p.add_argument("--only", help="comma-separated services to start")
    args = p.parse_args(list(argv))
    resolve_stack_arguments(p, args)
    env = {
        **stack_variables(args),
        "SOURCE": args.source,
        "ZENOH_PORT": str(args.zenoh_port),
        "PREFIX": args.prefix,
    }
    specs = load_stack(Path(args.compose), stack_environment(env))
    only = set(args.only.split(",")) if args.only else None
    launcher = Launcher(
        specs, zenoh_endpoint=f"tcp/127.0.0.1:{args.zenoh_port}", prefix=args.prefix, only=only
    )
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    try:
        launcher.start()
        launcher.event("all services alive; Ctrl-C stops them")
        stop.wait()
    finally:
        codes = launcher.stop()
        launcher.event(f"stopped: {codes}")
    return 0


def add_stack_arguments(p: argparse.ArgumentParser) -> None:
    """What the target flies and every safety parameter (run and up alike)."""
    p.add_argument("--scenario", choices=SCENARIOS, default=None, help="default forward")
    p.add_argument(
        "--track",
        metavar="FILE.csv",
        help="fly this t_s,north_m,east_m,down_m track (scenario replay)",
    )
    p.add_argument(
        "--config", metavar="TOML", help="TOML file every service reads ([safety_filter.filter])"
    )
    p.add_argument(
        "--stand-off", type=float, help="follow-law stand-off (m); default d_min + 1 m"
    )
    add_safety_arguments(p)


def resolve_stack_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Check the track and the safety parameters before anything starts; ``args.filter`` is
    the configuration the filter should report (file, environment and flags applied)."""
    if args.track is not None:
        if args.scenario not in (None, "replay"):
            parser.error(f"--track is flown as --scenario replay, not {args.scenario!r}")
        args.scenario = "replay"
        try:
            read_track_csv(args.track)
        except ValueError as exc:
            parser.error(f"--track: {exc}")
        args.track = str(Path(args.track).resolve())
    args.scenario = args.scenario or "forward"
    if args.config is not None:
        args.config = str(Path(args.config).resolve())
    overrides = {"filter": safety_overrides(args, os.environ)}
    if getattr(args, "filter_rate", None) is not None:
        overrides["filter"]["rate_hz"] = args.filter_rate
    try:
        args.filter = load_config(
            SafetyFilterServiceConfig, args.config, section="safety_filter", overrides=overrides
        ).filter
    except ConfigError as exc:
        parser.error(str(exc))


def stack_variables(args: argparse.Namespace) -> dict[str, str]:
    """The compose variables for the scenario, the track and the safety parameters."""
    out = {"SCENARIO": args.scenario, **safety_compose_variables(args)}
    stand_off = NominalConfig(d_min_m=args.filter.d_min_m, d_follow_m=args.stand_off).stand_off_m
    out["START_DISTANCE"] = str(start_distance_m(stand_off))
    for name, value in (("TRACK", args.track), ("CONFIG", args.config),
                        ("STAND_OFF", args.stand_off)):
        if value is not None:
            out[name] = str(value)
    return out
