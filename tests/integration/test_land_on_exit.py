"""Every way a run ends leaves the vehicle landed: here the bridge is dead, so the run's
LandOnExit lands the PX4 emulation itself over real MAVLink/UDP (MAV_CMD_NAV_LAND on the
bridge's own address) and says so."""

from __future__ import annotations

import time

import pytest

from schemas.keys import Keys
from services.mavlink_common import mavlink2
from services.run.landing import LandingOutcome, LandOnExit
from services.run.live import LiveView
from tests.integration.test_px4_emulation_mavlink import Client, _free_udp_port, px4_process

pytestmark = pytest.mark.integration


def fly_up_and_abandon(port: int) -> None:
    """A companion takes off in OFFBOARD, then goes silent: PX4's offboard-loss failsafe
    leaves the vehicle hovering in the air, as after a bridge's death."""
    c = Client(port)
    try:
        c.wait(lambda: "HEARTBEAT" in c.latest, 10.0)
        c.pump(1.2, tick=lambda: c.velocity(0, 0, 0))
        c.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        c.pump(0.5, tick=lambda: c.velocity(0, 0, 0))
        deadline = time.monotonic() + 20.0
        while not c.latest["HEARTBEAT"].base_mode & 128:
            assert time.monotonic() < deadline, f"never armed: {c.texts[-3:]}"
            c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            c.pump(0.5, tick=lambda: c.velocity(0, 0, 0))
        c.pump(3.0, tick=lambda: c.velocity(0, 0, -2.0))
        alt = -c.latest["LOCAL_POSITION_NED"].z
        assert alt > 3.0, f"only at {alt:.1f} m"
    finally:
        c.close()


def test_that_a_run_whose_bridge_is_dead_lands_the_vehicle_itself(zsession) -> None:
    port = _free_udp_port()
    with px4_process(port, "--estimator-ready-delay", "1.0"):
        fly_up_and_abandon(port)
        time.sleep(1.5)  # PX4's offboard loss: it holds in the air
        taken_over: list[bool] = []
        lander = LandOnExit(
            zsession, Keys("landtest"), None, LiveView(), "test",
            autopilot_url=f"udpin:127.0.0.1:{port}",
            bridge_running=lambda: False,
            take_over=lambda: taken_over.append(True),
            deadline_s=60.0,
        )
        with lander:
            pass
        assert taken_over == [True]
        assert lander.outcome is LandingOutcome.LANDED, lander.report()
        assert lander.report()["via"] == "mavlink"
        assert "bridge dead" in lander.report()["detail"]
        # Really on the ground and disarmed, by the autopilot's own word.
        c = Client(port)
        try:
            c.pump(2.0)
            assert not c.latest["HEARTBEAT"].base_mode & 128
            assert c.latest["EXTENDED_SYS_STATE"].landed_state == 1
        finally:
            c.close()


def test_that_an_error_exit_still_lands_and_does_not_swallow_the_error(zsession) -> None:
    port = _free_udp_port()
    with px4_process(port, "--estimator-ready-delay", "1.0"):
        fly_up_and_abandon(port)
        lander = LandOnExit(
            zsession, Keys("landtest2"), None, LiveView(), "test",
            skip_if_ok=True,  # --no-land: only a clean run may leave it flying
            autopilot_url=f"udpin:127.0.0.1:{port}",
            bridge_running=lambda: False,
            take_over=lambda: None,
            deadline_s=60.0,
        )
        with pytest.raises(RuntimeError, match="boom"), lander:
            raise RuntimeError("boom")
        assert lander.outcome is LandingOutcome.LANDED
        assert lander.error is not None and "boom" in lander.error
