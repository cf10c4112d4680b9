"""PX4's realities in the emulation (measured on PX4 v1.15.4 SITL, docs/px4.md), each shown to
break the assumption that issue 12 found in the product, so the fast tier catches it again.

Every test drives the pure emulation core (AutopilotConfig's defaults: realities on) and feeds
what it sends through the product's own pure code where there is one.
"""

from __future__ import annotations

import math
import os
import random

import numpy as np
import pymap3d
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2

from services.mavlink_bridge.clock import BootClock
from services.mavlink_bridge.frame import origin_from_home_position
from services.mavlink_bridge.params import decode_value
from services.sim.autopilot import (
    AutopilotConfig,
    FlightMode,
    Px4AutopilotCore,
    ned_to_geodetic,
)
from services.sim.vehicle import MulticopterModel

# What the product assumed before issue 12 (and what these tests show to be wrong).
OLD_CONSTANT_HOME = (47.397742, 8.545594, 488.0)  # SimConfig's PX4 "default" home
SENSOR_INPUT_DEADLINE_S = 0.8  # the filter drops inputs older than this (docs/deploy.md)


class Core:
    """The emulation core with an outbox log; time in seconds since boot."""

    def __init__(self, config: AutopilotConfig | None = None) -> None:
        self.core = Px4AutopilotCore(MulticopterModel(seed=3), config or AutopilotConfig())
        self.t = 0.0
        self.sent: list[tuple[float, object]] = []
        self.last: dict[str, object] = {}

    def run(self, seconds: float, dt: float = 0.02, each: object = None) -> None:
        end = self.t + seconds
        while self.t < end - 1e-9:
            if callable(each):
                each(self)  # at the current time: handling a message advances the core's clock
            self.t = min(end, self.t + dt)
            self.core.step(self.t)
            out = self.core.take_outgoing()
            self.sent.extend((self.t, m) for m in out)
            self.last.update((m.get_type(), m) for m in out)

    def send(self, msg: object) -> list[object]:
        msg.pack(mavlink2.MAVLink(None, srcSystem=255, srcComponent=190))  # sets the header
        self.core.handle_message(msg, self.t)
        out = self.core.take_outgoing()
        self.sent.extend((self.t, m) for m in out)
        return out

    def of(self, kind: str) -> list[tuple[float, object]]:
        return [(t, m) for t, m in self.sent if m.get_type() == kind]

    def command(self, command: int, *params: float) -> int:
        p = [*params, *([0.0] * (7 - len(params)))]
        out = self.send(mavlink2.MAVLink_command_long_message(1, 1, command, 0, *p))
        return next(m.result for m in out if m.get_type() == "COMMAND_ACK")

    def velocity(self, vn: float, ve: float, vd: float) -> None:
        self.send(mavlink2.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, 0b0000_1101_1100_0111,
            0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0))

    def fly_offboard_to(self, up_m: float) -> None:
        """Arm when PX4 allows it, OFFBOARD, climb at 1.5 m/s until ``up_m`` (truth)."""
        while self.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1) != 0:
            self.run(0.5)
        self.run(1.0, each=lambda c: c.velocity(0, 0, -1.5))
        assert self.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6) == 0
        while -self.core.vehicle.state.position_ned_m[2] < up_m:
            self.run(0.2, each=lambda c: c.velocity(0, 0, -1.5))
        self.run(2.0, each=lambda c: c.velocity(0, 0, 0))


def test_that_the_emulated_home_is_sih_s_and_a_constant_home_puts_the_follower_thousands_of_km_away() -> None:
    c = Core()
    c.run(3.0)
    assert c.send(mavlink2.MAVLink_command_long_message(
        1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
        0, 0, 0, 0, 0, 0))
    home = c.of("HOME_POSITION")[-1][1]
    # SIH's default home, and home is a local position (where the estimate was), not (0, 0, 0)
    assert home.latitude / 1e7 == pytest.approx(45.467116, abs=1e-4)
    assert home.longitude / 1e7 == pytest.approx(-73.757837, abs=1e-4)
    assert (home.x, home.y, home.z) != (0.0, 0.0, 0.0)
    # The follower's true state as SIH's HIL_STATE_QUATERNION carries it (geodetic).
    truth = np.array([12.0, -7.0, -10.0])
    cfg = c.core.config
    lat, lon, alt = ned_to_geodetic(cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_amsl_m, truth)
    # Converted against the old constant home: the follower is on another continent.
    far = np.array(pymap3d.geodetic2ned(lat, lon, alt, *OLD_CONSTANT_HOME))
    assert np.linalg.norm(far) > 5.0e6
    # Converted against the origin the bridge derives from HOME_POSITION: where it is.
    origin = origin_from_home_position(home.latitude, home.longitude, home.altitude,
                                       home.x, home.y, home.z)
    assert origin is not None
    near = np.array(pymap3d.geodetic2ned(lat, lon, alt, origin.latitude_deg,
                                         origin.longitude_deg, origin.altitude_amsl_m))
    assert np.linalg.norm(near - truth) < 0.05


def test_that_the_emulated_clock_runs_slow_so_a_min_offset_mapping_ages_telemetry_past_the_deadline() -> None:
    c = Core()
    c.run(70.0, dt=0.25)  # on the ground: cheap; one LOCAL_POSITION_NED per step
    lp = c.of("LOCAL_POSITION_NED")
    assert len(lp) > 250
    boot_s = np.array([m.time_boot_ms / 1000.0 for _, m in lp])
    host_s = np.array([t for t, _ in lp])
    rate = np.polyfit(host_s, boot_s, 1)[0]
    assert rate == pytest.approx(AutopilotConfig().clock_rate, abs=2e-3)
    assert rate < 0.99  # PX4's SIH ran 1.3-1.9 % slow

    rng = random.Random(1)
    unix0 = 1.8e9
    old_min_offset = math.inf
    old_age = new_age = 0.0
    clock = BootClock()
    for (t, m) in lp:
        received = unix0 + t + rng.uniform(0.0, 0.02)  # network and scheduling jitter
        boot = m.time_boot_ms / 1000.0
        # the bridge before issue 12: the smallest offset ever seen, rate assumed 1
        old_min_offset = min(old_min_offset, received - boot)
        old_age = received - (boot + old_min_offset)
        new_age = received - clock.to_unix(m.time_boot_ms, received)
    # After a minute the old mapping stamps fresh telemetry as older than the filter accepts
    # (the stale-state brake of the issue); the product's clock model keeps it fresh.
    assert old_age > SENSOR_INPUT_DEADLINE_S
    assert abs(new_age) < 0.05


def test_that_the_emulated_px4_answers_timesync_with_its_own_slow_clock() -> None:
    c = Core()
    c.run(20.0, dt=0.05)
    out = c.send(mavlink2.MAVLink_timesync_message(0, 123456789))
    ts = [m for m in out if m.get_type() == "TIMESYNC"]
    assert len(ts) == 1 and ts[0].ts1 == 123456789
    assert ts[0].tc1 / 1e9 == pytest.approx(20.0 * AutopilotConfig().clock_rate, abs=1e-3)
    assert not [m for m in c.send(mavlink2.MAVLink_timesync_message(5, 6))
                if m.get_type() == "TIMESYNC"]  # a reply is not a request


def test_that_the_emulated_estimate_is_not_the_truth_and_drifts_before_the_estimator_is_ready() -> None:
    cfg = AutopilotConfig(estimator_ready_delay_s=20.0)
    c = Core(cfg)
    errs: list[tuple[float, np.ndarray]] = []

    def record(core: Core) -> None:
        m = core.last.get("LOCAL_POSITION_NED")
        if m is not None:
            est = np.array([m.x, m.y, m.z])
            errs.append((core.t, est - core.core.vehicle.state.position_ned_m))

    c.run(19.5, each=record)
    before = np.linalg.norm(errs[-1][1][:2])
    # dead-reckoning before the fix: metres off, growing
    assert before > 0.8 * cfg.prefix_drift_mps * 19.0
    c.run(1.0)
    errs.clear()
    c.fly_offboard_to(8.0)
    c.run(15.0, dt=0.05, each=lambda k: (k.velocity(0, 0, 0), record(k)))
    e = np.array([v for t, v in errs if t > 25.0])
    assert len(e) > 100
    # reset at the fix; then off by up to the configured amplitudes, never equal to the truth
    assert np.max(np.abs(e[:, :2])) <= cfg.estimate_error_xy_m + 0.1
    assert np.max(np.abs(e[:, 2])) <= cfg.estimate_error_z_m + 0.1
    assert np.max(np.linalg.norm(e, axis=1)) > 0.3
    # ...and slowly varying (over a long flight: the model itself): < 0.1 m/s apparent drift
    rates = [np.linalg.norm(c.core.estimate_error_ned_m(t)[1]) for t in np.arange(21, 600, 0.5)]
    assert max(rates) < 0.1
    errors = [c.core.estimate_error_ned_m(t)[0] for t in np.arange(21, 600, 0.5)]
    assert max(abs(e[2]) for e in errors) > 0.9 * cfg.estimate_error_z_m


def test_that_the_emulated_px4_refuses_arming_with_only_an_ack_until_the_estimator_is_ready() -> None:
    c = Core(AutopilotConfig(estimator_ready_delay_s=8.0))
    c.run(1.0)
    assert c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == (
        mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)
    assert not [m for _, m in c.of("STATUSTEXT") if "Arming denied" in m.text]
    c.run(7.5)
    assert c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink2.MAV_RESULT_ACCEPTED


def test_that_the_emulated_px4_holds_its_parameters_and_flies_what_the_bridge_sets() -> None:
    c = Core()

    def read(name: str) -> tuple[float, int]:
        out = c.send(mavlink2.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        (m,) = [m for m in out if m.get_type() == "PARAM_VALUE"]
        assert m.param_id == name
        return decode_value(m.param_value, m.param_type), m.param_type

    # PX4 v1.15.4's values as read from SITL, INT32 sent bytewise (the bridge's decoder)
    assert read("COM_OF_LOSS_T") == (1.0, mavlink2.MAV_PARAM_TYPE_REAL32)
    assert read("COM_FAIL_ACT_T") == (5.0, mavlink2.MAV_PARAM_TYPE_REAL32)
    assert read("COM_OBL_RC_ACT") == (0.0, mavlink2.MAV_PARAM_TYPE_INT32)
    assert read("MAV_SYS_ID") == (1.0, mavlink2.MAV_PARAM_TYPE_INT32)
    assert read("SIH_LOC_LAT0") == (454671160.0, mavlink2.MAV_PARAM_TYPE_INT32)
    assert read("MPC_XY_VEL_MAX")[0] == 12.0
    assert not c.send(mavlink2.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1))
    # PARAM_SET is answered with the value now held, and the behaviour follows it
    out = c.send(mavlink2.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 0.5,
                                                    mavlink2.MAV_PARAM_TYPE_REAL32))
    assert [m.param_value for m in out if m.get_type() == "PARAM_VALUE"] == [0.5]
    assert c.core.config.offboard_loss_timeout_s == 0.5
    c.fly_offboard_to(2.0)
    t_stop = c.t
    while c.core.mode is FlightMode.OFFBOARD:
        c.run(0.02)
    assert c.t - t_stop < 0.5 + c.core.config.failsafe_action_delay_s + 0.1


def test_that_the_emulated_px4_stays_in_the_air_when_the_offboard_stream_stops() -> None:
    # The vehicle is only landed at the end if the product lands it (fault 4 of issue 12).
    c = Core()
    c.fly_offboard_to(4.0)
    c.run(12.0, dt=0.05)
    s = c.core.status()
    assert s.armed and s.mode is FlightMode.POSCTL
    assert -c.core.vehicle.state.position_ned_m[2] > 3.0
