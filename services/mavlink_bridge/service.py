"""``safefollow service mavlink-bridge``: the only link to the autopilot.

Thin shell around :mod:`services.mavlink_bridge.core`: a pymavlink connection (UDP by default,
a serial device for hardware), a reader thread that turns MAVLink into an
:class:`~services.mavlink_bridge.core.AutopilotView` and ``telemetry``, our own 1 Hz
HEARTBEAT as an onboard computer, and a fixed-rate loop that streams the state machine's
setpoint. Nothing in here knows about the simulator: it speaks PX4's onboard API as documented.

The connection and what it sends: ``link.py``; the origin: ``origin.py``; the parameter
protocol: ``param_io.py``; ``telemetry``: ``telemetry.py``; the config: ``config.py``.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from typing import Any

from schemas import BridgePhase, NominalLaw, OperatorRequest, ServiceState, VelocityCommand
from schemas.models import ParamPolicy
from services.mavlink_bridge.clock import BootClock
from services.mavlink_bridge.config import BridgeServiceConfig
from services.mavlink_bridge.core import (
    HOLD,
    AutopilotView,
    BridgeTrigger,
    OffboardStateMachine,
    SafeVelocity,
)
from services.mavlink_bridge.link import AutopilotLink, open_connection
from services.mavlink_bridge.origin import MAV_CMD_REQUEST_MESSAGE, OriginIO
from services.mavlink_bridge.param_io import ParamIO
from services.mavlink_bridge.telemetry import Telemetry, snapshot_view
from services.mavlink_common import mavutil
from services.px4_modes import decode_px4_custom_mode
from services.runtime import ServiceRuntime, load_config
from services.runtime.args import runtime_overrides, service_parser
from services.runtime.stats import LatencyStats

mavlink = mavutil.mavlink

MAV_MODE_FLAG_SAFETY_ARMED = 128
STATUSTEXT_KEEP = 20


class MavlinkBridge:
    """Owns the MAVLink connection; the zenoh side is handed in as the runtime."""

    def __init__(self, cfg: BridgeServiceConfig, rt: ServiceRuntime) -> None:
        self.cfg = cfg
        self.rt = rt
        self.sm = OffboardStateMachine(cfg.bridge)
        rt.status_fields["bridge_phase"] = self.sm.phase  # typed from the first status on
        self.view = AutopilotView()
        self._view_lock = threading.Lock()
        self.link = AutopilotLink(
            open_connection(cfg.autopilot, cfg.system_id, cfg.component_id),
            cfg.autopilot_system_id,
        )
        self._boot_clock = BootClock()
        self.latency = LatencyStats()
        # Arrival of a command -> its setpoint sent (the bridge's own share of e2e), once per
        # command: repeats of the last one at the keep-alive rate are not new latency.
        self.cmd_hold = LatencyStats()
        self._held_stamp_s = -math.inf
        self._max_gap_s = 0.0
        self._last_setpoint_mono: float | None = None
        self.telemetry = Telemetry(rt, cfg.follower, self._boot_clock, self.view, self._view_lock)
        self.origin = OriginIO(rt, cfg.follower, self.link)
        self.param_io = ParamIO(cfg.params, rt, cfg.follower, self.link, self.sm)
        # Only the safety filter may steer: with a command key configured, anything on
        # cmd/safe or operator without a valid tag is refused and counted.
        self._cmd = rt.mailbox(rt.topics.safe_command(cfg.follower), authenticated=True)
        self._takeoff_pub = rt.publisher(rt.topics.takeoff_request(cfg.follower), signed=True)
        self._takeoff_sent_mono = -math.inf
        self.command_arrived = self._cmd.changed  # wakes the event-driven loop
        rt.subscribe(rt.topics.operator(cfg.follower), self._on_operator, authenticated=True)
        if rt.signer is None:
            rt.log.warning("no command_key_file: cmd/safe is NOT authenticated (development only)")

    # ---- zenoh inputs -----------------------------------------------------------------------

    def _on_operator(self, req: OperatorRequest, _key: str) -> None:
        if req.follower != self.cfg.follower:
            return
        self.rt.log.info("operator request %s from %r", req.action, req.requested_by)
        if req.action == "land":
            self.sm.request_land()
        elif req.action == "follow":
            self.sm.request_follow()
        # "hold" needs no call: not sending fresh commands does it; kept for symmetry.

    # ---- MAVLink input ----------------------------------------------------------------------

    def read_loop(self) -> None:
        while not self.rt.stopping:
            try:
                msg = self.link.conn.recv_match(blocking=True, timeout=0.05)
            except Exception as exc:  # a broken datagram must not end the bridge
                self.rt.count("mavlink.rx_error")
                self.rt.log.warning("MAVLink receive error: %r", exc)
                continue
            if msg is None:
                continue
            try:
                self._handle(msg)
            except Exception as exc:
                self.rt.count("mavlink.handler_error")
                self.rt.log.warning("bad %s message: %r", msg.get_type(), exc)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.rt.count("mavlink.bad_data")
            return
        sysid = msg.get_srcSystem()
        if kind == "HEARTBEAT":
            if msg.autopilot != mavlink.MAV_AUTOPILOT_PX4 or msg.type == mavlink.MAV_TYPE_GCS:
                return
            if self.link.target_sysid == 0:
                self.link.target_sysid = sysid
                self.rt.log.info("autopilot found: system %d", sysid)
        target = self.link.target_sysid
        if target == 0 or sysid != target or msg.get_srcComponent() != 1:
            return  # only our autopilot's flight controller speaks for the vehicle
        self.rt.count(f"mavlink.rx.{kind}")
        now_mono = time.monotonic()
        if kind == "HEARTBEAT":
            main, sub = decode_px4_custom_mode(msg.custom_mode)
            with self._view_lock:
                self.view.heartbeat_mono_s = now_mono
                self.view.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
                self.view.main_mode, self.view.sub_mode = main, sub
        elif kind == "EXTENDED_SYS_STATE":
            with self._view_lock:
                self.view.landed_state = int(msg.landed_state)
        elif kind == "ATTITUDE":
            self.telemetry.on_attitude(msg)
        elif kind == "LOCAL_POSITION_NED":
            self.telemetry.on_local_position(msg)
        elif kind == "PARAM_VALUE":
            self.param_io.on_param_value(msg)
        elif kind == "GPS_GLOBAL_ORIGIN":
            self.origin.on_gps_global_origin(msg)
        elif kind == "HOME_POSITION":
            self.origin.on_home_position(msg)
        elif kind == "COMMAND_ACK":
            self.sm.on_ack(int(msg.command), int(msg.result))
            if msg.command == MAV_CMD_REQUEST_MESSAGE:
                self.rt.count(f"request_message.result{int(msg.result)}")
            elif msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and msg.result not in (
                mavlink.MAV_RESULT_ACCEPTED,
                mavlink.MAV_RESULT_IN_PROGRESS,
            ):
                self.sm.on_arm_refused(int(msg.result))
                self.rt.count("arm.refused")
            elif msg.result not in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS):
                self.rt.log.warning("command %d refused: result %d", msg.command, msg.result)
        elif kind == "STATUSTEXT":
            text = str(msg.text).rstrip("\x00")
            self.rt.log.info("autopilot says: %s", text)
            self.sm.on_statustext(text)
            with self._view_lock:
                self.view.statustexts.append(text)
                del self.view.statustexts[:-STATUSTEXT_KEEP]

    # ---- the loop ---------------------------------------------------------------------------

    def snapshot_view(self) -> AutopilotView:
        return snapshot_view(self.view, self._view_lock)

    def tick(self, now_mono: float) -> None:
        if self.view.heartbeat_mono_s > -math.inf:
            self.param_io.params_tick(now_mono)
        cmd_msg, arrival = self._cmd.get_with_arrival()
        cmd = None
        if cmd_msg is not None:
            cmd = SafeVelocity(
                cmd_msg.seq,
                cmd_msg.stamp,
                cmd_msg.valid_for_s,
                cmd_msg.velocity_ned_mps,
                cmd_msg.input_stamp,
                cmd_msg.nominal_law,
            )
        out = self.sm.tick(now_mono, time.time(), self.snapshot_view(), cmd, arrival)
        # At the setpoint rate, not per tick: each filtered answer wakes a tick, and a request
        # per tick would feed back into a loop as fast as the two can go.
        if (
            out.takeoff_request_ned_mps is not None
            and now_mono - self._takeoff_sent_mono >= 1.0 / self.cfg.bridge.setpoint_rate_hz
        ):
            self._takeoff_sent_mono = now_mono
            now_unix = time.time()
            self._takeoff_pub.put(VelocityCommand(
                stamp=now_unix, follower=self.cfg.follower,
                velocity_ned_mps=out.takeoff_request_ned_mps, law=NominalLaw.TAKEOFF,
                input_stamp=now_unix,
            ))
        for request in out.commands:
            self.rt.log.info("command: %s", request.reason)
            self.link.send_command(request.command, request.params)
        if self.sm.phase is not BridgePhase.CONNECTING:
            self.link.send_setpoint(out.setpoint_ned_mps)
            sent_unix = time.time()
            if self._last_setpoint_mono is not None:
                gap_s = now_mono - self._last_setpoint_mono
                if gap_s > 2.5 / self.cfg.bridge.setpoint_rate_hz:
                    self.rt.count("setpoint.late")
                    self.rt.log.warning("setpoint gap %.0f ms in %s", gap_s * 1000, out.phase)
                self._max_gap_s = max(self._max_gap_s, gap_s)
            self._last_setpoint_mono = now_mono
            if out.forwarded is not None:
                input_age_s = sent_unix - out.forwarded.input_stamp_s
                self.latency.add(input_age_s)
                if cmd_msg is not None and out.forwarded.stamp_s == cmd_msg.stamp \
                        and cmd_msg.stamp > self._held_stamp_s:
                    self._held_stamp_s = cmd_msg.stamp
                    self.cmd_hold.add(time.monotonic() - arrival)
                if input_age_s > self.cfg.bridge.input_deadline_s:  # checks the gate: must be 0
                    self.rt.count("forwarded_stale_input")
        state = {
            BridgePhase.FAILED: ServiceState.FAILED,
            BridgePhase.HOLD: ServiceState.DEGRADED,
            BridgePhase.CONNECTING: ServiceState.STARTING,
        }.get(out.phase, ServiceState.OK)
        # The phase travels typed (bridge_phase); the detail is for people and nothing parses it.
        detail = out.detail
        clock = self._boot_clock
        if abs(clock.skew) >= clock.config.max_skew:
            # Said, not hidden: a clock this wrong ages (or rejuvenates) every telemetry stamp.
            said = f"autopilot clock rate {clock.rate:.3f} out of bounds"
            detail = f"{detail}; {said}" if detail else said
            state = ServiceState.DEGRADED if state is ServiceState.OK else state
        self.rt.set_state(state, detail, bridge_phase=out.phase)

    def publish_counters(self) -> None:
        gauges = {f"bridge.{name}": value for name, value in self.sm.counters.items()}
        gauges.update(
            {f"e2e_latency_{name}_us": v for name, v in self.latency.summary_us().items()}
        )
        gauges.update({f"cmd_hold_{name}_us": v for name, v in self.cmd_hold.summary_us().items()})
        gauges["setpoint_max_gap_ms"] = int(self._max_gap_s * 1000)
        gauges.update(self._boot_clock.status())
        gauges.update(self.param_io.params_gauges())
        if self.sm.arm_wait_s is not None:
            gauges["arm_wait_ms"] = round(self.sm.arm_wait_s * 1000)
        gauges["arm.attempts"] = self.sm.arm_attempts
        gauges.update({f"takeoff.{kind.value}_ms": round(t_s * 1000)
                       for kind, t_s in self.sm.takeoff_time_s.items()})
        self.rt.set_gauges(gauges)

    def close(self) -> None:
        try:
            self.link.conn.close()
        except Exception as exc:
            self.rt.log.debug("closing MAVLink: %r", exc)


def main(argv: Sequence[str]) -> int:
    parser = service_parser("safefollow service mavlink-bridge", "the only link to the autopilot")
    parser.add_argument("--follower", help="follower vehicle name")
    parser.add_argument("--autopilot", help="connection, e.g. udpin:0.0.0.0:14540")
    parser.add_argument(
        "--param-policy",
        choices=[p.value for p in ParamPolicy],
        help="PX4 safety parameters: set (default, then verify), warn, or refuse to fly",
    )
    args = parser.parse_args(list(argv))
    overrides = runtime_overrides(args)
    if args.follower:
        overrides["follower"] = args.follower
    if args.autopilot:
        overrides["autopilot"] = args.autopilot
    if args.param_policy:
        overrides["params"] = {"policy": args.param_policy}
    cfg = load_config(
        BridgeServiceConfig, args.config, section="mavlink_bridge", overrides=overrides
    )
    with ServiceRuntime("mavlink-bridge", cfg.runtime, scope=cfg.follower) as rt:
        rt.raise_priority()
        bridge = MavlinkBridge(cfg, rt)
        reader = threading.Thread(target=bridge.read_loop, name="mavlink-rx", daemon=True)
        reader.start()
        last_heartbeat = -math.inf
        try:
            # A new cmd/safe goes to the autopilot at once; without one the last setpoint (or
            # the brake the gate decides on) still goes out at setpoint_rate_hz: PX4's offboard
            # keep-alive.
            ticks = (
                rt.every(cfg.bridge.setpoint_rate_hz)
                if cfg.trigger is BridgeTrigger.CLOCK
                else rt.triggered(bridge.command_arrived, cfg.bridge.setpoint_rate_hz)
            )
            for tick in ticks:
                if tick.now_mono_s - last_heartbeat >= 1.0:
                    bridge.link.send_heartbeat()
                    bridge.publish_counters()
                    bridge.origin.publish_origin()
                    bridge.param_io.publish_params()
                    if bridge.view.heartbeat_mono_s > -math.inf:
                        bridge.origin.request_origin(tick.now_mono_s)
                    last_heartbeat = tick.now_mono_s
                try:
                    bridge.tick(tick.now_mono_s)
                except Exception as exc:  # never die mid-air: brake this tick, report, go on
                    rt.count("tick_error")
                    rt.log.error("bridge tick failed: %r; sending zero velocity", exc)
                    bridge.link.send_setpoint((0.0, 0.0, 0.0))
        finally:
            # Leave the vehicle in a safe state: PX4 holds position on its own (offboard loss
            # failsafe), but asking for HOLD now avoids the 1 s of dead stream first.
            landing = {BridgePhase.LANDING, BridgePhase.LANDED}
            if bridge.view.armed and bridge.sm.phase not in landing:
                bridge.link.send_command(HOLD.command, HOLD.params)
            bridge.publish_counters()
            rt.stop_event.set()
            reader.join(timeout=1.0)
            bridge.close()
    return 0
