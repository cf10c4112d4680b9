"""The bridge's phase travels as a typed ServiceStatus field, not as text in the detail.

A real bridge shell (its MAVLink port open on loopback, no autopilot behind it) and a real
zenoh runtime; a subscriber of the test decodes what the bridge publishes.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator

import msgpack
import pytest
import zenoh

from schemas import BridgePhase, ServiceState, ServiceStatus, decode
from services.mavlink_bridge.config import BridgeServiceConfig
from services.mavlink_bridge.service import MavlinkBridge
from services.runtime import RuntimeSettings, ServiceRuntime, ZenohSettings
from tests.support import free_port

# Peers meet through the router: the first samples may precede the route, hence a deadline.
DELIVERY_DEADLINE_S = 10.0


class StatusInbox:
    """Every ServiceStatus published on one key, decoded."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.items: list[ServiceStatus] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.items.append(decode(sample.payload.to_bytes(), ServiceStatus))

    def wait_for(self, seen: Callable[[ServiceStatus], bool], poke: Callable[[], None]) -> None:
        deadline = time.monotonic() + DELIVERY_DEADLINE_S
        while time.monotonic() < deadline:
            with self._lock:
                if any(seen(s) for s in self.items):
                    return
            poke()
            time.sleep(0.05)
        with self._lock:
            got = [(s.state, s.bridge_phase, s.detail) for s in self.items]
        pytest.fail(f"no such status arrived; got {got}")

    def close(self) -> None:
        self._sub.undeclare()


def _settings(endpoint: str, instance: str, status_period_s: float = 0.2) -> RuntimeSettings:
    return RuntimeSettings(
        instance=instance,
        status_period_s=status_period_s,
        zenoh=ZenohSettings(listen=("tcp/127.0.0.1:0",), connect=(endpoint,)),
    )


@pytest.fixture
def bridge(zenoh_endpoint: str) -> Iterator[tuple[MavlinkBridge, ServiceRuntime]]:
    cfg = BridgeServiceConfig(autopilot=f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}")
    with ServiceRuntime(
        "mavlink-bridge", _settings(zenoh_endpoint, "bridge"), install_signals=False
    ) as rt:
        b = MavlinkBridge(cfg, rt)
        try:
            yield b, rt
        finally:
            b.close()


def test_that_the_bridge_status_carries_its_phase_as_a_typed_field(
    bridge: tuple[MavlinkBridge, ServiceRuntime], zsession: zenoh.Session
) -> None:
    b, rt = bridge
    inbox = StatusInbox(zsession, rt.keys.status(rt.scope, rt.service))
    try:
        # No autopilot heard: the bridge says it is connecting, in the field, not the text.
        inbox.wait_for(
            lambda s: s.bridge_phase is BridgePhase.CONNECTING, lambda: b.tick(time.monotonic())
        )
        # The operator's land while disarmed takes it to LANDED: the next status says so.
        b.sm.request_land()
        inbox.wait_for(
            lambda s: s.bridge_phase is BridgePhase.LANDED and s.state is ServiceState.OK,
            lambda: b.tick(time.monotonic()),
        )
        landed = next(s for s in inbox.items if s.bridge_phase is BridgePhase.LANDED)
        assert "phase" not in landed.detail  # the text is for people; the phase is typed
        assert landed.detail == "land requested while disarmed"
    finally:
        inbox.close()


def test_that_a_change_of_phase_alone_publishes_a_status(
    zenoh_endpoint: str, zsession: zenoh.Session
) -> None:
    # No periodic status within the test: only a change publishes.
    settings = _settings(zenoh_endpoint, "rt", status_period_s=60.0)
    with ServiceRuntime("mavlink-bridge", settings, install_signals=False) as rt:
        inbox = StatusInbox(zsession, rt.keys.status(rt.scope, rt.service))
        warm = iter(range(1_000_000))
        try:
            inbox.wait_for(  # the route is up
                lambda s: s.detail.startswith("warm"),
                lambda: rt.set_state(ServiceState.OK, f"warm {next(warm)}"),
            )
            rt.set_state(ServiceState.OK, "same text", bridge_phase=BridgePhase.FOLLOW)
            rt.set_state(ServiceState.OK, "same text", bridge_phase=BridgePhase.HOLD)
            inbox.wait_for(lambda s: s.bridge_phase is BridgePhase.HOLD, lambda: None)
            assert any(s.bridge_phase is BridgePhase.FOLLOW for s in inbox.items)
            assert rt.status_fields["bridge_phase"] is BridgePhase.HOLD
        finally:
            inbox.close()


def test_that_a_detail_changing_every_tick_is_said_once_a_second_and_its_last_value_is_said(
    zenoh_endpoint: str, caplog: pytest.LogCaptureFixture
) -> None:
    # A held take-off's detail counts ("held 3 s (it clears 0.12 of 1.50 m/s)") and changed
    # every tick: 50 log lines and statuses a second.
    settings = _settings(zenoh_endpoint, "rt", status_period_s=0.3)
    with caplog.at_level("INFO"), ServiceRuntime(
        "mavlink-bridge", settings, install_signals=False
    ) as rt:
        for k in range(50):  # well inside one status period (0.3 s): no periodic say between
            rt.set_state(ServiceState.OK, f"count {k}")
        said_now = [r.getMessage() for r in caplog.records if "count" in r.getMessage()]
        assert said_now == ["state ok count 0"]  # the first at once, the rest held back
        deadline = time.monotonic() + 2.0  # the periodic status says the one held back
        while time.monotonic() < deadline and not any(
            r.getMessage() == "state ok count 49" for r in caplog.records
        ):
            time.sleep(0.05)
        said = [r.getMessage() for r in caplog.records if "count" in r.getMessage()]
        assert said == ["state ok count 0", "state ok count 49"]
        # A change of state is said at once, whatever the detail did.
        rt.set_state(ServiceState.DEGRADED, "count 50")
        assert caplog.records[-1].getMessage() == "state degraded count 50"


def test_that_a_status_from_a_peer_without_the_phase_field_still_validates() -> None:
    older = msgpack.packb(
        {
            "schema": ServiceStatus.schema_id(),
            "data": {
                "stamp": 1.0,
                "seq": 3,
                "service": "mavlink-bridge",
                "instance": "old",
                "state": "ok",
                "detail": "phase=follow at 10.0 m",
            },
        },
        use_bin_type=True,
    )
    st = decode(older, ServiceStatus)
    assert st.bridge_phase is None and st.state is ServiceState.OK


def test_that_an_unknown_phase_is_refused() -> None:
    with pytest.raises(ValueError, match="bridge_phase"):
        ServiceStatus(
            stamp=1.0, service="mavlink-bridge", instance="x", state="ok", bridge_phase="dancing"
        )
