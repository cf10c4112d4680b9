"""``safefollow service sim`` as a real process: truth on zenoh, its PX4 emulation flown by a
real MAVLink client (MAVSDK's C++ library and pymavlink), several pairs, and SIGTERM.

Tolerances are for a 2-core machine shared with other test runs: rates are judged on the
sample stamps over a 2 s window (a scheduling hiccup may skip a tick of the 100 Hz loop,
which the service's loop drops rather than bunches, so a few percent below 100 Hz is still a
healthy sim), and motion is judged on metres, not centimetres.
"""

from __future__ import annotations

import asyncio
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from schemas import Keys, TargetState, VehicleState, decode
from services.mavlink_common import mavlink2, mavutil
from services.sim.autopilot import AutopilotConfig
from tests.support import ServiceProcess, free_port, wait_for

KEYS = Keys()
MAIN_OFFBOARD = 6


def free_udp_ports(pairs: int) -> tuple[int, int]:
    """(local, remote) base ports such that local+10*i and remote+i are free for every pair."""
    for _ in range(50):
        local, remote = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
        wanted = [local + 10 * i for i in range(pairs)] + [remote + i for i in range(pairs)]
        if len(set(wanted)) != len(wanted) or max(wanted) > 65535:
            continue
        try:
            socks = []
            for port in wanted:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("0.0.0.0", port))
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
        return local, remote
    raise RuntimeError("no free UDP port range")


def sim_process(
    tmp_path: Path, endpoint: str, local: int, remote: int, *extra: str, name: str = "sim"
) -> ServiceProcess:
    return ServiceProcess(
        ["service", "sim", "--scenario", "turns", "--mavlink-local-port", str(local),
         "--mavlink-remote", f"127.0.0.1:{remote}", "--connect", endpoint,
         "--log-format", "text", *extra],
        tmp_path / f"{name}.log",
    )  # fmt: skip


class TruthWatch:
    """Every ``truth`` sample on zenoh, by vehicle, with its arrival time."""

    def __init__(self, session: zenoh.Session) -> None:
        self._lock = threading.Lock()
        self.samples: dict[str, list[tuple[float, VehicleState]]] = {}
        self._sub = session.declare_subscriber(KEYS.truth("*"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        state = decode(sample.payload.to_bytes(), VehicleState, encoding=str(sample.encoding))
        with self._lock:
            self.samples.setdefault(state.vehicle, []).append((time.monotonic(), state))

    def of(self, vehicle: str) -> list[tuple[float, VehicleState]]:
        with self._lock:
            return list(self.samples.get(vehicle, ()))

    def latest(self, vehicle: str) -> VehicleState | None:
        with self._lock:
            got = self.samples.get(vehicle)
            return got[-1][1] if got else None

    def close(self) -> None:
        self._sub.undeclare()


@pytest.fixture
def truth(zsession: zenoh.Session) -> Iterator[TruthWatch]:
    watch = TruthWatch(zsession)
    try:
        yield watch
    finally:
        watch.close()


def rate_hz(samples: list[tuple[float, VehicleState]], since_unix: float, window_s: float) -> float:
    """Samples per second whose stamp (the sim's clock) lies in [since, since + window): a
    stall of this test's process delays arrivals, never stamps, so it cannot bunch or thin
    the count."""
    n = sum(1 for _, s in samples if since_unix <= s.stamp < since_unix + window_s)
    return n / window_s


def speed(state: VehicleState) -> float:
    return math.hypot(*state.velocity_ned_mps)


class MavClient:
    """A pymavlink companion on the port the sim sends to (PX4's onboard link, 14540)."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=245, source_component=190, dialect="common"
        )
        self.latest: dict[tuple[int, str], Any] = {}
        self.texts: list[str] = []

    def close(self) -> None:
        self.conn.close()

    def pump(self, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            msg = self.conn.recv_match(blocking=True, timeout=0.01)
            while msg is not None:
                if msg.get_type() != "BAD_DATA":
                    self.latest[(msg.get_srcSystem(), msg.get_type())] = msg
                    if msg.get_type() == "STATUSTEXT":
                        self.texts.append(msg.text)
                msg = self.conn.recv_match(blocking=False)

    def wait(self, pred: Callable[[], Any], timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > end:
                raise AssertionError(f"timed out waiting for {what}; seen {sorted(self.latest)}")
            self.pump(0.05)


def custom_main_mode(hb: Any) -> int:
    return (hb.custom_mode >> 16) & 0xFF


# ---------------------------------------------------------------------------------------------


def test_sim_publishes_truth_of_both_vehicles_at_100_hz(
    tmp_path: Path, zenoh_endpoint: str, truth: TruthWatch
) -> None:
    local, remote = free_udp_ports(1)
    with sim_process(tmp_path, zenoh_endpoint, local, remote) as sim:
        wait_for(lambda: truth.of("follower") and truth.of("target"), 20, "truth of both")
        time.sleep(0.5)  # past start-up (session open, first ticks)
        # 100 Hz nominal, judged on 2 s windows of stamps. The sim's loop skips (and counts) a tick that
        # falls a whole 10 ms period behind rather than bunching it, so CPU starvation by other
        # processes shows up as a lower rate: measured 88-100 Hz at load average 6-7 on the
        # 2 shared cores. The bar: one window of up to three at >= 95 Hz (the sim can keep
        # 100 Hz), none below 75 Hz (starvation degrades it gracefully), none above 105 Hz.
        rates: list[dict[str, float]] = []
        t_first = time.monotonic()
        for _ in range(3):
            t0 = time.time()
            time.sleep(2.05)
            wait_for(lambda t0=t0: all(any(s.stamp >= t0 + 2.0 for _, s in truth.of(v))
                                       for v in ("follower", "target")),
                     2.0, "truth stamped past the window")
            rates.append({v: rate_hz(truth.of(v), t0, 2.0) for v in ("follower", "target")})
            if min(rates[-1].values()) >= 95.0:
                break
        print(f"truth rates over 2 s windows: {rates}")
        assert any(min(r.values()) >= 95.0 for r in rates), (rates, sim.log_text()[-2000:])
        assert all(75.0 <= hz <= 105.0 for r in rates for hz in r.values()), rates
        window = [s for t, s in truth.of("target") if t >= t_first]
        seqs = [s.seq for s in window]
        assert seqs == sorted(seqs), "truth seq must increase"
        # on the ground, disarmed: the target waits at its start point
        assert {s.mode for s in window} == {TargetState.WAITING}
        assert len({s.position_ned_m for s in window}) == 1
        follower = [s for t, s in truth.of("follower") if t >= t_first]
        assert all(s.armed is False and s.landed_state == "on_ground" for s in follower)
        assert all(abs(s.position_ned_m[2]) < 0.05 and speed(s) < 0.05 for s in follower)
        # truth is the vehicle's stamp, not a stale one: within a few ms of now
        age_s = time.time() - follower[-1].stamp
        assert -0.05 < age_s < 0.5, age_s
        rc, _ = sim.terminate(timeout_s=5)
        assert rc == 0, sim.log_text()[-2000:]


def test_mavsdk_flies_the_sim_and_offboard_loss_fails_safe(
    tmp_path: Path, zenoh_endpoint: str, truth: TruthWatch
) -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync

    local, remote = free_udp_ports(1)
    seen: dict[str, Any] = {}

    async def fly() -> None:
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await sdk.add_any_connection(f"udpin://127.0.0.1:{remote}")
            system = await sdk.first_autopilot(timeout_s=15.0)
            assert system is not None, "MAVSDK found no autopilot"
            action, offboard = ActionAsync(system), OffboardAsync(system)
            telemetry = TelemetryAsync(system)
            # the estimator needs 1 s (flag below); PX4 denies arming until then
            end = time.monotonic() + 15.0
            while True:
                try:
                    await action.arm()
                    break
                except Exception:
                    assert time.monotonic() < end, "arming never accepted"
                    await asyncio.sleep(0.3)
            seen["armed_after_s"] = time.monotonic() - t_start
            end = time.monotonic() + 3.0
            while not await telemetry.armed():
                assert time.monotonic() < end, "telemetry never reported armed"
                await asyncio.sleep(0.1)
            # PX4's offboard guide: stream setpoints (> 2 Hz) before switching. MAVSDK streams
            # from set_velocity_ned() on; the emulation wants >= 2 in the last second, so give
            # it 0.5 s of stream (start() right away can race with the second setpoint).
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -2.0, 0.0))
            await asyncio.sleep(0.5)
            await offboard.start()
            wait_for(lambda: (s := truth.latest("follower")) and s.mode == "OFFBOARD", 3,
                     "truth mode OFFBOARD")  # fmt: skip
            await asyncio.sleep(3.0)
            climbed = truth.latest("follower")
            assert climbed is not None
            seen["climb"] = climbed
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 3.0, 0.0, 0.0))
            await asyncio.sleep(3.0)
            seen["east"] = truth.latest("follower")
            pv = await telemetry.position_velocity_ned()
            seen["mavsdk_pv"] = pv
            seen["mavsdk_mode"] = await telemetry.flight_mode()
            seen["mavsdk_landed"] = await telemetry.landed_state()
            seen["mavsdk_attitude"] = await telemetry.attitude_euler()
        finally:
            sdk.destroy()  # the setpoint stream stops with MAVSDK: an offboard loss
            seen["stopped_mono"] = time.monotonic()

    with sim_process(
        tmp_path, zenoh_endpoint, local, remote, "--estimator-ready-delay", "1.0"
    ) as sim:
        wait_for(lambda: truth.of("follower"), 20, "follower truth")
        t_start = time.monotonic()
        asyncio.run(asyncio.wait_for(fly(), 60.0))
        # climbing at 2 m/s for 3 s (PX4-like lag and jerk limits): well above 3 m, going up
        climb = seen["climb"]
        assert -climb.position_ned_m[2] > 3.0, climb
        assert climb.velocity_ned_mps[2] < -1.5, climb
        assert climb.armed and climb.landed_state == "in_air"
        # then east at 3 m/s for 3 s: truth velocity follows the command, no drift north.
        # PX4's velocity loop against SIH drag is slow past its fast first half (50 % in
        # 0.5 s, 90 % only after ~5-8 s: see services/sim/vehicle.py), so >= 60 % after 3 s.
        east = seen["east"]
        assert 1.8 < east.velocity_ned_mps[1] < 3.3, east
        assert abs(east.velocity_ned_mps[0]) < 0.3 and abs(east.velocity_ned_mps[2]) < 0.3
        assert east.position_ned_m[1] > 3.0 and abs(east.position_ned_m[0]) < 1.0  # ~4.6 m
        # MAVSDK read the same flight from LOCAL_POSITION_NED / HEARTBEAT / EXTENDED_SYS_STATE
        # / ATTITUDE
        pv = seen["mavsdk_pv"]
        assert pv.position.east_m == pytest.approx(east.position_ned_m[1], abs=1.5)
        assert seen["mavsdk_mode"] == FlightMode.OFFBOARD
        assert seen["mavsdk_landed"] == LandedState.IN_AIR
        assert all(math.isfinite(v) for v in (seen["mavsdk_attitude"].roll_deg,
                                               seen["mavsdk_attitude"].yaw_deg))
        # Offboard loss: no setpoint for COM_OF_LOSS_T (1 s), then the failsafe action after
        # its delay (1 s): the mode leaves OFFBOARD ~2 s after the stream stopped.
        left = wait_for(
            lambda: next((t for t, s in truth.of("follower")
                          if t > seen["stopped_mono"] and s.mode != "OFFBOARD"), None),
            5.0, "truth mode leaving OFFBOARD",
        )  # fmt: skip
        loss_s = left - seen["stopped_mono"]
        assert 0.8 < loss_s < 3.5, f"left OFFBOARD {loss_s:.2f} s after the stream stopped"
        # ...and holds position: speed to ~0, still in the air, still armed
        wait_for(lambda: speed(truth.latest("follower")) < 0.2, 6.0, "follower holding")
        held = truth.latest("follower")
        assert held.armed and held.landed_state == "in_air" and -held.position_ned_m[2] > 3.0
        # pymavlink on the same port: the heartbeat says it, with PX4's telemetry streams
        c = MavClient(remote)
        try:
            c.wait(lambda: (1, "HEARTBEAT") in c.latest, 3.0, "HEARTBEAT")
            hb = c.latest[(1, "HEARTBEAT")]
            assert custom_main_mode(hb) != MAIN_OFFBOARD
            assert hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
            for kind in ("LOCAL_POSITION_NED", "ATTITUDE", "EXTENDED_SYS_STATE", "SYS_STATUS"):
                c.wait(lambda kind=kind: (1, kind) in c.latest, 3.0, kind)
            lp = c.latest[(1, "LOCAL_POSITION_NED")]
            # PX4's estimate (LOCAL_POSITION_NED) is off the truth by the emulated error
            err_xy_m = AutopilotConfig().estimate_error_xy_m
            assert lp.y == pytest.approx(held.position_ned_m[1], abs=0.5 + err_xy_m)
            assert c.latest[(1, "EXTENDED_SYS_STATE")].landed_state == (
                mavlink2.MAV_LANDED_STATE_IN_AIR
            )
        finally:
            c.close()
        print(f"armed {seen['armed_after_s']:.2f} s after start; "
              f"left OFFBOARD {loss_s:.2f} s after the stream stopped")  # fmt: skip
        assert sim.proc.poll() is None
        rc, _ = sim.terminate()
        assert rc == 0


def test_two_pairs_have_their_own_endpoints_and_truths(
    tmp_path: Path, zenoh_endpoint: str, truth: TruthWatch
) -> None:
    local, remote = free_udp_ports(2)
    with sim_process(tmp_path, zenoh_endpoint, local, remote, "--pairs", "2") as sim:
        names = ("follower", "target", "follower-2", "target-2")
        wait_for(lambda: all(truth.of(n) for n in names), 20, "truth of both pairs")
        time.sleep(0.5)
        t0 = time.time()
        time.sleep(1.1)
        wait_for(lambda: all(any(s.stamp >= t0 + 1.0 for _, s in truth.of(n)) for n in names),
                 2.0, "truth stamped past the window")
        for n in names:
            # every vehicle published by the one loop (the 100 Hz bar is the test above;
            # here >= 75 Hz, the same floor for a loaded machine)
            hz = rate_hz(truth.of(n), t0, 1.0)
            assert hz >= 75.0, f"{n} truth at {hz:.1f} Hz"
        # pair 2 lives 30 m east of pair 1 so they do not share airspace
        f1, f2 = truth.latest("follower"), truth.latest("follower-2")
        assert f1 is not None and f2 is not None
        assert f2.position_ned_m[1] - f1.position_ned_m[1] == pytest.approx(30.0)
        # pair i: local port local+10i, sends to remote+i, system id 1+i
        clients = [MavClient(remote), MavClient(remote + 1)]
        try:
            for i, c in enumerate(clients):
                c.wait(lambda c=c: any(k[1] == "HEARTBEAT" for k in c.latest), 5.0, "HEARTBEAT")
                assert {sysid for sysid, _ in c.latest} == {1 + i}, sorted(c.latest)
                hb = c.latest[(1 + i, "HEARTBEAT")]
                assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
            # each endpoint answers on its own local port: ask each one for its version
            for i, c in enumerate(clients):
                c.conn.mav.command_long_send(
                    1 + i, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                    mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0,
                )  # fmt: skip
                c.wait(lambda c=c, i=i: (1 + i, "AUTOPILOT_VERSION") in c.latest, 3.0,
                       "AUTOPILOT_VERSION")  # fmt: skip
                assert c.latest[(1 + i, "COMMAND_ACK")].result == mavlink2.MAV_RESULT_ACCEPTED
        finally:
            for c in clients:
                c.close()
        rc, took_s = sim.terminate(timeout_s=5)
        assert rc == 0, sim.log_text()[-2000:]
        assert took_s < 1.0, f"SIGTERM took {took_s:.2f} s with two pairs"


def test_sigterm_exits_zero_within_one_second(
    tmp_path: Path, zenoh_endpoint: str, truth: TruthWatch
) -> None:
    local, remote = free_udp_ports(1)
    with sim_process(tmp_path, zenoh_endpoint, local, remote) as sim:
        wait_for(lambda: truth.of("follower"), 20, "follower truth")
        # with a MAVLink client talking to it, so the endpoint thread is busy too
        c = MavClient(remote)
        try:
            c.wait(lambda: (1, "HEARTBEAT") in c.latest, 5.0, "HEARTBEAT")
            c.conn.mav.heartbeat_send(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0
            )
            rc, took_s = sim.terminate(timeout_s=5)
        finally:
            c.close()
        assert rc == 0, sim.log_text()[-2000:]
        assert took_s < 1.0, f"SIGTERM took {took_s:.2f} s"
        n = len(truth.of("follower"))
        time.sleep(0.3)
        assert len(truth.of("follower")) == n, "truth still published after exit"
        assert "stopped" in sim.log_text()
