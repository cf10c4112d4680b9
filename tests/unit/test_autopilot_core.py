"""Lock-step tests of the PX4 autopilot emulation core (no sockets, injected time)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from services.mavlink_common import mavlink2
from services.sim.autopilot import (
    AutopilotConfig,
    FlightMode,
    LandedState,
    OffboardLossAction,
    Px4AutopilotCore,
    decode_px4_custom_mode,
    ned_to_geodetic,
    px4_custom_mode,
)
from services.sim.vehicle import MulticopterModel

DT_S = 0.004
VEL_ONLY_MASK = 0x0DC7
VEL_YAWRATE_MASK = 0x05C7


class Harness:
    """Drives a core in lock-step, packing/decoding every message like the wire does."""

    def __init__(self, config: AutopilotConfig | None = None, **vehicle_kw: Any) -> None:
        self.vehicle = MulticopterModel(**vehicle_kw)
        self.core = Px4AutopilotCore(self.vehicle, config or AutopilotConfig.ideal())
        self.t_s = 0.0
        self._tx = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
        self._rx = mavlink2.MAVLink(None)
        self.out: list[Any] = []

    def send(self, msg: Any) -> None:
        buf = msg.pack(self._tx)
        decoded = self._rx.decode(bytearray(buf))
        self.core.handle_message(decoded, self.t_s)
        self.out.extend(self.core.take_outgoing())

    def command(self, command: int, *params: float, target_system: int = 1) -> int | None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        n_before = len(self.out)
        self.send(mavlink2.MAVLink_command_long_message(target_system, 1, command, 0, *p))
        acks = [
            m for m in self.out[n_before:] if m.get_type() == "COMMAND_ACK" and m.command == command
        ]
        return acks[-1].result if acks else None

    def velocity_setpoint(
        self,
        vel_ned_mps: tuple[float, float, float],
        *,
        frame: int = mavlink2.MAV_FRAME_LOCAL_NED,
        type_mask: int = VEL_ONLY_MASK,
        yaw_rate_radps: float = 0.0,
        target_system: int = 1,
    ) -> None:
        self.send(
            mavlink2.MAVLink_set_position_target_local_ned_message(
                0,
                target_system,
                1,
                frame,
                type_mask,
                0.0,
                0.0,
                0.0,
                *vel_ned_mps,
                0.0,
                0.0,
                0.0,
                0.0,
                yaw_rate_radps,
            )
        )

    def run(
        self,
        duration_s: float,
        setpoint: Callable[[], None] | None = None,
        setpoint_period_s: float = 0.05,
    ) -> None:
        end = self.t_s + duration_s
        next_sp = self.t_s
        while self.t_s < end - 1e-9:
            self.t_s = round(self.t_s + DT_S, 9)
            if setpoint is not None and self.t_s >= next_sp - 1e-9:
                setpoint()
                next_sp += setpoint_period_s
            self.core.step(self.t_s)
            self.out.extend(self.core.take_outgoing())

    def run_until(self, pred: Callable[[], bool], timeout_s: float, **kw: Any) -> float:
        t0 = self.t_s
        while not pred():
            if self.t_s - t0 > timeout_s:
                raise AssertionError("condition not reached in time")
            self.run(0.02, **kw)
        return self.t_s

    def statustexts(self) -> list[str]:
        """STATUSTEXT texts, MAVLink 2 chunks (same non-zero id) joined."""
        texts: list[str] = []
        chunks: dict[int, str] = {}
        for m in self.out:
            if m.get_type() != "STATUSTEXT":
                continue
            text = m.text if isinstance(m.text, str) else bytes(m.text).decode()
            if m.id == 0:
                texts.append(text)
            else:
                chunks[m.id] = chunks.get(m.id, "") + text
        return texts + list(chunks.values())

    def last(self, mtype: str) -> Any:
        return next(m for m in reversed(self.out) if m.get_type() == mtype)

    def set_mode(self, main: int, sub: int = 0) -> int | None:
        return self.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, main, sub)

    def arm(self) -> int | None:
        return self.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)


def _offboard_flying(h: Harness, vel: tuple[float, float, float] = (0.0, 0.0, -1.0)) -> None:
    """Estimator ready, stream, OFFBOARD, arm, climb a bit."""
    h.run(2.1)
    h.run(1.0, lambda: h.velocity_setpoint(vel))
    assert h.set_mode(6) == mavlink2.MAV_RESULT_ACCEPTED
    assert h.core.mode is FlightMode.OFFBOARD
    assert h.arm() == mavlink2.MAV_RESULT_ACCEPTED
    h.run(3.0, lambda: h.velocity_setpoint(vel))


def test_custom_mode_packing() -> None:
    assert px4_custom_mode(6, 0) == 6 << 16
    assert px4_custom_mode(4, 3) == (3 << 24) | (4 << 16)
    assert decode_px4_custom_mode(px4_custom_mode(4, 6)) == (4, 6)
    assert FlightMode.AUTO_LAND.custom_mode == 0x06040000
    assert FlightMode.POSCTL.custom_mode == 0x00030000


def test_heartbeat_contents_and_rate() -> None:
    h = Harness(AutopilotConfig.ideal(system_id=7))
    h.run(3.0)
    hbs = [m for m in h.out if m.get_type() == "HEARTBEAT"]
    assert len(hbs) in (3, 4)
    hb = hbs[-1]
    assert hb.type == mavlink2.MAV_TYPE_QUADROTOR
    assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == mavlink2.MAV_STATE_STANDBY
    assert decode_px4_custom_mode(hb.custom_mode) == (4, 3)  # AUTO LOITER at boot


def test_stream_rates() -> None:
    h = Harness()
    h.run(2.0)
    counts = {
        t: sum(1 for m in h.out if m.get_type() == t)
        for t in ("LOCAL_POSITION_NED", "ATTITUDE", "SYS_STATUS", "EXTENDED_SYS_STATE")
    }
    assert 58 <= counts["LOCAL_POSITION_NED"] <= 62
    assert 190 <= counts["ATTITUDE"] <= 201
    assert 2 <= counts["SYS_STATUS"] <= 3
    assert h.last("EXTENDED_SYS_STATE").landed_state == LandedState.ON_GROUND
    assert h.last("EXTENDED_SYS_STATE").vtol_state == mavlink2.MAV_VTOL_STATE_MC


def test_arming_refused_until_estimator_ready() -> None:
    h = Harness(AutopilotConfig.ideal(estimator_ready_delay_s=2.0))
    h.run(1.0)
    assert h.arm() == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    assert not h.core.armed
    # PX4 1.15 sends the reason as an EVENT, not STATUSTEXT, on the offboard link (measured)
    assert not any(t.startswith("Arming denied") for t in h.statustexts())
    h.run(1.1)
    assert h.arm() == mavlink2.MAV_RESULT_ACCEPTED
    assert h.core.armed
    h.run(1.1)
    assert h.last("HEARTBEAT").base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert h.last("HEARTBEAT").system_status == mavlink2.MAV_STATE_ACTIVE


def test_preflight_auto_disarm() -> None:
    h = Harness(AutopilotConfig.ideal(disarm_preflight_s=3.0))
    h.run(2.1)
    assert h.arm() == mavlink2.MAV_RESULT_ACCEPTED
    h.run(3.1)
    assert not h.core.armed


def test_set_mode_offboard_without_stream_accepted_but_unchanged() -> None:
    h = Harness()
    h.run(2.5)
    assert h.set_mode(6) == mavlink2.MAV_RESULT_ACCEPTED
    h.run(1.1)
    assert h.core.mode is FlightMode.AUTO_LOITER
    assert decode_px4_custom_mode(h.last("HEARTBEAT").custom_mode) == (4, 3)
    # arming into the latched OFFBOARD intention without a signal is denied
    assert h.arm() == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    assert h.core.counters["arm_denied"] == 1


def test_set_mode_reads_params_not_packed_value() -> None:
    h = Harness()
    h.run(0.1)
    # the packed custom_mode value in param2 is not a main mode PX4 knows
    assert h.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, float(px4_custom_mode(4, 6))) != (
        mavlink2.MAV_RESULT_ACCEPTED
    )
    assert h.core.mode is FlightMode.AUTO_LOITER
    assert h.set_mode(3) == mavlink2.MAV_RESULT_ACCEPTED
    assert h.core.mode is FlightMode.POSCTL


def test_offboard_with_stream_and_velocity_moves_vehicle() -> None:
    h = Harness()
    h.run(2.1)
    h.run(1.0, lambda: h.velocity_setpoint((0.0, 0.0, -1.0)))
    assert h.core.offboard_stream_ready()
    assert h.set_mode(6) == mavlink2.MAV_RESULT_ACCEPTED
    assert h.core.mode is FlightMode.OFFBOARD
    assert h.arm() == mavlink2.MAV_RESULT_ACCEPTED
    h.run(3.0, lambda: h.velocity_setpoint((0.0, 0.0, -1.0)))
    z0 = h.vehicle.state.position_ned_m[2]
    assert z0 < -1.5
    h.run(4.0, lambda: h.velocity_setpoint((2.0, 0.0, 0.0)))
    s = h.vehicle.state
    assert 1.2 < s.velocity_ned_mps[0] < 2.3  # PX4-like lag: the model converges slowly
    assert abs(s.velocity_ned_mps[1]) < 0.3
    assert s.position_ned_m[0] > 4.0
    lp = h.last("LOCAL_POSITION_NED")
    assert lp.x == pytest.approx(s.position_ned_m[0], abs=0.2)
    assert h.last("EXTENDED_SYS_STATE").landed_state == LandedState.IN_AIR
    hb = h.last("HEARTBEAT")
    assert decode_px4_custom_mode(hb.custom_mode) == (6, 0)


def test_slow_stream_below_2hz_does_not_enable_offboard() -> None:
    h = Harness()
    h.run(2.1)
    h.run(2.0, lambda: h.velocity_setpoint((0.0, 0.0, 0.0)), setpoint_period_s=0.9)
    assert not h.core.offboard_stream_ready()
    h.arm()
    assert h.set_mode(6) == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED  # armed: cannot run
    assert h.core.mode is not FlightMode.OFFBOARD


@pytest.mark.parametrize(
    ("action", "expected"),
    [
        (OffboardLossAction.POSITION, FlightMode.POSCTL),
        (OffboardLossAction.HOLD, FlightMode.AUTO_LOITER),
        (OffboardLossAction.LAND, FlightMode.AUTO_LAND),
    ],
)
def test_offboard_loss_failsafe(action: OffboardLossAction, expected: FlightMode) -> None:
    h = Harness(AutopilotConfig.ideal(offboard_loss_action=action, failsafe_action_delay_s=1.0))
    _offboard_flying(h)
    t_stop = h.t_s
    h.run(0.9)
    assert h.core.mode is FlightMode.OFFBOARD
    assert not h.core.status().failsafe_active
    t_loss = h.run_until(lambda: h.core.status().failsafe_active, 1.0)
    assert t_loss - t_stop == pytest.approx(1.0, abs=0.05)
    assert any("No offboard signal" in t for t in h.statustexts())
    t_act = h.run_until(lambda: h.core.mode is expected, 2.0)
    assert t_act - t_stop == pytest.approx(2.0, abs=0.05)
    h.run(1.1)
    assert decode_px4_custom_mode(h.last("HEARTBEAT").custom_mode) == expected.value
    if expected is FlightMode.AUTO_LAND:
        assert h.last("EXTENDED_SYS_STATE").landed_state == LandedState.LANDING
        h.run_until(lambda: not h.core.armed, 15.0)
        assert h.vehicle.state.landed
    else:
        z = h.vehicle.state.position_ned_m[2]
        h.run(3.0)
        assert h.vehicle.state.position_ned_m[2] == pytest.approx(z, abs=0.3)
        assert np.linalg.norm(h.vehicle.state.velocity_ned_mps) < 0.3
    # streaming again does not bring OFFBOARD back by itself
    h.run(1.5, lambda: h.velocity_setpoint((0.0, 0.0, 0.0)))
    if h.core.armed:
        assert h.core.mode is expected
        assert h.set_mode(6) == mavlink2.MAV_RESULT_ACCEPTED
        assert h.core.mode is FlightMode.OFFBOARD


def test_failsafe_hold_shown_during_delay_when_configured() -> None:
    h = Harness(AutopilotConfig.ideal(failsafe_hold_mode_during_delay=True, failsafe_action_delay_s=1.0))
    _offboard_flying(h)
    h.run(1.2)
    assert h.core.mode is FlightMode.AUTO_LOITER
    h.run(1.0)
    assert h.core.mode is FlightMode.POSCTL


def test_stream_back_within_delay_cancels_failsafe() -> None:
    h = Harness(AutopilotConfig.ideal(failsafe_action_delay_s=1.0))
    _offboard_flying(h)
    h.run(1.3)
    assert h.core.status().failsafe_active
    h.run(1.0, lambda: h.velocity_setpoint((0.0, 0.0, 0.0)))
    assert h.core.mode is FlightMode.OFFBOARD
    assert not h.core.status().failsafe_active


def test_nan_fields_are_ignored() -> None:
    h = Harness()
    _offboard_flying(h)
    n0 = h.core.counters["rx_setpoints"]
    # all fields NaN though not masked: PX4 says "invalid" and it is no offboard signal
    h.send(
        mavlink2.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, 0, *([math.nan] * 11)
        )
    )
    assert h.core.counters["rx_setpoints"] == n0
    assert any("invalid" in t for t in h.statustexts())
    # NaN vz with finite vx/vy: vx/vy used, vz uncontrolled (held at zero)
    h.run(4.0, lambda: h.velocity_setpoint((1.5, 0.0, math.nan)))
    s = h.vehicle.state
    assert 0.9 < s.velocity_ned_mps[0] < 1.8
    assert abs(s.velocity_ned_mps[2]) < 0.3
    assert h.core.counters["rx_errors"] == 0


def test_wrong_target_system_ignored() -> None:
    h = Harness()
    h.run(2.1)
    h.run(1.0, lambda: h.velocity_setpoint((0.0, 0.0, -1.0), target_system=42))
    assert h.core.counters["rx_setpoints"] == 0
    assert not h.core.offboard_signal_ok()
    assert h.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, target_system=42) is None
    assert not h.core.armed
    # broadcast target_system 0 is accepted for setpoints
    h.run(1.0, lambda: h.velocity_setpoint((0.0, 0.0, -1.0), target_system=0))
    assert h.core.offboard_signal_ok()


def test_body_ned_velocity_rotated_by_yaw() -> None:
    h = Harness(initial_yaw_rad=math.pi / 2)  # facing east
    _offboard_flying(h)
    h.run(
        5.0,
        lambda: h.velocity_setpoint((2.0, 0.0, 0.0), frame=mavlink2.MAV_FRAME_BODY_NED),
    )
    v = h.vehicle.state.velocity_ned_mps
    assert 1.2 < v[1] < 2.3  # body forward = east
    assert abs(v[0]) < 0.3


def test_unsupported_frame_rejected_with_statustext() -> None:
    h = Harness()
    h.velocity_setpoint((1.0, 0.0, 0.0), frame=mavlink2.MAV_FRAME_LOCAL_ENU)
    assert h.core.counters["rx_setpoints"] == 0
    assert any("unsupported" in t for t in h.statustexts())


def test_yaw_rate_mask() -> None:
    h = Harness()
    _offboard_flying(h)
    h.run(
        2.0,
        lambda: h.velocity_setpoint(
            (0.0, 0.0, 0.0), type_mask=VEL_YAWRATE_MASK, yaw_rate_radps=0.5
        ),
    )
    assert h.vehicle.state.yawspeed_radps == pytest.approx(0.5, abs=0.1)


def test_takeoff_hold_land_and_auto_disarm() -> None:
    h = Harness()
    h.run(2.1)
    assert h.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == (
        mavlink2.MAV_RESULT_ACCEPTED
    )
    assert h.core.mode is FlightMode.AUTO_TAKEOFF
    assert h.arm() == mavlink2.MAV_RESULT_ACCEPTED
    h.run(0.5)
    assert h.last("EXTENDED_SYS_STATE").landed_state == LandedState.TAKEOFF
    h.run_until(lambda: h.core.mode is FlightMode.AUTO_LOITER, 10.0)
    assert h.vehicle.state.position_ned_m[2] == pytest.approx(-2.5, abs=0.35)
    # disarm in the air without force is refused
    assert h.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0) == (
        mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    )
    assert h.command(mavlink2.MAV_CMD_NAV_LAND) == mavlink2.MAV_RESULT_ACCEPTED
    assert h.core.mode is FlightMode.AUTO_LAND
    h.run_until(lambda: h.vehicle.state.landed, 10.0)
    t_landed = h.t_s
    assert h.core.armed
    h.run_until(lambda: not h.core.armed, 3.0)
    assert h.t_s - t_landed == pytest.approx(2.0, abs=0.1)


def test_takeoff_altitude_is_amsl() -> None:
    cfg = AutopilotConfig.ideal()
    h = Harness(cfg)
    h.run(2.1)
    h.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 6), cfg.home_alt_amsl_m + 4.0)
    h.arm()
    h.run_until(lambda: h.core.mode is FlightMode.AUTO_LOITER, 10.0)
    assert h.vehicle.state.position_ned_m[2] == pytest.approx(-4.0, abs=0.35)


def test_force_disarm_in_air() -> None:
    h = Harness()
    _offboard_flying(h)
    assert h.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == (
        mavlink2.MAV_RESULT_ACCEPTED
    )
    assert not h.core.armed


def test_unknown_command_unsupported_and_autopilot_version() -> None:
    h = Harness()
    assert h.command(31337) == mavlink2.MAV_RESULT_UNSUPPORTED
    assert h.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, 148) == mavlink2.MAV_RESULT_ACCEPTED
    av = h.last("AUTOPILOT_VERSION")
    assert av.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.flight_sw_version >> 24 == 1
    assert h.command(mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == (
        mavlink2.MAV_RESULT_ACCEPTED
    )
    assert h.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, 9999) == mavlink2.MAV_RESULT_DENIED


def test_set_message_interval() -> None:
    h = Harness()
    assert h.command(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 100_000) == (
        mavlink2.MAV_RESULT_ACCEPTED
    )
    h.out.clear()
    h.run(1.0)
    n = sum(1 for m in h.out if m.get_type() == "LOCAL_POSITION_NED")
    assert 9 <= n <= 11


def test_malformed_message_counted_not_raised() -> None:
    h = Harness()

    class Weird:
        def get_type(self) -> str:
            return "COMMAND_LONG"

    h.core.handle_message(Weird(), 0.0)
    assert h.core.counters["rx_errors"] == 1
    h.core.step(0.1)


def test_global_position_about_home() -> None:
    cfg = AutopilotConfig.ideal()
    lat, _lon, alt = ned_to_geodetic(
        cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_amsl_m, np.array([111.0, 0.0, -10.0])
    )
    assert lat - cfg.home_lat_deg == pytest.approx(111.0 / 111_320.0, rel=0.01)
    # WGS-84: 111 m away the tangent plane is ~1 mm above the ellipsoid (d²/2R).
    assert alt == pytest.approx(cfg.home_alt_amsl_m + 10.0, abs=0.01)
    h = Harness(cfg)
    h.run(0.1)
    g = h.last("GLOBAL_POSITION_INT")
    assert g.lat == round(cfg.home_lat_deg * 1e7)
    assert g.relative_alt == 0


def test_status_object() -> None:
    h = Harness()
    _offboard_flying(h)
    st = h.core.status()
    assert st.mode is FlightMode.OFFBOARD
    assert st.armed
    assert st.offboard_signal_ok
    assert st.offboard_setpoint_rate_hz == pytest.approx(20.0, abs=1.5)
    assert st.landed_state is LandedState.IN_AIR
    assert st.counters["rx_setpoints"] > 50


@pytest.mark.parametrize("setpoint_period_s", [0.004, 1.0 / 120.0, 0.05])
def test_that_the_response_does_not_depend_on_the_setpoint_rate(setpoint_period_s: float) -> None:
    # A message between two physics steps used to move the clock without flying the vehicle:
    # each setpoint dropped the time since the last step (250 Hz setpoints froze it).
    def response(period_s: float) -> list[float]:
        h = Harness()
        _offboard_flying(h)  # airborne, climbing at 1 m/s
        out = []
        t_next = h.t_s
        for _ in range(250):  # 1 s of 4 ms physics steps, setpoints at their own times
            h.t_s = round(h.t_s + DT_S, 9)
            while t_next <= h.t_s + 1e-9:
                h.t_s, t_step = t_next, h.t_s  # the message arrives between two steps
                h.velocity_setpoint((3.0, 0.0, 0.0))
                h.t_s = t_step
                t_next += period_s
            h.core.step(h.t_s)
            out.append(float(h.vehicle.state.velocity_ned_mps[0]))
        return out

    np.testing.assert_allclose(response(setpoint_period_s), response(0.02), atol=0.05)
    assert response(setpoint_period_s)[-1] > 1.5  # it does accelerate toward 3 m/s
