"""The PX4 emulation over real UDP, as a real process, judged by pymavlink and by MAVSDK."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from services.mavlink_common import mavlink2, mavutil

REPO = Path(__file__).resolve().parents[2]
VEL_ONLY_MASK = 0x0DC7
OFFBOARD = (6, 0)
# The emulator imports numpy, numba kernels and pymavlink before its first HEARTBEAT: about
# 5 s on a busy 2-core machine. Generous, so that only a missing HEARTBEAT fails.
FIRST_HEARTBEAT_DEADLINE_S = 30.0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def px4_process(
    remote_port: int, *extra: str, local_port: int | None = None
) -> Iterator[subprocess.Popen[bytes]]:
    local_port = local_port or _free_udp_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.sim.px4_standalone",
            "--local-port",
            str(local_port),
            "--remote-port",
            str(remote_port),
            "--local-host",
            "127.0.0.1",
            # exact behaviours are checked here: PX4's realities off, a 1 s failsafe delay
            "--ideal",
            "--failsafe-delay",
            "1.0",
            *extra,
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=3)
        if proc.stdout is not None:
            proc.stdout.close()


def _custom(hb: Any) -> tuple[int, int]:
    return (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF


class Client:
    """A pymavlink companion following PX4's offboard guide."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=245, source_component=190, dialect="common"
        )
        self.latest: dict[str, Any] = {}
        self.texts: list[str] = []

    def close(self) -> None:
        self.conn.close()

    def pump(self, duration_s: float, tick: Callable[[], None] | None = None) -> None:
        end = time.monotonic() + duration_s
        next_tick = time.monotonic()
        while time.monotonic() < end:
            if tick is not None and time.monotonic() >= next_tick:
                tick()
                next_tick += 0.05
            msg = self.conn.recv_match(blocking=True, timeout=0.01)
            while msg is not None:
                self.latest[msg.get_type()] = msg
                if msg.get_type() == "STATUSTEXT":
                    self.texts.append(msg.text)
                msg = self.conn.recv_match(blocking=False)

    def wait(self, pred: Callable[[], bool], timeout_s: float, **kw: Any) -> None:
        end = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > end:
                raise AssertionError(f"timeout; latest: {sorted(self.latest)}")
            self.pump(0.05, **kw)

    def velocity(self, vn: float, ve: float, vd: float) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, VEL_ONLY_MASK,
            0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0,
        )  # fmt: skip

    def command(self, command: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, command, 0, *p)

    def command_ack(self, command: int, *params: float, timeout_s: float = 2.0, **kw: Any) -> int:
        self.latest.pop("COMMAND_ACK", None)
        self.command(command, *params)
        self.wait(
            lambda: "COMMAND_ACK" in self.latest and self.latest["COMMAND_ACK"].command == command,
            timeout_s,
            **kw,
        )
        return int(self.latest["COMMAND_ACK"].result)


def test_pymavlink_offboard_guide_flow() -> None:
    port = _free_udp_port()
    with px4_process(port, "--estimator-ready-delay", "1.5") as proc:
        c = Client(port)
        try:
            c.wait(lambda: "HEARTBEAT" in c.latest, FIRST_HEARTBEAT_DEADLINE_S)
            hb = c.latest["HEARTBEAT"]
            assert hb.autopilot == mavlink2.MAV_AUTOPILOT_PX4
            assert hb.type == mavlink2.MAV_TYPE_QUADROTOR
            # client announces itself so the emulator learns our address
            c.conn.mav.heartbeat_send(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0
            )
            climb = lambda: c.velocity(0.0, 0.0, -1.0)  # noqa: E731
            # 1. stream setpoints first (PX4: > 2 Hz, before switching)
            c.pump(1.5, tick=climb)
            # 2. OFFBOARD
            assert c.command_ack(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6, 0, tick=climb) == 0
            c.wait(lambda: _custom(c.latest["HEARTBEAT"]) == OFFBOARD, 2.5, tick=climb)
            # 3. arm (retry until the estimator is ready)
            end = time.monotonic() + 10.0
            while c.command_ack(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, tick=climb) != 0:
                assert time.monotonic() < end, c.texts
                c.pump(0.3, tick=climb)
            c.wait(
                lambda: c.latest["HEARTBEAT"].base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED,
                2.5,
                tick=climb,
            )
            # 4. fly by velocity
            c.pump(3.0, tick=climb)
            assert c.latest["LOCAL_POSITION_NED"].z < -1.5
            x0 = c.latest["LOCAL_POSITION_NED"].x
            c.pump(3.0, tick=lambda: c.velocity(0.0, 2.0, 0.0))
            lp = c.latest["LOCAL_POSITION_NED"]
            assert lp.y > 3.0
            assert abs(lp.x - x0) < 1.0
            assert c.latest["EXTENDED_SYS_STATE"].landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR
            # 5. stop the stream: offboard loss at 1 s, POSCTL failsafe at ~2 s
            t_stop = time.monotonic()
            c.wait(lambda: _custom(c.latest["HEARTBEAT"]) == (3, 0), 6.0)
            # ~2 s, seen on the 1 Hz heartbeat up to ~1 s later: under 4.5 s, or the failsafe
            # came late (a missing one ends the wait above at 6 s)
            assert 1.5 < time.monotonic() - t_stop < 4.5
            assert any("offboard" in t.lower() for t in c.texts)
            assert proc.poll() is None
        finally:
            c.close()


def test_garbage_does_not_kill_endpoint() -> None:
    port = _free_udp_port()
    px4_port = _free_udp_port()
    with px4_process(port, local_port=px4_port) as proc:
        c = Client(port)
        try:
            c.wait(lambda: "HEARTBEAT" in c.latest, FIRST_HEARTBEAT_DEADLINE_S)
            # from the client's own socket: PX4 follows the source address of what it gets
            for payload in (b"\xfd\x09garbage", b"\x00" * 300, os.urandom(64), b"\xfe\x05abc"):
                c.conn.port.sendto(payload, ("127.0.0.1", px4_port))
            # truncated/odd-but-valid messages
            c.conn.mav.command_long_send(1, 1, 31337, 0, 0, 0, 0, 0, 0, 0, 0)
            c.latest.pop("HEARTBEAT", None)
            c.wait(lambda: "HEARTBEAT" in c.latest, 3.0)
            assert proc.poll() is None
        finally:
            c.close()


def test_sigterm_exits_zero_within_one_second() -> None:
    port = _free_udp_port()
    with px4_process(port) as proc:
        c = Client(port)
        try:
            c.wait(lambda: "HEARTBEAT" in c.latest, FIRST_HEARTBEAT_DEADLINE_S)
        finally:
            c.close()
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=5)
        assert rc == 0
        assert time.monotonic() - t0 < 1.0


def test_mavsdk_offboard_and_loss() -> None:
    import mavsdk
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    port = _free_udp_port()

    async def scenario() -> None:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        sdk = Mavsdk(config)
        try:
            await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await sdk.first_autopilot(timeout_s=FIRST_HEARTBEAT_DEADLINE_S)
            assert system is not None, "MAVSDK found no autopilot"
            action = ActionAsync(system)
            offboard = OffboardAsync(system)
            telemetry = TelemetryAsync(system)
            end = time.monotonic() + 15.0
            while True:
                try:
                    await action.arm()
                    break
                except Exception:
                    assert time.monotonic() < end, "arming never accepted"
                    await asyncio.sleep(0.5)
            end = time.monotonic() + 3.0
            while not await telemetry.armed():  # heartbeat-driven: up to 1 s behind
                assert time.monotonic() < end, "telemetry never reported armed"
                await asyncio.sleep(0.1)
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.0, 0.0))
            # PX4's offboard guide: stream setpoints before switching (the emulation, like
            # the PX4 observation, needs >= 2 Hz of them before OFFBOARD).
            await asyncio.sleep(0.5)
            await offboard.start()
            await asyncio.sleep(3.0)
            await offboard.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
            await asyncio.sleep(3.0)
            pv = await telemetry.position_velocity_ned()
            assert pv.position.down_m < -1.5
            assert pv.position.north_m > 2.5
            assert await telemetry.flight_mode() == FlightMode.OFFBOARD
        finally:
            sdk.destroy()  # the setpoint stream stops with MAVSDK

    with px4_process(port, "--estimator-ready-delay", "1.5") as proc:
        asyncio.run(asyncio.wait_for(scenario(), 60.0))
        # MAVSDK is gone: listen on its port and watch PX4 fail safe out of OFFBOARD
        c = Client(port)
        try:
            c.wait(lambda: "HEARTBEAT" in c.latest, 3.0)
            c.wait(lambda: _custom(c.latest["HEARTBEAT"]) == (3, 0), 5.0)
            assert proc.poll() is None
        finally:
            c.close()
    assert mavsdk.__version__.startswith("4.")
