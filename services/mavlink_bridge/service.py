"""``safefollow service mavlink-bridge``: the only link to the autopilot.

Thin shell around :mod:`services.mavlink_bridge.core`: a pymavlink connection (UDP by default,
a serial device for hardware), a reader thread that turns MAVLink into an
:class:`~services.mavlink_bridge.core.AutopilotView` and ``telemetry``, our own 1 Hz
HEARTBEAT as an onboard computer, and a fixed-rate loop that streams the state machine's
setpoint. Nothing in here knows about the simulator: it speaks PX4's onboard API as documented.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

from schemas import BridgePhase, OperatorRequest, ServiceState, StateSource, VehicleState
from schemas.keys import check_chunk
from schemas.models import AutopilotParams, GeoOrigin, ParamPolicy
from services.mavlink_bridge.clock import BootClock
from services.mavlink_bridge.core import (
    HOLD,
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    AutopilotView,
    BridgeConfig,
    BridgeTrigger,
    OffboardStateMachine,
    SafeVelocity,
)
from services.mavlink_bridge.frame import (
    Origin,
    origin_from_gps_global_origin,
    origin_from_home_position,
)
from services.mavlink_bridge.params import (
    ParamCheck,
    ParamCheckConfig,
    ParamCheckState,
    ParamRequest,
)
from services.mavlink_common import mavutil
from services.px4_modes import decode_px4_custom_mode
from services.runtime import RuntimeSettings, ServiceRuntime, load_config
from services.runtime.args import runtime_overrides, service_parser
from services.runtime.stats import LatencyStats

mavlink = mavutil.mavlink

# Velocity-only setpoint: ignore position (bits 0-2), acceleration (6-8), yaw (10), yaw rate (11).
TYPE_MASK_VELOCITY_ONLY = 0x0DC7
MAV_MODE_FLAG_SAFETY_ARMED = 128
STATUSTEXT_KEEP = 20
MAV_CMD_REQUEST_MESSAGE = 512
MSG_ID_GPS_GLOBAL_ORIGIN = 49
MSG_ID_HOME_POSITION = 242
# PX4 sends GPS_GLOBAL_ORIGIN only on request; ask again this often (it moves on an EKF reset).
ORIGIN_REQUEST_EVERY_S = 5.0

_LANDED_NAMES = {
    LANDED_ON_GROUND: "on_ground",
    LANDED_IN_AIR: "in_air",
    LANDED_TAKEOFF: "takeoff",
    LANDED_LANDING: "landing",
}


class BridgeServiceConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    follower: str = "follower"
    autopilot: str = Field(
        "udpin:0.0.0.0:14540",
        description="pymavlink connection: udpin:HOST:PORT (PX4 SITL onboard link sends to "
        "14540), udpout:HOST:PORT, or a serial device path with ',BAUD'",
    )
    autopilot_system_id: int = Field(0, ge=0, le=255, description="0: the first PX4 heard")
    system_id: int = Field(1, ge=1, le=255, description="ours; PX4 companions share the sysid")
    component_id: int = Field(191, ge=1, le=255, description="MAV_COMP_ID_ONBOARD_COMPUTER")
    bridge: BridgeConfig = BridgeConfig()
    trigger: BridgeTrigger = BridgeTrigger.COMMAND
    params: ParamCheckConfig = ParamCheckConfig()
    runtime: RuntimeSettings = RuntimeSettings()

    @field_validator("follower")
    @classmethod
    def _name(cls, value: str) -> str:
        return check_chunk(value, "follower")


def open_connection(cfg: BridgeServiceConfig) -> Any:
    device, baud = cfg.autopilot, 57600
    if not device.startswith(("udp", "tcp")) and "," in device:
        device, _, baud_text = device.partition(",")
        baud = int(baud_text)
    return mavutil.mavlink_connection(
        device,
        baud=baud,
        source_system=cfg.system_id,
        source_component=cfg.component_id,
        dialect="common",
        robust_parsing=True,
        # udpin sends to every address that ever sent to it; forget silent ones after 2 s so
        # one stray datagram does not buy a copy of the setpoint stream for ever.
        udp_timeout=2,
    )


class MavlinkBridge:
    """Owns the MAVLink connection; the zenoh side is handed in as the runtime."""

    def __init__(self, cfg: BridgeServiceConfig, rt: ServiceRuntime) -> None:
        self.cfg = cfg
        self.rt = rt
        self.sm = OffboardStateMachine(cfg.bridge)
        rt.status_fields["bridge_phase"] = self.sm.phase  # typed from the first status on
        self.view = AutopilotView()
        self._view_lock = threading.Lock()
        self.conn = open_connection(cfg)
        self._send_lock = threading.Lock()
        self._t0_mono = time.monotonic()
        self._boot_clock = BootClock()
        self._attitude = (0.0, 0.0, 0.0)
        self._telemetry_seq = 0
        self._target_sysid = cfg.autopilot_system_id
        self.latency = LatencyStats()
        self._max_gap_s = 0.0
        self._last_setpoint_mono: float | None = None
        topics = rt.topics
        self._telemetry = rt.publisher(topics.telemetry(cfg.follower))
        self._origin_pub = rt.publisher(topics.origin(cfg.follower))
        self._origin: Origin | None = None
        self._origin_seq = 0
        self._origin_requested_mono = -math.inf
        self.params = ParamCheck(cfg.params)
        self._params_lock = threading.Lock()
        self._params_reported = False
        self._params_seq = 0
        self._params_pub = rt.publisher(topics.autopilot_params(cfg.follower))
        self.sm.params_block = None  # no take-off before the check has run
        # Only the safety filter may steer: with a command key configured, anything on
        # cmd/safe or operator without a valid tag is refused and counted.
        self._cmd = rt.mailbox(rt.topics.safe_command(cfg.follower), authenticated=True)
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

    # ---- MAVLink output ---------------------------------------------------------------------

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._t0_mono) * 1000) & 0xFFFFFFFF

    def send_heartbeat(self) -> None:
        with self._send_lock:
            self.conn.mav.heartbeat_send(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink.MAV_STATE_ACTIVE,
            )

    def send_setpoint(self, velocity_ned_mps: tuple[float, float, float]) -> None:
        vx, vy, vz = (float(v) for v in velocity_ned_mps)
        with self._send_lock:
            self.conn.mav.set_position_target_local_ned_send(
                self._boot_ms(),
                self._target_sysid or 1,
                1,
                mavlink.MAV_FRAME_LOCAL_NED,
                TYPE_MASK_VELOCITY_ONLY,
                0,
                0,
                0,
                vx,
                vy,
                vz,
                0,
                0,
                0,
                0,
                0,
            )

    def send_command(self, command: int, params: Sequence[float]) -> None:
        with self._send_lock:
            self.conn.mav.command_long_send(self._target_sysid or 1, 1, command, 0, *params)

    # ---- MAVLink input ----------------------------------------------------------------------

    def read_loop(self) -> None:
        while not self.rt.stopping:
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.05)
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
            if self._target_sysid == 0:
                self._target_sysid = sysid
                self.rt.log.info("autopilot found: system %d", sysid)
        if self._target_sysid == 0 or sysid != self._target_sysid or msg.get_srcComponent() != 1:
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
            values = (msg.roll, msg.pitch, msg.yaw)
            if all(math.isfinite(v) for v in values):
                self._attitude = values
        elif kind == "LOCAL_POSITION_NED":
            self._on_local_position(msg)
        elif kind == "PARAM_VALUE":
            with self._params_lock:
                self.params.on_value(str(msg.param_id), float(msg.param_value), msg.param_type)
        elif kind == "GPS_GLOBAL_ORIGIN":
            origin = origin_from_gps_global_origin(msg.latitude, msg.longitude, msg.altitude)
            if origin is not None:
                self._set_origin(origin)
        elif kind == "HOME_POSITION":
            home = self._origin.home_ned_m if self._origin is not None else None
            origin = origin_from_home_position(
                msg.latitude, msg.longitude, msg.altitude, msg.x, msg.y, msg.z
            )
            if origin is not None and (
                self._origin is None or self._origin.source is origin.source
            ):
                self._set_origin(origin)
            elif origin is not None and home != origin.home_ned_m:
                self._set_origin(
                    Origin(
                        self._origin.latitude_deg,
                        self._origin.longitude_deg,
                        self._origin.altitude_amsl_m,
                        self._origin.source,
                        origin.home_ned_m,
                    )
                )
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

    def _set_origin(self, origin: Origin) -> None:
        old = self._origin
        if old is None or (old.latitude_deg, old.longitude_deg, old.altitude_amsl_m) != (
            origin.latitude_deg,
            origin.longitude_deg,
            origin.altitude_amsl_m,
        ):
            self.rt.log.info(
                "autopilot's local origin %.7f %.7f %.2f m AMSL (%s)",
                origin.latitude_deg,
                origin.longitude_deg,
                origin.altitude_amsl_m,
                origin.source.value,
            )
            self.rt.count("origin.changes")
        self._origin = origin
        self.publish_origin()

    def publish_origin(self) -> None:
        o = self._origin
        if o is None:
            return
        self._origin_seq += 1
        self._origin_pub.put(
            GeoOrigin(
                stamp=time.time(),
                seq=self._origin_seq,
                vehicle=self.cfg.follower,
                latitude_deg=o.latitude_deg,
                longitude_deg=o.longitude_deg,
                altitude_amsl_m=o.altitude_amsl_m,
                source=o.source,
                home_ned_m=o.home_ned_m,
            )
        )

    def request_origin(self, now_mono: float) -> None:
        """Ask for GPS_GLOBAL_ORIGIN (and HOME_POSITION until either came)."""
        if now_mono - self._origin_requested_mono < ORIGIN_REQUEST_EVERY_S:
            return
        self._origin_requested_mono = now_mono
        self.send_command(MAV_CMD_REQUEST_MESSAGE, (MSG_ID_GPS_GLOBAL_ORIGIN, 0, 0, 0, 0, 0, 0))
        if self._origin is None:
            self.send_command(MAV_CMD_REQUEST_MESSAGE, (MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))

    # ---- parameters ---------------------------------------------------------------------------

    def params_tick(self, now_mono: float) -> None:
        """Drive the parameter check; once finished, let the state machine fly or refuse."""
        with self._params_lock:
            requests = [] if self.params.finished else self.params.tick(now_mono)
            finished = self.params.finished
        for req in requests:
            self.send_param(req)
        if finished and not self._params_reported:
            self._params_reported = True
            summary = self.params.summary()
            refused = self.params.state is ParamCheckState.REFUSED
            self.sm.params_block = summary if refused else ""
            log = self.rt.log.error if refused else (
                self.rt.log.warning if self.params.problems else self.rt.log.info
            )
            log("autopilot %s; values %s", summary, self.params.values)
            self.publish_params()

    def send_param(self, req: ParamRequest) -> None:
        name = req.name.encode()
        with self._send_lock:
            if req.value is None:
                self.conn.mav.param_request_read_send(self._target_sysid or 1, 1, name, -1)
                self.rt.count("params.read_requests")
            else:
                self.rt.log.info("setting autopilot parameter %s = %g", req.name,
                                 self.cfg.params.required[req.name])
                self.conn.mav.param_set_send(
                    self._target_sysid or 1, 1, name, req.value, req.param_type
                )
                self.rt.count("params.set_requests")

    def publish_params(self) -> None:
        if not self._params_reported:
            return
        with self._params_lock:
            p = self.params
            msg = AutopilotParams(
                stamp=time.time(),
                seq=self._params_seq + 1,
                vehicle=self.cfg.follower,
                values=dict(p.values),
                policy=p.config.policy,
                complete=p.complete,
                verified=p.verified,
                problems=tuple(x[:128] for x in p.problems[:64]),
            )
        self._params_seq += 1
        self._params_pub.put(msg)

    def params_gauges(self) -> dict[str, int]:
        with self._params_lock:
            p = self.params
            gauges = {f"param.{n}_x1000": round(v * 1000) for n, v in p.values.items()}
            gauges.update(
                {
                    "params.read": len(p.values),
                    "params.changed": len(p.changed),
                    "params.verified": int(p.verified),
                    "params.refused": int(p.state is ParamCheckState.REFUSED),
                    "params.problems": len(p.problems),
                }
            )
        return gauges

    def _on_local_position(self, msg: Any) -> None:
        position = (msg.x, msg.y, msg.z)
        velocity = (msg.vx, msg.vy, msg.vz)
        if not all(math.isfinite(v) for v in (*position, *velocity)):
            self.rt.count("mavlink.nonfinite_position")
            return
        with self._view_lock:
            self.view.altitude_m = -float(msg.z)
            armed, mode = self.view.armed, self.view.mode_name
            landed = _LANDED_NAMES.get(self.view.landed_state, "unknown")
        self._telemetry_seq += 1
        stamp = self._boot_clock.to_unix(int(msg.time_boot_ms), time.time())
        self._telemetry.put(
            VehicleState(
                stamp=stamp,
                seq=self._telemetry_seq,
                vehicle=self.cfg.follower,
                source=StateSource.AUTOPILOT,
                position_ned_m=position,
                velocity_ned_mps=velocity,
                attitude_rpy_rad=self._attitude,
                armed=armed,
                mode=mode,
                landed_state=landed,
            )
        )

    # ---- the loop ---------------------------------------------------------------------------

    def snapshot_view(self) -> AutopilotView:
        with self._view_lock:
            v = self.view
            return AutopilotView(
                v.heartbeat_mono_s,
                v.armed,
                v.main_mode,
                v.sub_mode,
                v.landed_state,
                v.altitude_m,
                list(v.statustexts),
            )

    def tick(self, now_mono: float) -> None:
        if self.view.heartbeat_mono_s > -math.inf:
            self.params_tick(now_mono)
        cmd_msg, arrival = self._cmd.get_with_arrival()
        cmd = None
        if cmd_msg is not None:
            cmd = SafeVelocity(
                cmd_msg.seq,
                cmd_msg.stamp,
                cmd_msg.valid_for_s,
                cmd_msg.velocity_ned_mps,
                cmd_msg.input_stamp,
            )
        out = self.sm.tick(now_mono, time.time(), self.snapshot_view(), cmd, arrival)
        for request in out.commands:
            self.rt.log.info("command: %s", request.reason)
            self.send_command(request.command, request.params)
        if self.sm.phase is not BridgePhase.CONNECTING:
            self.send_setpoint(out.setpoint_ned_mps)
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
        gauges["setpoint_max_gap_ms"] = int(self._max_gap_s * 1000)
        gauges.update(self._boot_clock.status())
        gauges.update(self.params_gauges())
        if self.sm.arm_wait_s is not None:
            gauges["arm_wait_ms"] = round(self.sm.arm_wait_s * 1000)
        gauges["arm.attempts"] = self.sm.arm_attempts
        self.rt.set_gauges(gauges)

    def close(self) -> None:
        try:
            self.conn.close()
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
                    bridge.send_heartbeat()
                    bridge.publish_counters()
                    bridge.publish_origin()
                    bridge.publish_params()
                    if bridge.view.heartbeat_mono_s > -math.inf:
                        bridge.request_origin(tick.now_mono_s)
                    last_heartbeat = tick.now_mono_s
                try:
                    bridge.tick(tick.now_mono_s)
                except Exception as exc:  # never die mid-air: brake this tick, report, go on
                    rt.count("tick_error")
                    rt.log.error("bridge tick failed: %r; sending zero velocity", exc)
                    bridge.send_setpoint((0.0, 0.0, 0.0))
        finally:
            # Leave the vehicle in a safe state: PX4 holds position on its own (offboard loss
            # failsafe), but asking for HOLD now avoids the 1 s of dead stream first.
            landing = {BridgePhase.LANDING, BridgePhase.LANDED}
            if bridge.view.armed and bridge.sm.phase not in landing:
                bridge.send_command(HOLD.command, HOLD.params)
            bridge.publish_counters()
            rt.stop_event.set()
            reader.join(timeout=1.0)
            bridge.close()
    return 0
